"""The paper's path-network benchmark, exactly ../shared/spec/path_network.md (normative).

Local states are the 18 nodes in spec index order; actions 0 = stay, j = 1..3 = j-th successor
(beyond the out-degree = stay). Everything is vectorized over (E episodes, N agents).

Reproducibility of `step`: it draws exactly one uniform per (episode, agent), `r = rng.random((E, N))`,
and returns the inverse CDF of `next_state_probs(states, actions)` at r: the smallest node x with
r < cumsum(probs)[x] (the last node of positive probability if rounding leaves cdf[-1] <= r).
"""

from __future__ import annotations

import math

import numpy as np

from momarl.coordinator_free.graph import Graph, ring

NODE_NAMES: list[str] = (
    [f"b{k}" for k in range(1, 6)] + [f"c{k}" for k in range(1, 6)] + [f"d{k}" for k in range(1, 6)]
    + [f"e{k}" for k in range(1, 4)]
)
NODE_INDEX: dict[str, int] = {name: i for i, name in enumerate(NODE_NAMES)}
N_NODES = 18
N_ACTIONS = 4
N_OBJECTIVES = 3
DESTINATIONS: tuple[int, ...] = (15, 16, 17)  # e1, e2, e3: destination of objective m = 1, 2, 3
FIRST_DESTINATION = 15  # nodes >= 15 are destinations


def _successors() -> list[tuple[int, ...]]:
    succ: list[tuple[int, ...]] = []
    for k in range(1, 6):  # b_k -> c_j, j in (k-1, k, k+1) within 1..5
        succ.append(tuple(NODE_INDEX[f"c{j}"] for j in (k - 1, k, k + 1) if 1 <= j <= 5))
    for k in range(1, 6):  # c_k -> d_j, j in (k-1, k, k+1) within 1..5
        succ.append(tuple(NODE_INDEX[f"d{j}"] for j in (k - 1, k, k + 1) if 1 <= j <= 5))
    for k in range(1, 6):  # d_k -> e_j, j in (k-2, k-1, k) within 1..3
        succ.append(tuple(NODE_INDEX[f"e{j}"] for j in (k - 2, k - 1, k) if 1 <= j <= 3))
    succ.extend(() for _ in range(3))  # destinations have no successors
    return succ


SUCCESSORS: tuple[tuple[int, ...], ...] = tuple(_successors())


def _target_table() -> np.ndarray:
    t = np.empty((N_NODES, N_ACTIONS), dtype=np.int64)
    for s in range(N_NODES):
        for a in range(N_ACTIONS):
            t[s, a] = SUCCESSORS[s][a - 1] if 1 <= a <= len(SUCCESSORS[s]) else s
    t.flags.writeable = False
    return t


# TARGET[s, a]: the node that action a aims at from node s (s itself for a stay).
TARGET: np.ndarray = _target_table()


