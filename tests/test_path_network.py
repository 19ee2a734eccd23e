"""PathNetworkEnv against ../shared/spec/path_network.md, with every table written out by hand."""


import numpy as np
import pytest

from momarl.coordinator_free.graph import Graph, complete, from_edges, grid, line, random_geometric, ring
from momarl.env_server.path_network import DESTINATIONS, NODE_NAMES, SUCCESSORS, TARGET, PathNetworkEnv

IDX = {name: i for i, name in enumerate(NODE_NAMES)}

# Successor lists from the spec, by hand.
SPEC_SUCCESSORS = {
    "b1": ("c1", "c2"),
    "b2": ("c1", "c2", "c3"),
    "b3": ("c2", "c3", "c4"),
    "b4": ("c3", "c4", "c5"),
    "b5": ("c4", "c5"),
    "c1": ("d1", "d2"),
    "c2": ("d1", "d2", "d3"),
    "c3": ("d2", "d3", "d4"),
    "c4": ("d3", "d4", "d5"),
    "c5": ("d4", "d5"),
    "d1": ("e1",),
    "d2": ("e1", "e2"),
    "d3": ("e1", "e2", "e3"),
    "d4": ("e2", "e3"),
    "d5": ("e3",),
    "e1": (),
    "e2": (),
    "e3": (),
}


def one(env, states, actions):
    """Single-episode helper: names -> (rewards (N, 3), probs (N, 18))."""
    s = np.array([[IDX[x] for x in states]])
    a = np.array([actions])
    return env.rewards(s, a)[0], env.next_state_probs(s, a)[0]


def point(name):
    p = np.zeros(18)
    p[IDX[name]] = 1.0
    return p


def reference(env, s, a):
    """Slow per-agent loops straight from the spec text (independent of the vectorized code)."""
    e, n = s.shape
    bonus = dict(zip(("e1", "e2", "e3"), env.bonuses, strict=True))
    r = np.zeros((e, n, 3))
    p = np.zeros((e, n, 18))
    for k in range(e):
        for i in range(n):
            node = NODE_NAMES[s[k, i]]
            succ = SPEC_SUCCESSORS[node]
            act = int(a[k, i])
            u = succ[act - 1] if 1 <= act <= len(succ) else node
            occupied = any(NODE_NAMES[s[k, j]] == u for j in env.graph.neighbours(i))
            if node.startswith("e"):
                p[k, i, IDX[node]] = 1.0
                continue
            for m in range(3):
                r[k, i, m] = -env.time_cost
                if u == f"e{m + 1}":
                    r[k, i, m] += bonus[u]
                if u != node and not u.startswith("e") and occupied:
                    r[k, i, m] -= env.collision_penalty
            if u == node or u.startswith("e") or not occupied:
                p[k, i, IDX[u]] = 1.0
            else:
                p[k, i, IDX[node]] += env.p_block
                p[k, i, IDX[u]] += 1 - env.p_block
    return r, p


# ------------------------------------------------------------------------------------ static tables


def test_node_order_and_destinations():
    assert NODE_NAMES == ["b1", "b2", "b3", "b4", "b5", "c1", "c2", "c3", "c4", "c5",
                          "d1", "d2", "d3", "d4", "d5", "e1", "e2", "e3"]
    assert tuple(DESTINATIONS) == (15, 16, 17)


def test_successor_lists_and_target_table():
    for name, succ in SPEC_SUCCESSORS.items():
        assert tuple(NODE_NAMES[j] for j in SUCCESSORS[IDX[name]]) == succ
        assert TARGET[IDX[name], 0] == IDX[name]  # action 0 = stay
        for a in (1, 2, 3):
            expected = succ[a - 1] if a <= len(succ) else name  # beyond out-degree = stay
            assert NODE_NAMES[TARGET[IDX[name], a]] == expected
    assert TARGET.shape == (18, 4) and TARGET.dtype == np.int64


