"""Tests of coordinator_free.minnorm: exact min-norm weights (problem (15)) and the Frank-Wolfe update."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from momarl.coordinator_free.minnorm import frank_wolfe_weights, min_norm_weights


def _random_vectors(rng: np.random.Generator, m: int, d: int, rank: int | None = None) -> np.ndarray:
    """(m, d) vectors; with `rank` they span a subspace of that dimension (rank-deficient Gram)."""
    if rank is None:
        return rng.normal(size=(m, d)) * rng.uniform(0.1, 3.0)
    basis = rng.normal(size=(rank, d))
    return rng.normal(size=(m, rank)) @ basis


def _slsqp_value(gram: np.ndarray, rng: np.random.Generator, n_starts: int = 3) -> float:
    m = gram.shape[0]
    best = np.inf
    for start in range(n_starts):
        x0 = np.full(m, 1.0 / m) if start == 0 else rng.dirichlet(np.ones(m))
        res = minimize(
            lambda x: x @ gram @ x,
            x0,
            jac=lambda x: 2.0 * gram @ x,
            method="SLSQP",
            bounds=[(0.0, 1.0)] * m,
            constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1.0, "jac": lambda x: np.ones_like(x)}],
            options={"ftol": 1e-15, "maxiter": 500},
        )
        x = np.clip(res.x, 0.0, None)
        x /= x.sum()
        best = min(best, float(x @ gram @ x))
    return best


def _instances():
    rng = np.random.default_rng(1234)
    cases = []
    for m in (1, 2, 3, 5):
        for _ in range(25):
            cases.append(_random_vectors(rng, m, int(rng.integers(1, 12))))  # d < m gives rank deficiency too
        for rank in range(1, m):
            for _ in range(8):
                cases.append(_random_vectors(rng, m, 7, rank=rank))
    # Degenerate: duplicated vectors, a zero vector, all-zero, collinear with opposite signs.
    v = rng.normal(size=6)
    cases += [
        np.stack([v, v, v]),
        np.stack([v, np.zeros(6), 2 * v]),
        np.zeros((3, 6)),
        np.stack([v, -0.5 * v]),
        np.stack([v, -v, rng.normal(size=6)]),
    ]
    return cases


INSTANCES = _instances()


@pytest.mark.parametrize("k", range(len(INSTANCES)))
def test_exact_matches_slsqp_and_kkt(k):
    a = INSTANCES[k]
    gram = a @ a.T
    m = gram.shape[0]
    lam, val = min_norm_weights(gram)
    assert lam.shape == (m,)
    assert np.all(lam >= 0.0) and lam.sum() == pytest.approx(1.0, abs=1e-12)
    assert val == pytest.approx(float(lam @ gram @ lam), abs=1e-12)
    assert val == pytest.approx(float(np.sum((lam @ a) ** 2)), abs=1e-9 * (1 + np.abs(gram).max()))
    scale = 1.0 + np.abs(gram).max()
    # Optimality on the simplex: (G lam)_m >= lam^T G lam for every m (first-order condition, sufficient).
    assert np.all(gram @ lam >= val - 1e-9 * scale)
    ref = _slsqp_value(gram, np.random.default_rng(k))
    assert val <= ref + 1e-9 * scale
    assert val >= ref - 1e-6 * scale
    # No random simplex point does better.
    pts = np.random.default_rng(k + 99).dirichlet(np.ones(m), size=2000)
    assert val <= np.min(np.einsum("km,mn,kn->k", pts, gram, pts)) + 1e-12 * scale


def test_exact_unique_solution_matches_slsqp_argmin():
    rng = np.random.default_rng(7)
    for m in (2, 3, 5):
        for _ in range(10):
            a = rng.normal(size=(m, 12))  # d > m: positive definite Gram, unique minimiser
            gram = a @ a.T
            lam, _ = min_norm_weights(gram)
            res = minimize(
                lambda x, g=gram: x @ g @ x,
                np.full(m, 1.0 / m),
                jac=lambda x, g=gram: 2.0 * g @ x,
                method="SLSQP",
                bounds=[(0.0, 1.0)] * m,
                constraints=[{"type": "eq", "fun": lambda x: x.sum() - 1.0}],
                options={"ftol": 1e-16, "maxiter": 1000},
            )
            np.testing.assert_allclose(lam, res.x, atol=1e-5)


def test_exact_closed_forms():
    # M = 1: the only point of the simplex.
    lam, val = min_norm_weights(np.array([[4.0]]))
    np.testing.assert_array_equal(lam, [1.0])
    assert val == 4.0
    # Two orthogonal vectors of squared norms a, b: lambda = (b, a) / (a + b), value ab/(a+b).
    lam, val = min_norm_weights(np.diag([1.0, 3.0]))
    np.testing.assert_allclose(lam, [0.75, 0.25], atol=1e-12)
    assert val == pytest.approx(0.75)
    # One vector dominating: g2 = 2 g1 -> all weight on g1.
    lam, val = min_norm_weights(np.array([[1.0, 2.0], [2.0, 4.0]]))
    np.testing.assert_allclose(lam, [1.0, 0.0], atol=1e-12)
    assert val == pytest.approx(1.0)
    # Opposite vectors: 0 is in the hull.
    lam, val = min_norm_weights(np.array([[1.0, -2.0], [-2.0, 4.0]]))
    np.testing.assert_allclose(lam, [2 / 3, 1 / 3], atol=1e-12)
    assert val == pytest.approx(0.0, abs=1e-12)


def test_exact_tie_breaking():
    # All-zero Gram: every point is optimal -> smallest, lexicographically first support.
    lam, val = min_norm_weights(np.zeros((3, 3)))
    np.testing.assert_array_equal(lam, [1.0, 0.0, 0.0])
    assert val == 0.0
    # Identical vectors: same.
    lam, _ = min_norm_weights(np.ones((4, 4)))
    np.testing.assert_array_equal(lam, [1.0, 0.0, 0.0, 0.0])


def test_exact_m8_runs():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(8, 5))
    gram = a @ a.T
    lam, val = min_norm_weights(gram)
    assert np.all(gram @ lam >= val - 1e-9)


def test_input_validation():
    with pytest.raises(ValueError):
        min_norm_weights(np.ones((2, 3)))
    with pytest.raises(ValueError):
        min_norm_weights(np.full((2, 2), np.nan))
    with pytest.raises(ValueError):
        frank_wolfe_weights(np.eye(2), -1)


def test_frank_wolfe_steps_by_hand():
    gram = np.diag([1.0, 3.0])
    np.testing.assert_array_equal(frank_wolfe_weights(gram, 0), [0.5, 0.5])
    # k=0: y = (0.5, 1.5) -> u=0, alpha=1 -> e_0.
    np.testing.assert_allclose(frank_wolfe_weights(gram, 1), [1.0, 0.0])
    # k=1: y = (1, 0) -> u=1, alpha=2/3 -> (1/3, 2/3).
    np.testing.assert_allclose(frank_wolfe_weights(gram, 2), [1 / 3, 2 / 3])
    # k=2: y = (1/3, 2) -> u=0, alpha=1/2 -> (2/3, 1/3).
    np.testing.assert_allclose(frank_wolfe_weights(gram, 3), [2 / 3, 1 / 3])
    # Ties go to the first index.
    np.testing.assert_array_equal(frank_wolfe_weights(np.zeros((3, 3)), 1), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(frank_wolfe_weights(np.eye(1), 5), [1.0])


def test_frank_wolfe_matches_vector_form():
    """Algorithm 2 on the vectors (x = sum lambda_m g^m, y_m = <x, g^m>) equals the Gram form."""
    rng = np.random.default_rng(11)
    a = rng.normal(size=(3, 9))
    lam = np.full(3, 1 / 3)
    for k in range(20):
        x = lam @ a
        y = a @ x
        u = int(np.argmin(y))
        lam = (1 - 2 / (k + 2)) * lam
        lam[u] += 2 / (k + 2)
    np.testing.assert_allclose(frank_wolfe_weights(a @ a.T, 20), lam, atol=1e-14)


@pytest.mark.parametrize("k", range(0, len(INSTANCES), 3))
def test_frank_wolfe_proposition_1_iii(k):
    a = INSTANCES[k]
    gram = a @ a.T
    _, best = min_norm_weights(gram)
    lip = 2.0 * np.linalg.norm(a, 2) ** 2 if a.size else 0.0  # L = 2 sigma_max(A)^2
    for n_steps in (1, 2, 3, 5, 10, 30, 100):
        lam = frank_wolfe_weights(gram, n_steps)
        assert np.all(lam >= 0.0) and lam.sum() == pytest.approx(1.0)
        gap = float(lam @ gram @ lam) - best
        assert gap >= -1e-9 * (1 + np.abs(gram).max())
        assert gap <= 4.0 * lip / (n_steps + 1) + 1e-12


def test_frank_wolfe_vertex_ties_and_near_ties_go_to_the_smallest_index():
    from momarl.coordinator_free.minnorm import FW_TIE_RTOL, frank_wolfe_vertex

    assert frank_wolfe_vertex(np.array([3.0, 1.0, 2.0])) == 1
    assert frank_wolfe_vertex(np.array([2.0, 1.0, 1.0])) == 1  # exact tie
    y = np.array([5.0, 2.0, 2.0 - 0.1 * FW_TIE_RTOL * 5.0])
    assert frank_wolfe_vertex(y) == 1  # within the tolerance of the minimum: a tie
    y = np.array([5.0, 2.0, 2.0 - 10 * FW_TIE_RTOL * 5.0])
    assert frank_wolfe_vertex(y) == 2  # a real gap wins
    assert frank_wolfe_vertex(np.array([0.0, 0.0, 0.0])) == 0
    assert frank_wolfe_vertex(np.array([1.0, np.nan, 0.5])) == 1  # non-finite: np.argmin's answer, no crash


@pytest.mark.parametrize("seed", range(20))
def test_frank_wolfe_vertex_agrees_across_noisy_estimates_of_a_tie(seed):
    """Agents whose consensus estimates of a tied y differ by rounding-level noise pick the same vertex (a plain
    argmin splits them about half and half)."""
    from momarl.coordinator_free.minnorm import frank_wolfe_vertex

    rng = np.random.default_rng(seed)
    y = rng.normal(size=4)
    y[3] = y[1] = y.min() - 1.0  # exact tie of entries 1 and 3 at the minimum
    noisy = y + rng.normal(scale=1e-10, size=(50, 4))
    assert {frank_wolfe_vertex(v) for v in noisy} == {1}
    assert len({int(np.argmin(v)) for v in noisy}) == 2  # the control: argmin alone disagrees