def _finite(x, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite, got {x!r}")
    return v


class PathNetworkEnv:
    """N robots on the 5-5-5-3 path network; implements env_server.base.NetworkedMOEnv."""

    n_objectives = N_OBJECTIVES
    n_local_states = N_NODES
    n_local_actions = N_ACTIONS
    interaction_hops = 1

    def __init__(
        self,
        n_agents: int = 10,
        graph: Graph | None = None,
        p_block: float = 0.5,
        bonuses: tuple[float, float, float] = (0.5, 1.5, 1.0),
        time_cost: float = 0.5,
        collision_penalty: float = 1.0,
        gamma: tuple[float, float, float] = (0.9, 0.9, 0.9),
    ) -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, int | np.integer) or n_agents < 1:
            raise ValueError(f"n_agents must be an integer >= 1, got {n_agents!r}")
        self.n_agents = int(n_agents)
        if graph is None:
            graph = ring(self.n_agents)
        if not isinstance(graph, Graph):
            raise ValueError(f"graph must be a Graph or None, got {type(graph).__name__}")
        if graph.n != self.n_agents:
            raise ValueError(f"graph has {graph.n} nodes but n_agents = {self.n_agents}")
        self.graph = graph
        self.p_block = _finite(p_block, "p_block")
        if not 0.0 <= self.p_block <= 1.0:
            raise ValueError(f"p_block must be in [0, 1], got {p_block}")
        b = tuple(bonuses) if not isinstance(bonuses, str) else ()
        if len(b) != N_OBJECTIVES:
            raise ValueError(f"bonuses must have {N_OBJECTIVES} entries (e1, e2, e3), got {bonuses!r}")
        self.bonuses = np.array([_finite(x, "bonus") for x in b], dtype=np.float64)
        self.time_cost = _finite(time_cost, "time_cost")
        if self.time_cost < 0:
            raise ValueError(f"time_cost must be >= 0, got {time_cost}")
        self.collision_penalty = _finite(collision_penalty, "collision_penalty")
        if self.collision_penalty < 0:
            raise ValueError(f"collision_penalty must be >= 0, got {collision_penalty}")
        g = tuple(gamma) if not isinstance(gamma, str) else ()
        if len(g) != N_OBJECTIVES:
            raise ValueError(f"gamma must have {N_OBJECTIVES} entries (one per objective), got {gamma!r}")
        self.gamma = np.array([_finite(x, "gamma") for x in g], dtype=np.float64)
        if not np.all((self.gamma >= 0) & (self.gamma < 1)):
            raise ValueError(f"every gamma must be in [0, 1), got {gamma!r}")
        self.bonuses.flags.writeable = False
        self.gamma.flags.writeable = False
        # Tight bound on |r|: time cost alone, time cost + collision, or time cost + a bonus.
        tc, cp = self.time_cost, self.collision_penalty
        self.reward_bound = float(max(tc + cp, *(abs(x - tc) for x in self.bonuses), tc, 1e-12))
        # Directed edge list (i <- j) grouped by i, for the "some 1-hop neighbour occupies u" test.
        # Work is O(E * 2|edges|) rather than O(E * N * max_degree).
        deg = np.array([graph.degree(i) for i in range(self.n_agents)], dtype=np.int64)
        self._edge_i = np.repeat(np.arange(self.n_agents), deg)
        nbrs = [j for i in range(self.n_agents) for j in graph.neighbours(i)]
        self._edge_j = np.array(nbrs, dtype=np.int64)
        self._has_nb = deg > 0
        self._seg_starts = (np.cumsum(deg) - deg)[self._has_nb]
        # bonus_table[u, m] = bonus_m if u == e_m else 0
        self._bonus_table = np.zeros((N_NODES, N_OBJECTIVES))
        for m, d in enumerate(DESTINATIONS):
            self._bonus_table[d, m] = self.bonuses[m]

    # -------------------------------------------------------------------------------------- helpers

    def _validate(self, states, actions) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(states)
        a = np.asarray(actions)
        n = self.n_agents
        if s.ndim != 2 or s.shape[1] != n:
            raise ValueError(f"states must have shape (E, {n}), got {s.shape}")
        if a.shape != s.shape:
            raise ValueError(f"actions must have the shape of states {s.shape}, got {a.shape}")
        if not (np.issubdtype(s.dtype, np.integer) and np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"states and actions must be integer arrays, got {s.dtype} and {a.dtype}")
        if s.size and (s.min() < 0 or s.max() >= N_NODES):
            raise ValueError(f"states must be in 0..{N_NODES - 1}")
        if a.size and (a.min() < 0 or a.max() >= N_ACTIONS):
            raise ValueError(f"actions must be in 0..{N_ACTIONS - 1}")
        return s.astype(np.int64, copy=False), a.astype(np.int64, copy=False)

    def _analyse(self, s: np.ndarray, a: np.ndarray):
        """-> (target u, moving, contested); contested: moving to a non-destination a neighbour occupies."""
        u = TARGET[s, a]
        moving = (s < FIRST_DESTINATION) & (u != s)
        occupied = np.zeros(s.shape, dtype=bool)
        if self._edge_j.size:
            # int8 keeps the (E, 2|edges|) temporaries small; node ids are < 18.
            s8, u8 = s.astype(np.int8), u.astype(np.int8)
            hit = s8[:, self._edge_j] == u8[:, self._edge_i]  # neighbours' CURRENT nodes vs own target
            occupied[:, self._has_nb] = np.logical_or.reduceat(hit, self._seg_starts, axis=1)
        contested = moving & (u < FIRST_DESTINATION) & occupied
        return u, moving, contested

    # ------------------------------------------------------------------------------------- protocol

    def initial_states(self) -> np.ndarray:
        """Agent i starts at b_{(i mod 5)+1}, i.e. node index i mod 5."""
        return np.arange(self.n_agents, dtype=np.int64) % 5

    def is_absorbing(self, states) -> np.ndarray:
        return np.asarray(states) >= FIRST_DESTINATION

    def rewards(self, states, actions) -> np.ndarray:
        s, a = self._validate(states, actions)
        return self._rewards(s, *self._analyse(s, a))

    def next_state_probs(self, states, actions) -> np.ndarray:
        s, a = self._validate(states, actions)
        return self._probs(s, *self._analyse(s, a))

    def step(self, states, actions, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sample s' ~ next_state_probs with one rng.random((E, N)) uniform per (episode, agent).

        The draw is the inverse CDF of next_state_probs (smallest x with r < cdf[x]). Every row has
        its mass on at most two nodes, s (prob `stay`) and u (prob 1 - stay), so the inverse CDF is
        evaluated in closed form; tests check it equals the dense cumsum version bit for bit.
        """
        s, a = self._validate(states, actions)
        u, moving, contested = self._analyse(s, a)
        stay = self._stay_prob(moving, contested)
        r = rng.random(s.shape)
        nxt = np.where(s <= u, np.where(r < stay, s, u), np.where(r < 1.0 - stay, u, s))
        return nxt.astype(np.int64, copy=False), self._rewards(s, u, moving, contested)

    def _rewards(self, s, u, moving, contested) -> np.ndarray:
        r = -self.time_cost + self._bonus_table[u] - self.collision_penalty * contested[..., None]
        return np.where((s >= FIRST_DESTINATION)[..., None], 0.0, r)

    def _stay_prob(self, moving, contested) -> np.ndarray:
        """P(s' = s): 1 if not moving (stay action or absorbed), p_block if contested, else 0."""
        return np.where(contested, self.p_block, np.where(moving, 0.0, 1.0))

    def _probs(self, s, u, moving, contested) -> np.ndarray:
        stay = self._stay_prob(moving, contested)
        e, n = s.shape
        probs = np.zeros((e, n, N_NODES))
        ei, ni = np.arange(e)[:, None], np.arange(n)[None, :]
        probs[ei, ni, s] += stay
        probs[ei, ni, u] += 1.0 - stay  # u == s when not moving, so that row is 1 at s
        return probs