def test_starts_and_defaults():
    env = PathNetworkEnv()
    assert env.n_agents == 10 and env.graph == ring(10)
    assert [NODE_NAMES[s] for s in env.initial_states()] == ["b1", "b2", "b3", "b4", "b5"] * 2
    assert env.initial_states().dtype == np.int64
    assert [NODE_NAMES[s] for s in PathNetworkEnv(7).initial_states()] == ["b1", "b2", "b3", "b4", "b5", "b1", "b2"]
    assert PathNetworkEnv(1).graph.edges == ()
    assert PathNetworkEnv(2).graph.edges == ((0, 1),)
    assert (env.n_objectives, env.n_local_states, env.n_local_actions, env.interaction_hops) == (3, 18, 4, 1)
    np.testing.assert_array_equal(env.gamma, [0.9, 0.9, 0.9])
    assert env.p_block == 0.5
    assert env.reward_bound <= 2.0


# -------------------------------------------------------------------------------------- transitions


def test_blocking_probability_when_neighbour_occupies_target():
    for p_block in (0.5, 0.3, 0.0, 1.0):
        env = PathNetworkEnv(2, line(2), p_block=p_block)
        r, p = one(env, ["b1", "c1"], [1, 0])  # agent 0 b1 -> c1, agent 1 sits on c1
        expected = p_block * point("b1") + (1 - p_block) * point("c1")
        np.testing.assert_array_equal(p[0], expected)
        np.testing.assert_array_equal(r[0], [-1.5, -1.5, -1.5])  # time cost + collision penalty
        np.testing.assert_array_equal(p[1], point("c1"))
        np.testing.assert_array_equal(r[1], [-0.5, -0.5, -0.5])  # staying never collides


def test_no_blocking_by_non_neighbour():
    env = PathNetworkEnv(4)  # ring: 0 ~ 1, 3; agent 2 is not a neighbour of 0
    r, p = one(env, ["c2", "b3", "d2", "b4"], [2, 0, 0, 0])  # 0: c2 -> d2, occupied by agent 2
    np.testing.assert_array_equal(p[0], point("d2"))
    np.testing.assert_array_equal(r[0], [-0.5, -0.5, -0.5])
    # The same configuration with agent 2 relabelled as a neighbour (agent 1) does block.
    r, p = one(env, ["c2", "d2", "b3", "b4"], [2, 0, 0, 0])
    np.testing.assert_array_equal(p[0], 0.5 * point("c2") + 0.5 * point("d2"))
    np.testing.assert_array_equal(r[0], [-1.5, -1.5, -1.5])


def test_no_blocking_into_destinations():
    env = PathNetworkEnv(3, complete(3))
    r, p = one(env, ["d2", "e2", "e2"], [2, 1, 3])  # 0: d2 -> e2 where both neighbours sit
    np.testing.assert_array_equal(p[0], point("e2"))
    np.testing.assert_array_equal(r[0], [-0.5, 1.0, -0.5])  # bonus_2 only in objective 2, no penalty


def test_blocking_looks_at_current_nodes():
    env = PathNetworkEnv(2, line(2))
    # Neighbour is on c2 now but leaves it this step: still blocks (current node counts).
    r, p = one(env, ["b1", "c2"], [2, 1])
    np.testing.assert_array_equal(p[0], 0.5 * point("b1") + 0.5 * point("c2"))
    np.testing.assert_array_equal(r[0], [-1.5] * 3)
    np.testing.assert_array_equal(p[1], point("d1"))
    # Both head for the same empty node: nobody is there now, so neither is blocked or penalized.
    r, p = one(env, ["b1", "b2"], [2, 2])
    np.testing.assert_array_equal(p, [point("c2"), point("c2")])
    np.testing.assert_array_equal(r, [[-0.5] * 3, [-0.5] * 3])


