"""launch/pareto.py against hand computations and brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

pytest.importorskip("moocore")

from momarl.launch.pareto import (  # noqa: E402
    ReferencePointError,
    expected_utility,
    hypervolume,
    igd,
    nondominated_mask,
    simplex_lattice,
    stay_forever_value,
)


def test_hypervolume_2d_staircase_by_hand():
    # staircase (1,3), (2,2), (3,1) over ref (0,0): columns of width 1 and heights 3, 2, 1
    assert hypervolume([[1, 3], [2, 2], [3, 1]], [0, 0]) == pytest.approx(6.0, abs=1e-12)
    # a dominated point adds nothing; a shifted reference point shrinks every box
    assert hypervolume([[1, 3], [2, 2], [3, 1], [1, 1]], [0, 0]) == pytest.approx(6.0, abs=1e-12)
    assert hypervolume([[1, 3], [2, 2], [3, 1]], [0.5, 0.5]) == pytest.approx(2.5 * 0.5 + 1.5 + 0.5, abs=1e-12)
    # negative returns, as the path network has: ref (-5,-5), points (-1,-4), (-3,-2)
    # boxes 4x1 and 2x3 overlap in 2x1 -> 4 + 6 - 2 = 8
    assert hypervolume([[-1, -4], [-3, -2]], [-5, -5]) == pytest.approx(8.0, abs=1e-12)


def test_hypervolume_3d_by_inclusion_exclusion():
    assert hypervolume([[1, 1, 1]], [0, 0, 0]) == pytest.approx(1.0)
    # two boxes of volume 2 meeting in the unit cube: 2 + 2 - 1
    assert hypervolume([[2, 1, 1], [1, 2, 1]], [0, 0, 0]) == pytest.approx(3.0)
    # three boxes of volume 2, pairwise and triple intersections the unit cube: 6 - 3 + 1
    assert hypervolume([[2, 1, 1], [1, 2, 1], [1, 1, 2]], [0, 0, 0]) == pytest.approx(4.0)
    # box 3x2x1 and box 1x1x4: intersection 1x1x1 -> 6 + 4 - 1
    assert hypervolume([[3, 2, 1], [1, 1, 4]], [0, 0, 0]) == pytest.approx(9.0)


@pytest.mark.parametrize("m", [2, 3])
def test_hypervolume_matches_unit_cell_count(m):
    """Integer points in 0..5: the hypervolume over ref 0 is the number of unit cells [c, c+1]^m with c + 1 <= p
    for some point p (brute force over all 5^m cells)."""
    rng = np.random.default_rng(m)
    for _ in range(20):
        pts = rng.integers(1, 6, size=(rng.integers(1, 7), m))
        count = sum(1 for c in itertools.product(range(5), repeat=m)
                    if np.any(np.all(pts >= np.array(c) + 1, axis=1)))
        assert hypervolume(pts, np.zeros(m)) == pytest.approx(count, abs=1e-9)


def test_points_outside_the_reference_box_add_nothing_and_none_inside_is_an_error():
    assert hypervolume([[1, 1], [5, -1]], [0, 0]) == pytest.approx(1.0)
    with pytest.raises(ReferencePointError, match="not below any point"):
        hypervolume([[1, -1], [-1, 1]], [0, 0])
    with pytest.raises(ValueError, match="columns"):
        hypervolume([[1, 1, 1]], [0, 0])


def test_nondominated_mask_by_hand_and_against_moocore():
    pts = np.array([[1, 3], [2, 2], [3, 1], [1, 1], [2, 2], [0, 3]])
    # (1,1) dominated by (2,2); (0,3) by (1,3); the duplicate (2,2) is kept
    assert nondominated_mask(pts).tolist() == [True, True, True, False, True, False]
    import moocore

    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.normal(size=(30, 3))
        np.testing.assert_array_equal(nondominated_mask(p), moocore.is_nondominated(p, maximise=True))


def test_igd_by_hand():
    ref_front = [[0, 1], [1, 0]]
    assert igd(ref_front, ref_front) == 0.0
    # only (0,1) found: distances 0 and sqrt(2)
    assert igd([[0, 1]], ref_front) == pytest.approx(math.sqrt(2) / 2)
    assert igd([[0.5, 0.5]], ref_front) == pytest.approx(math.sqrt(0.5))


def test_simplex_lattice_and_expected_utility():
    w = simplex_lattice(3, 2)
    assert sorted(map(tuple, w.tolist())) == sorted([(1, 0, 0), (0, 1, 0), (0, 0, 1), (0.5, 0.5, 0),
                                                     (0.5, 0, 0.5), (0, 0.5, 0.5)])
    assert len(simplex_lattice(3, 10)) == math.comb(12, 2)
    np.testing.assert_allclose(simplex_lattice(4, 5).sum(axis=1), 1.0)
    # weights (1,0), (0.5,0.5), (0,1) on points (2,0), (0,2), (1.5,1.5): best utilities 2, 1.5, 2
    assert expected_utility([[2, 0], [0, 2], [1.5, 1.5]], simplex_lattice(2, 2)) == pytest.approx(11 / 6)


def test_stay_forever_value_matches_the_exact_evaluator():
    from momarl.coordinator_free.exact import JointMDP, evaluate
    from momarl.env_server.path_network import PathNetworkEnv

    env = PathNetworkEnv(n_agents=2, gamma=(0.9, 0.8, 0.5))
    ref = stay_forever_value(env, 0)  # action 0: the path network's stay
    np.testing.assert_allclose(ref, [-0.5 / 0.1, -0.5 / 0.2, -0.5 / 0.5])
    probs = np.zeros((2, 18, 4))
    probs[:, :, 0] = 1.0  # stay everywhere
    ev = evaluate(JointMDP(env), probs=probs)
    np.testing.assert_allclose(ev.J, ref, rtol=1e-12)
    # N = 7 on a ring: agents 5, 6 start at b1, b2 like agents 0, 1; staying never collides, so -0.5 everywhere
    np.testing.assert_allclose(stay_forever_value(PathNetworkEnv(n_agents=7), 0), [-5.0, -5.0, -5.0])
