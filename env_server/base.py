"""The networked multi-objective environment protocol (docs/DESIGN.md) and its conformance checks.

Arrays are batched over E parallel episodes; agents are 0..N-1. An environment may also offer
`is_absorbing(states) -> (E, N) bool`: a state flagged absorbing must stay put with probability 1
and pay 0 reward in every objective (rollouts stop early once every agent is absorbed).
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from momarl.coordinator_free.graph import Graph, khop


@runtime_checkable
class NetworkedMOEnv(Protocol):
    n_agents: int
    n_objectives: int  # M
    n_local_states: int  # |S_i| (same for every agent)
    n_local_actions: int  # |A_i|
    gamma: np.ndarray  # (M,) discount per objective
    reward_bound: float  # R with |r_i^m| <= R (Assumption 2)
    graph: Graph  # communication graph G
    interaction_hops: int  # transitions/rewards of i depend on s_{N_i^hops}

    def initial_states(self) -> np.ndarray:
        """(N,) int64, deterministic s_0."""
        ...

    def rewards(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """states, actions (E, N) -> (E, N, M) float64."""
        ...

    def next_state_probs(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(E, N) x (E, N) -> (E, N, |S_i|) float64; P_i(s_i' | s_{N_i^hops}, a_i)."""
        ...

    def step(
        self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """-> (next_states (E, N) int64, rewards (E, N, M)); draws with rng, independent per agent."""
        ...


def _fail(msg: str) -> None:
    raise AssertionError(f"env conformance: {msg}")


def _check(cond, msg: str) -> None:
    if not cond:
        _fail(msg)


def _check_array(x, shape: tuple, kind: str, what: str) -> None:
    _check(isinstance(x, np.ndarray), f"{what} must be an np.ndarray, got {type(x).__name__}")
    _check(x.shape == shape, f"{what} has shape {x.shape}, expected {shape}")
    if kind == "int":
        _check(x.dtype == np.int64, f"{what} has dtype {x.dtype}, expected int64")
    else:
        _check(x.dtype == np.float64, f"{what} has dtype {x.dtype}, expected float64")
        _check(bool(np.all(np.isfinite(x))), f"{what} has non-finite entries")


def _random_batch(env, e: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n, s, a = env.n_agents, env.n_local_states, env.n_local_actions
    return rng.integers(0, s, size=(e, n)), rng.integers(0, a, size=(e, n))


def _state_pools(env, e: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per row, a pool of local states to draw every agent's state from: (perm (e, S), size (e,)).

    The first size[r] entries of perm[r] are row r's pool. Small pools make agents share states
    often, which is where interactions (blocking, collisions, ...) live; uniform states would rarely
    hit them. Half the pools are {x} plus the states reachable from x in one step (found through
    env.next_state_probs), so some agents sit exactly where others are heading.
    """
    s, a, n = env.n_local_states, env.n_local_actions, env.n_agents
    perm = np.argsort(rng.random((e, s)), axis=1)
    size = np.minimum(np.array([1, 2, 3, s])[rng.integers(0, 4, size=e)], s)
    xs = np.sort(rng.choice(s, size=min(s, 32), replace=False))
    st = np.repeat(xs, a)[:, None] * np.ones((1, n), dtype=np.int64)
    ac = np.tile(np.arange(a), len(xs))[:, None] * np.ones((1, n), dtype=np.int64)
    support = (env.next_state_probs(st, ac) > 0).any(axis=1).reshape(len(xs), a, s).any(axis=1)
    for r in np.nonzero(rng.random(e) < 0.5)[0]:
        k = int(rng.integers(len(xs)))
        pool = [int(xs[k])] + [int(y) for y in rng.permutation(np.nonzero(support[k])[0]) if y != xs[k]]
        rest = [int(y) for y in perm[r] if y not in pool]
        perm[r] = pool + rest
        size[r] = len(pool)
    return perm, size


def _draw_from_pools(pools, n: int, rng: np.random.Generator) -> np.ndarray:
    perm, size = pools
    idx = np.minimum((rng.random((len(size), n)) * size[:, None]).astype(np.int64), size[:, None] - 1)
    return perm[np.arange(len(size))[:, None], idx]


def _check_attributes(env) -> None:
    for name in ("n_agents", "n_objectives", "n_local_states", "n_local_actions", "interaction_hops"):
        v = getattr(env, name, None)
        is_int = isinstance(v, int | np.integer) and not isinstance(v, bool)
        _check(is_int, f"{name} must be an int, got {v!r}")
    _check(env.n_agents >= 1, f"n_agents = {env.n_agents} < 1")
    _check(env.n_objectives >= 1, f"n_objectives = {env.n_objectives} < 1")
    _check(env.n_local_states >= 1, f"n_local_states = {env.n_local_states} < 1")
    _check(env.n_local_actions >= 1, f"n_local_actions = {env.n_local_actions} < 1")
    _check(env.interaction_hops >= 0, f"interaction_hops = {env.interaction_hops} < 0")
    g = np.asarray(env.gamma)
    _check(g.shape == (env.n_objectives,), f"gamma has shape {g.shape}, expected ({env.n_objectives},)")
    _check(bool(np.all((g >= 0) & (g < 1))), f"gamma must lie in [0, 1), got {g}")
    r = env.reward_bound
    _check(isinstance(r, float | int | np.floating) and math.isfinite(r) and r > 0, f"reward_bound {r!r}")
    _check(isinstance(env.graph, Graph), f"graph must be a momarl.coordinator_free.graph.Graph, got {env.graph!r}")
    _check(env.graph.n == env.n_agents, f"graph.n = {env.graph.n} != n_agents = {env.n_agents}")


def _check_shapes(env, rng: np.random.Generator) -> None:
    n, m, s = env.n_agents, env.n_objectives, env.n_local_states
    s0 = env.initial_states()
    _check_array(s0, (n,), "int", "initial_states()")
    _check(bool(np.all((s0 >= 0) & (s0 < s))), f"initial_states() out of 0..{s - 1}: {s0}")
    _check(np.array_equal(s0, env.initial_states()), "initial_states() is not deterministic")
    for e in (1, 7):
        states, actions = _random_batch(env, e, rng)
        if e == 1:
            states[0] = s0  # the start state must be a valid input too
        st_copy, ac_copy = states.copy(), actions.copy()
        r = env.rewards(states, actions)
        _check_array(r, (e, n, m), "float", f"rewards (E={e})")
        _check(
            bool(np.all(np.abs(r) <= env.reward_bound * (1 + 1e-12))),
            f"|rewards| exceeds reward_bound {env.reward_bound}: max {np.abs(r).max()}",
        )
        p = env.next_state_probs(states, actions)
        _check_array(p, (e, n, s), "float", f"next_state_probs (E={e})")
        _check(bool(np.all(p >= 0)), f"next_state_probs has negative entries (min {p.min()})")
        _check(
            bool(np.allclose(p.sum(axis=-1), 1.0, rtol=0, atol=1e-9)),
            f"next_state_probs rows do not sum to 1 (worst {np.abs(p.sum(-1) - 1).max()})",
        )
        ns, rr = env.step(states, actions, np.random.default_rng(123))
        _check_array(ns, (e, n), "int", f"step next_states (E={e})")
        _check_array(rr, (e, n, m), "float", f"step rewards (E={e})")
        _check(bool(np.all((ns >= 0) & (ns < s))), "step next_states out of range")
        _check(np.array_equal(rr, r), "step rewards differ from rewards(states, actions)")
        ns2, rr2 = env.step(states, actions, np.random.default_rng(123))
        same = np.array_equal(ns, ns2) and np.array_equal(rr, rr2)
        _check(same, "step is not reproducible for a fixed rng seed")
        drawn = p[np.arange(e)[:, None], np.arange(n)[None, :], ns]
        _check(bool(np.all(drawn > 0)), "step drew a next state that has probability 0")
        same = np.array_equal(states, st_copy) and np.array_equal(actions, ac_copy)
        _check(same, "env methods mutated their inputs")
        absorbing = getattr(env, "is_absorbing", None)
        if absorbing is not None:
            ab = absorbing(states)
            ok = isinstance(ab, np.ndarray) and ab.shape == (e, n) and ab.dtype == np.bool_
            _check(ok, "is_absorbing must return an (E, N) bool array")
            stay = p[np.arange(e)[:, None], np.arange(n)[None, :], states]
            _check(bool(np.all(stay[ab] == 1.0)), "an absorbing state does not stay put with probability 1")
            _check(bool(np.all(r[ab] == 0.0)), "an absorbing state pays a nonzero reward")


def _check_statistics(env, rng: np.random.Generator) -> None:
    """step's draws follow next_state_probs: per-cell binomial bounds plus a pooled chi-square."""
    n, s = env.n_agents, env.n_local_states
    # Pick the candidate joint configurations with the most non-degenerate transitions, so the test
    # has power even when most (state, action) pairs are deterministic.
    cand_a = _random_batch(env, 64, rng)[1]
    cand_s = _draw_from_pools(_state_pools(env, 64, rng), n, rng)
    cand_p = env.next_state_probs(cand_s, cand_a)
    score = (cand_p.max(axis=-1) < 1 - 1e-12).sum(axis=1)
    k = 4
    best = np.argsort(-score, kind="stable")[:k]
    reps = int(min(4000, max(200, 200_000 // (k * n))))
    states = np.repeat(cand_s[best], reps, axis=0)
    actions = np.repeat(cand_a[best], reps, axis=0)
    step_seed = int(rng.integers(2**63))
    ns, _ = env.step(states, actions, np.random.default_rng(step_seed))
    # These configurations are chosen to be stochastic, so this also catches hidden randomness.
    again, _ = env.step(states, actions, np.random.default_rng(step_seed))
    _check(np.array_equal(ns, again), "step is not reproducible for a fixed rng seed")
    cfg = np.repeat(np.arange(k), reps)[:, None]
    flat = (cfg * n + np.arange(n)[None, :]) * s + ns
    observed = np.bincount(flat.ravel(), minlength=k * n * s).reshape(k, n, s).astype(np.float64)
    p = cand_p[best]
    expected = reps * p
    _check(bool(np.all(observed[p == 0] == 0)), "step drew next states that have probability 0")
    cells = int((p > 0).sum())
    # Bonferroni: each cell's two-sided normal tail at z, total false-alarm rate about 1e-7.
    z = float(np.sqrt(2 * np.log(max(cells, 1) / 1e-7)))
    dev = np.abs(observed - expected)
    tol = z * np.sqrt(expected * (1 - p)) + 1.0
    worst = np.unravel_index(np.argmax(dev - tol), dev.shape)
    _check(
        bool(np.all(dev <= tol)),
        f"step draws disagree with next_state_probs: config {worst[0]}, agent {worst[1]}, state {worst[2]}: "
        f"{observed[worst]:.0f} draws of {reps}, expected {expected[worst]:.1f}",
    )
    big = expected >= 5
    dof = int(big.sum()) - int(big.any(axis=-1).sum())
    if dof > 0:
        chi2 = float((((observed - expected) ** 2)[big] / expected[big]).sum())
        limit = dof + 8 * math.sqrt(2 * dof) + 10
        _check(chi2 <= limit, f"step draws: chi-square {chi2:.1f} over {dof} dof exceeds {limit:.1f}")


def _check_locality(env, rng: np.random.Generator, max_agents: int = 16, rows: int = 512) -> None:
    """Agent i's rewards and next-state probs depend only on s_{N_i^hops} and a_i."""
    n, a = env.n_agents, env.n_local_actions
    agents = np.arange(n) if n <= max_agents else np.sort(rng.choice(n, size=max_agents, replace=False))
    reps = max(1, rows // len(agents))
    rows = len(agents) * reps
    who = np.repeat(agents, reps)  # row -> the agent whose outputs must not change
    # Every row has its own base configuration; perturbed states come from the same small pool.
    pools = _state_pools(env, rows, rng)
    base_s = _draw_from_pools(pools, n, rng)
    base_a = rng.integers(0, a, size=(rows, n))
    outside = np.ones((rows, n), dtype=bool)
    for k, i in enumerate(agents):
        outside[k * reps : (k + 1) * reps, list(khop(env.graph, int(i), env.interaction_hops))] = False
    other = np.ones((rows, n), dtype=bool)
    other[np.arange(rows), who] = False
    pert_s = np.where(outside, _draw_from_pools(pools, n, rng), base_s)
    pert_a = np.where(other, rng.integers(0, a, size=(rows, n)), base_a)
    at = (np.arange(rows), who)
    base_r, base_p = env.rewards(base_s, base_a)[at], env.next_state_probs(base_s, base_a)[at]
    r, p = env.rewards(pert_s, pert_a)[at], env.next_state_probs(pert_s, pert_a)[at]
    bad_r = ~np.all(np.isclose(r, base_r, rtol=0, atol=1e-12), axis=-1)
    bad_p = ~np.all(np.isclose(p, base_p, rtol=0, atol=1e-12), axis=-1)
    for bad, what in ((bad_r, "rewards"), (bad_p, "next_state_probs")):
        if bad.any():
            i = int(who[np.argmax(bad)])
            _fail(
                f"{what} of agent {i} change when only states outside N_{i}^{env.interaction_hops} "
                f"and other agents' actions change (locality violated)"
            )


def check_env_conformance(env, seed: int = 0) -> None:
    """Raise AssertionError (with a clear message) unless env satisfies the NetworkedMOEnv contract."""
    rng = np.random.default_rng(seed)
    _check_attributes(env)
    _check_shapes(env, rng)
    _check_statistics(env, rng)
    _check_locality(env, rng)