def test_collision_penalty_paid_when_not_blocked():
    env = PathNetworkEnv(2, line(2))
    s = np.tile([IDX["b2"], IDX["c3"]], (4000, 1))
    a = np.tile([3, 0], (4000, 1))  # agent 0: b2 -> c3 (occupied by its neighbour)
    nxt, r = env.step(s, a, np.random.default_rng(0))
    moved = nxt[:, 0] == IDX["c3"]
    assert set(np.unique(nxt[:, 0])) == {IDX["b2"], IDX["c3"]}
    assert abs(moved.mean() - 0.5) < 0.04
    np.testing.assert_array_equal(r[moved, 0], np.full((moved.sum(), 3), -1.5))
    np.testing.assert_array_equal(r[~moved, 0], np.full(((~moved).sum(), 3), -1.5))
    # With p_block = 0 the move always succeeds and the penalty is still paid.
    env0 = PathNetworkEnv(2, line(2), p_block=0.0)
    nxt, r = env0.step(s, a, np.random.default_rng(0))
    assert np.all(nxt[:, 0] == IDX["c3"]) and np.all(r[:, 0] == -1.5)


def test_absorbing_destinations_pay_zero():
    env = PathNetworkEnv(3, complete(3))
    for dest in ("e1", "e2", "e3"):
        for act in range(4):
            r, p = one(env, [dest, "d3", "b1"], [act, 1, 0])
            np.testing.assert_array_equal(p[0], point(dest))
            np.testing.assert_array_equal(r[0], [0.0, 0.0, 0.0])
    s = np.array([[15, 16, 17]])
    assert env.is_absorbing(s).tolist() == [[True, True, True]]
    assert env.is_absorbing(np.array([[0, 14, 15]])).tolist() == [[False, False, True]]


def test_beyond_out_degree_means_stay():
    env = PathNetworkEnv(1)
    for name, succ in SPEC_SUCCESSORS.items():
        if name.startswith("e"):
            continue
        for act in range(len(succ) + 1, 4):
            r, p = one(env, [name], [act])
            np.testing.assert_array_equal(p[0], point(name))
            np.testing.assert_array_equal(r[0], [-0.5, -0.5, -0.5])
        r, p = one(env, [name], [0])
        np.testing.assert_array_equal(p[0], point(name))
    with pytest.raises(ValueError, match="actions"):
        env.rewards(np.array([[0]]), np.array([[4]]))
    with pytest.raises(ValueError, match="actions"):
        env.next_state_probs(np.array([[0]]), np.array([[-1]]))
    with pytest.raises(ValueError, match="states"):
        env.rewards(np.array([[18]]), np.array([[0]]))
    with pytest.raises(ValueError, match="shape"):
        env.rewards(np.array([0]), np.array([0]))


def test_reward_values():
    env = PathNetworkEnv(1)
    cases = {
        ("d2", 2): [-0.5, 1.0, -0.5],  # d2 -> e2: -0.5 + 1.5 in objective 2
        ("d2", 1): [0.0, -0.5, -0.5],  # d2 -> e1: -0.5 + 0.5 in objective 1
        ("d3", 3): [-0.5, -0.5, 0.5],  # d3 -> e3: -0.5 + 1.0 in objective 3
        ("d5", 1): [-0.5, -0.5, 0.5],
        ("b3", 2): [-0.5, -0.5, -0.5],
        ("c1", 0): [-0.5, -0.5, -0.5],
    }
    for (node, act), expected in cases.items():
        r, p = one(env, [node], [act])
        np.testing.assert_array_equal(r[0], expected)
    env2 = PathNetworkEnv(1, bonuses=(1.0, 2.0, 3.0), time_cost=0.25)
    r, _ = one(env2, ["d3"], [2])
    np.testing.assert_array_equal(r[0], [-0.25, 1.75, -0.25])


@pytest.mark.parametrize(
    "graph", [ring(10), line(6), grid(9), complete(5), random_geometric(12, 0.5, 1), from_edges(5, [(0, 4)])],
    ids=["ring", "line", "grid", "complete", "rgg", "edges"],
)
def test_vectorized_matches_reference_loops(graph):
    env = PathNetworkEnv(graph.n, graph, p_block=0.3, bonuses=(0.7, 1.1, 1.9), collision_penalty=0.8)
    rng = np.random.default_rng(7)
    # Few node values so that neighbours often share nodes (exercises blocking).
    s = rng.choice([0, 5, 6, 10, 11, 12, 15, 16], size=(40, graph.n))
    a = rng.integers(0, 4, size=(40, graph.n))
    r_ref, p_ref = reference(env, s, a)
    np.testing.assert_allclose(env.rewards(s, a), r_ref, atol=1e-15)
    np.testing.assert_allclose(env.next_state_probs(s, a), p_ref, atol=1e-15)


def test_step_is_inverse_cdf_of_one_uniform_per_agent():
    env = PathNetworkEnv(8, p_block=0.3)
    rng = np.random.default_rng(3)
    s = rng.choice([0, 5, 6, 10, 11, 15], size=(500, 8))
    a = rng.integers(0, 4, size=(500, 8))
    nxt, r = env.step(s, a, np.random.default_rng(11))
    # Documented draw: u = rng.random((E, N)), smallest x with u < cumsum(probs)[x].
    u = np.random.default_rng(11).random((500, 8))
    cdf = np.cumsum(env.next_state_probs(s, a), axis=-1)
    dense = (u[..., None] >= cdf).sum(axis=-1)
    np.testing.assert_array_equal(nxt, dense)
    np.testing.assert_array_equal(r, env.rewards(s, a))
    assert nxt.dtype == np.int64


def test_constructor_validation():
    with pytest.raises(ValueError, match="n_agents"):
        PathNetworkEnv(0)
    with pytest.raises(ValueError, match="graph has 5 nodes"):
        PathNetworkEnv(4, ring(5))
    with pytest.raises(ValueError, match="graph"):
        PathNetworkEnv(4, graph=[(0, 1)])
    with pytest.raises(ValueError, match="p_block"):
        PathNetworkEnv(4, p_block=1.5)
    with pytest.raises(ValueError, match="bonuses"):
        PathNetworkEnv(4, bonuses=(1.0, 2.0))
    with pytest.raises(ValueError, match="gamma"):
        PathNetworkEnv(4, gamma=(0.9, 0.9))
    with pytest.raises(ValueError, match="gamma"):
        PathNetworkEnv(4, gamma=(0.9, 1.0, 0.9))
    with pytest.raises(ValueError, match="time_cost"):
        PathNetworkEnv(4, time_cost=float("nan"))
    with pytest.raises(ValueError, match="collision_penalty"):
        PathNetworkEnv(4, collision_penalty=-1)
    env = PathNetworkEnv(3, Graph(3, ()), gamma=(0.9, 0.5, 0.0))
    np.testing.assert_array_equal(env.gamma, [0.9, 0.5, 0.0])


def test_reward_bound_holds():
    env = PathNetworkEnv(6, complete(6))
    rng = np.random.default_rng(0)
    s = rng.integers(0, 18, size=(2000, 6))
    a = rng.integers(0, 4, size=(2000, 6))
    r = env.rewards(s, a)
    assert np.abs(r).max() <= env.reward_bound <= 2.0
    assert np.isclose(np.abs(r).max(), env.reward_bound)  # the bound is tight (1.5 with defaults)


def test_vectorized_at_scale():
    """N = 1000, a batch of 64: the step stays vectorized and valid (its speed is benchmarks/bench_scaling.py's)."""
    env = PathNetworkEnv(1000)
    rng = np.random.default_rng(0)
    s = rng.integers(0, 18, size=(64, 1000))
    a = rng.integers(0, 4, size=(64, 1000))
    out = env.step(s, a, rng)
    s2 = out[0] if isinstance(out, tuple) else out
    assert s2.shape == (64, 1000) and s2.min() >= 0 and s2.max() < 18
