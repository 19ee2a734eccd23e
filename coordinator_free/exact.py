"""Exact J^m, grad J^m, grad J_app,i^m (8) and the action-averaged Q (7) on the joint MDP, for small N.

The environment is anything following the NetworkedMOEnv protocol of docs/DESIGN.md (duck typing; this
module never imports env_server). Only numpy, scipy.sparse(.linalg) and coordinator_free.{policy,graph}.

Construction (`JointMDP`): the joint states reachable from ``env.initial_states()`` under a full-support
policy are found by BFS (a local next state is possible if some action gives it positive probability);
they are indexed in discovery order (index 0 is s_0). For every reachable joint state s, every agent j
and every local action a_j, the env is queried once for ``P_j(. | s, a_j)`` and ``r_j(s, a_j)`` (the
protocol makes both depend on the agent's own action only, so querying with the joint action (a, ..., a)
gives all agents' action-a rows at once).

Policy evaluation: averaging the joint kernel over the product policy factorizes per agent,
P_pi(s' | s) = prod_j K_j(s'_j | s) with K_j(s'_j | s) = sum_{a_j} pi_j(a_j | s_j) P_j(s'_j | s, a_j), and
the kernel with agent i's action fixed is P_i(s'_i | s, a_i) prod_{j != i} K_j(s'_j | s). Values solve
(I - gamma^m P_pi) V = r_pi by a sparse LU; the unnormalized discounted visitation
mu^m(s) = sum_t (gamma^m)^t Pr(s_t = s) = d^{theta,m}(s) / (1 - gamma^m) solves
(I - gamma^m P_pi)^T mu = e_{s_0}.

Every public function takes either ``theta`` (N, S, A) softmax logits (eq. (1), pi_i = softmax(theta[i, s_i]))
or ``probs=`` (N, S, A) explicit action probabilities (e.g. the epsilon-exploration policy). Gradients are
always with respect to softmax logits; with ``probs=`` they are taken at logits log(probs) (the policy
softmax(log probs) = probs), i.e. grad_{theta_i[s_i, a]} = sum mu pi_i(a|s_i) (Q_i(s, a) - V(s)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from momarl.coordinator_free.graph import khop
from momarl.coordinator_free.minnorm import min_norm_weights
from momarl.coordinator_free.policy import softmax_policy

__all__ = [
    "ExactEvaluation",
    "JointMDP",
    "action_averaged_q",
    "discounted_visitation",
    "evaluate",
    "grad_app",
    "pareto_stationarity",
    "truncation_bound",
    "truncation_error",
]

_PROB_ATOL = 1e-9


def _ragged_arange(counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(c) for c in counts."""
    total = int(counts.sum())
    starts = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) - np.repeat(starts, counts)


class JointMDP:
    """The reachable part of the joint MDP of a networked multi-objective env, with per-agent kernels.

    Attributes (n = number of reachable joint states, W = max local support size):
      states        (n, N) int64 joint states, states[0] = s_0
      cand          (n, N, W) int64 candidate next local states of agent j from s (padded with s_j)
      cand_probs    (n, N, A, W) P_j(cand[s, j, w] | s, a_j = a) (0 on padding)
      rewards       (n, N, A, M) r_j^m(s, a_j = a)
      rows, cols    (nnz,) joint transitions s -> s' possible under a full-support policy
      offs          (nnz, N) uint8: s'_j = cand[rows, j, offs[:, j]]
    Raises ValueError if more than ``max_joint_states`` joint states are reachable or more than
    ``max_transitions`` joint transitions (the sparse kernel's non-zeros) exist.
    """

    def __init__(
        self,
        env,
        max_joint_states: int = 200_000,
        max_transitions: int = 20_000_000,
        batch_size: int = 16384,
    ):
        self.env = env
        self.n_agents = int(env.n_agents)
        self.n_objectives = int(env.n_objectives)
        self.n_local_states = int(env.n_local_states)
        self.n_local_actions = int(env.n_local_actions)
        self.gamma = np.asarray(env.gamma, dtype=np.float64).reshape(-1)
        self.graph = env.graph
        self.max_joint_states = int(max_joint_states)
        self.max_transitions = int(max_transitions)
        self.batch_size = int(batch_size)
        n_ag, n_s = self.n_agents, self.n_local_states
        if self.gamma.shape != (self.n_objectives,) or np.any(self.gamma < 0) or np.any(self.gamma >= 1):
            raise ValueError(f"env.gamma must be {self.n_objectives} values in [0, 1), got {env.gamma!r}")
        if n_ag * np.log2(max(n_s, 2)) >= 62:
            raise ValueError(
                f"exact evaluation needs |S_i|^N < 2^62 to index joint states; N={n_ag}, |S_i|={n_s} is far "
                f"beyond any joint-state budget"
            )
        self._radix = n_s ** np.arange(n_ag - 1, -1, -1, dtype=np.int64)
        s0 = np.asarray(env.initial_states(), dtype=np.int64).reshape(1, n_ag)
        self._build(s0)
        self._ctx_key: np.ndarray | None = None
        self._ctx: _PolicyContext | None = None

    # ------------------------------------------------------------------------------------ building

    def _query(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """P (k, N, A, S) and r (k, N, A, M) for joint states (k, N), all local actions, in batches."""
        k = states.shape[0]
        n_ag, n_a = self.n_agents, self.n_local_actions
        probs = np.empty((k, n_ag, n_a, self.n_local_states))
        rew = np.empty((k, n_ag, n_a, self.n_objectives))
        for lo in range(0, k, self.batch_size):
            chunk = states[lo : lo + self.batch_size]
            for a in range(n_a):
                acts = np.full(chunk.shape, a, dtype=np.int64)
                probs[lo : lo + len(chunk), :, a, :] = self.env.next_state_probs(chunk, acts)
                rew[lo : lo + len(chunk), :, a, :] = self.env.rewards(chunk, acts)
        if np.any(probs < -_PROB_ATOL) or np.any(np.abs(probs.sum(axis=-1) - 1.0) > 1e-8):
            raise ValueError("env.next_state_probs returned rows that are not probability distributions")
        if not np.all(np.isfinite(rew)):
            raise ValueError("env.rewards returned non-finite values")
        return probs, rew

    def _expand(self, cand: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cartesian product of per-agent candidates: (local row, successor code, per-agent offsets)."""
        k = cand.shape[0]
        rows = np.arange(k, dtype=np.int64)
        code = np.zeros(k, dtype=np.int64)
        offs = np.zeros((k, 0), dtype=np.uint8)
        for j in range(self.n_agents):
            c = counts[rows, j]
            pos = _ragged_arange(c)
            rows = np.repeat(rows, c)
            code = np.repeat(code, c) * self.n_local_states + cand[rows, j, pos]
            offs = np.concatenate([np.repeat(offs, c, axis=0), pos[:, None].astype(np.uint8)], axis=1)
        return rows, code, offs

    def _build(self, s0: np.ndarray) -> None:
        n_ag = self.n_agents
        states_chunks = [s0]
        codes_chunks = [s0 @ self._radix]
        known = codes_chunks[0].copy()  # sorted array of discovered codes
        n_known = 1
        frontier = s0
        p_chunks, r_chunks, edge_chunks = [], [], []
        offset = 0
        n_edges = 0
        while frontier.shape[0]:
            probs, rew = self._query(frontier)
            support = probs.max(axis=2) > 0.0  # (k, N, S): reachable under some action
            counts = support.sum(axis=-1)  # (k, N) >= 1
            # Candidates: supported local states first, in increasing order (stable argsort).
            order = np.argsort(~support, axis=-1, kind="stable")
            p_chunks.append((probs, order, counts))
            r_chunks.append(rew)
            max_w = int(counts.max())
            rows, code, offs = self._expand(order[:, :, :max_w], counts)
            edge_chunks.append((rows + offset, code, offs))
            n_edges += rows.size
            if n_edges > self.max_transitions:
                raise ValueError(
                    f"more than max_transitions={self.max_transitions} joint transitions (N={n_ag}); exact "
                    f"evaluation is for small N only. Pass a larger max_transitions if memory allows."
                )
            offset += frontier.shape[0]
            new_codes = np.unique(code)
            new_codes = new_codes[~np.isin(new_codes, known, assume_unique=True)]
            n_known += new_codes.size
            if n_known > self.max_joint_states:
                raise ValueError(
                    f"more than max_joint_states={self.max_joint_states} joint states are reachable "
                    f"(N={n_ag}, |S_i|={self.n_local_states}); exact evaluation is for small N only. Pass a "
                    f"larger max_joint_states if memory allows."
                )
            known = np.union1d(known, new_codes)
            frontier = (new_codes[:, None] // self._radix[None, :]) % self.n_local_states
            states_chunks.append(frontier)
            codes_chunks.append(new_codes)

        self.states = np.concatenate(states_chunks).astype(np.int64)
        self.codes = np.concatenate(codes_chunks)
        n = self.states.shape[0]
        self.n_states = n
        self._code_order = np.argsort(self.codes)
        self._sorted_codes = self.codes[self._code_order]
        width = max(int(c.max()) for _, _, c in p_chunks)
        self.width = width
        n_a = self.n_local_actions
        self.cand = np.empty((n, n_ag, width), dtype=np.int64)
        self.cand_probs = np.zeros((n, n_ag, n_a, width))
        self.counts = np.empty((n, n_ag), dtype=np.int64)
        lo = 0
        for probs, order, counts in p_chunks:
            k = probs.shape[0]
            cand = order[:, :, :width]
            valid = np.arange(width)[None, None, :] < counts[:, :, None]
            own = self.states[lo : lo + k, :, None]
            self.cand[lo : lo + k] = np.where(valid, cand, own)
            idx = np.broadcast_to(cand[:, :, None, :], (k, n_ag, n_a, width))
            gathered = np.take_along_axis(probs, idx, -1)
            self.cand_probs[lo : lo + k] = np.where(valid[:, :, None, :], gathered, 0.0)
            self.counts[lo : lo + k] = counts
            lo += k
        self.rewards = np.concatenate(r_chunks)
        self.rows = np.concatenate([e[0] for e in edge_chunks])
        self.cols = self.index_of_codes(np.concatenate([e[1] for e in edge_chunks]))
        self.offs = np.concatenate([e[2] for e in edge_chunks])
        assert np.all(self.cols >= 0)
        self.nnz = self.rows.size
        # Envs whose local moves are monotone (the path network: acyclic up to self loops) give an upper
        # triangular kernel in BFS order; then the LU needs no fill-reducing permutation.
        self.upper_triangular = bool(np.all(self.rows <= self.cols))
        # (S, n) selection matrix per agent: sums over joint states that share agent i's local state.
        ones = np.ones(n)
        self._local_sel = [
            sp.csr_matrix((ones, (self.states[:, i], np.arange(n))), shape=(self.n_local_states, n))
            for i in range(n_ag)
        ]

    # ------------------------------------------------------------------------------------- lookups

    @property
    def initial_index(self) -> int:
        return 0

    def index_of_codes(self, codes: np.ndarray) -> np.ndarray:
        pos = np.searchsorted(self._sorted_codes, codes)
        pos = np.minimum(pos, self.n_states - 1)
        found = self._sorted_codes[pos] == codes
        return np.where(found, self._code_order[pos], -1)

    def index(self, joint_states) -> np.ndarray | int:
        """Index of joint state(s): (N,) -> int, (E, N) -> (E,) int64; -1 for an unreachable state."""
        arr = np.asarray(joint_states, dtype=np.int64)
        single = arr.ndim == 1
        arr = arr.reshape(-1, self.n_agents)
        if np.any(arr < 0) or np.any(arr >= self.n_local_states):
            raise ValueError("local states out of range")
        idx = self.index_of_codes(arr @ self._radix)
        return int(idx[0]) if single else idx

    def next_state_probs_full(self) -> np.ndarray:
        """(n, N, A, S) dense P_j(s'_j | s, a_j) for every reachable joint state (expanded from cand)."""
        out = np.zeros((self.n_states, self.n_agents, self.n_local_actions, self.n_local_states))
        for w in range(self.width):
            n_i, j_i = np.nonzero(w < self.counts)  # skip the padding (it repeats s_j with probability 0)
            out[n_i, j_i, :, self.cand[n_i, j_i, w]] = self.cand_probs[n_i, j_i, :, w]
        return out

    # ----------------------------------------------------------------------------- policy context

    def resolve_probs(self, theta: np.ndarray | None = None, probs: np.ndarray | None = None) -> np.ndarray:
        shape = (self.n_agents, self.n_local_states, self.n_local_actions)
        if (theta is None) == (probs is None):
            raise ValueError("pass exactly one of theta (softmax logits) or probs= (action probabilities)")
        if theta is not None:
            theta = np.asarray(theta, dtype=np.float64)
            if theta.shape != shape:
                raise ValueError(f"theta must have shape {shape}, got {theta.shape}")
            return softmax_policy(theta)
        p = np.asarray(probs, dtype=np.float64)
        if p.shape != shape:
            raise ValueError(f"probs must have shape {shape}, got {p.shape}")
        if np.any(p < 0) or np.any(np.abs(p.sum(axis=-1) - 1.0) > 1e-8):
            raise ValueError("probs rows must be probability distributions over actions")
        return p

    def context(self, probs: np.ndarray) -> _PolicyContext:
        """Policy-dependent kernels and factorizations (one-entry cache keyed on the probabilities)."""
        if self._ctx is not None and self._ctx_key is not None and np.array_equal(self._ctx_key, probs):
            return self._ctx
        ctx = _PolicyContext(self, probs)
        self._ctx_key, self._ctx = probs.copy(), ctx
        return ctx


class _PolicyContext:
    """Everything that depends on the policy: P_pi, LU factors per distinct gamma, V, mu."""

    def __init__(self, mdp: JointMDP, probs: np.ndarray):
        self.mdp = mdp
        n, n_ag = mdp.n_states, mdp.n_agents
        self.probs = probs
        self.pi_s = probs[np.arange(n_ag)[None, :], mdp.states]  # (n, N, A)
        kern = np.einsum("nja,njaw->njw", self.pi_s, mdp.cand_probs)  # K_j(cand | s)
        fac = np.empty((mdp.nnz, n_ag))
        for j in range(n_ag):
            fac[:, j] = kern[mdp.rows, j, mdp.offs[:, j].astype(np.int64)]
        self.fac = fac
        vals = np.prod(fac, axis=1)
        self.P = sp.csr_matrix((vals, (mdp.rows, mdp.cols)), shape=(n, n))
        self.rbar = np.einsum("nja,njam->njm", self.pi_s, mdp.rewards)  # (n, N, M)
        self._lu: dict[float, spla.SuperLU] = {}
        self._others: dict[int, sp.csr_matrix] = {}
        self._V: np.ndarray | None = None
        self._mu: np.ndarray | None = None

    def lu(self, gamma: float) -> spla.SuperLU:
        g = float(gamma)
        if g not in self._lu:
            n = self.mdp.n_states
            a = (sp.identity(n, format="csc") - g * self.P).tocsc()
            self._lu[g] = spla.splu(a, permc_spec="NATURAL" if self.mdp.upper_triangular else "COLAMD")
        return self._lu[g]

    def solve(self, rhs: np.ndarray, trans: bool = False) -> np.ndarray:
        """Per objective m: solve (I - gamma^m P)[^T] x_m = rhs[:, m]; rhs (n, M) -> (n, M)."""
        out = np.empty_like(rhs, dtype=np.float64)
        gam = self.mdp.gamma
        for g in np.unique(gam):
            cols = np.nonzero(gam == g)[0]
            out[:, cols] = self.lu(g).solve(np.ascontiguousarray(rhs[:, cols]), trans="T" if trans else "N")
        return out

    def value_of(self, agents) -> np.ndarray:
        """(n, M) value of the reward (1/N) sum_{j in agents} r_j under the policy."""
        r = self.rbar[:, list(agents), :].sum(axis=1) / self.mdp.n_agents
        return self.solve(r)

    @property
    def V(self) -> np.ndarray:
        if self._V is None:
            self._V = self.value_of(range(self.mdp.n_agents))
        return self._V

    @property
    def mu(self) -> np.ndarray:
        if self._mu is None:
            e0 = np.zeros((self.mdp.n_states, self.mdp.n_objectives))
            e0[self.mdp.initial_index, :] = 1.0
            self._mu = self.solve(e0, trans=True)
        return self._mu

    def others(self, i: int) -> sp.csr_matrix:
        """(n*W, n) sparse: row s*W + w, column s' -> prod_{j != i} K_j(s'_j | s), s'_i = cand[s, i, w]."""
        if i not in self._others:
            mdp = self.mdp
            keep = [j for j in range(mdp.n_agents) if j != i]
            vals = np.prod(self.fac[:, keep], axis=1) if keep else np.ones(mdp.nnz)
            r = mdp.rows * mdp.width + mdp.offs[:, i].astype(np.int64)
            shape = (mdp.n_states * mdp.width, mdp.n_states)
            self._others[i] = sp.csr_matrix((vals, (r, mdp.cols)), shape=shape)
        return self._others[i]

    def q_action_averaged(self, i: int, agents) -> np.ndarray:
        """(n, A, M): E[(1/N) sum_t gamma^t sum_{j in agents} r_j | s_0 = s, a_{i,0} = a], a_{-i} ~ pi."""
        mdp = self.mdp
        agents = sorted(set(agents))
        n, n_ag = mdp.n_states, mdp.n_agents
        v = self.V if len(agents) == n_ag else self.value_of(agents)
        t = (self.others(i) @ v).reshape(n, mdp.width, mdp.n_objectives)
        ev = np.einsum("naw,nwm->nam", mdp.cand_probs[:, i], t)  # E[V(s') | s, a_i]
        rest = [j for j in agents if j != i]
        r_now = self.rbar[:, rest, :].sum(axis=1)[:, None, :] if rest else 0.0
        if i in agents:
            r_now = r_now + mdp.rewards[:, i]  # (n, A, M)
        return r_now / n_ag + mdp.gamma[None, None, :] * ev

    def grad_from_q(self, i: int, q: np.ndarray) -> np.ndarray:
        """(M, S, A): sum_s mu(s) pi_i(a|s_i) (q(s, a) - sum_b pi_i(b|s_i) q(s, b)) at row s_i."""
        pi = self.pi_s[:, i, :]  # (n, A)
        base = np.einsum("na,nam->nm", pi, q)
        contrib = self.mu[:, None, :] * pi[:, :, None] * (q - base[:, None, :])  # (n, A, M)
        mdp = self.mdp
        out = self.mdp._local_sel[i] @ contrib.reshape(mdp.n_states, -1)  # (S, A*M)
        return out.reshape(mdp.n_local_states, mdp.n_local_actions, mdp.n_objectives).transpose(2, 0, 1)


@dataclass(frozen=True)
class ExactEvaluation:
    """J (M,), grad (M, N, S, A) = d J^m / d theta, V (M, n_states), mu (M, n_states) (unnormalized
    discounted visitation from s_0), probs (N, S, A) the evaluated policy."""

    J: np.ndarray
    grad: np.ndarray
    V: np.ndarray
    mu: np.ndarray
    probs: np.ndarray


def _ctx(mdp: JointMDP, theta, probs) -> _PolicyContext:
    return mdp.context(mdp.resolve_probs(theta, probs))


def evaluate(
    mdp: JointMDP, theta: np.ndarray | None = None, *, probs: np.ndarray | None = None
) -> ExactEvaluation:
    """Exact J^m = (1/N) sum_i V_i^m(s_0) (own gamma^m per objective) and its policy gradient (Lemma 1)."""
    ctx = _ctx(mdp, theta, probs)
    grad = np.empty((mdp.n_objectives, mdp.n_agents, mdp.n_local_states, mdp.n_local_actions))
    everybody = range(mdp.n_agents)
    for i in everybody:
        grad[:, i] = ctx.grad_from_q(i, ctx.q_action_averaged(i, everybody))
    v = ctx.V
    return ExactEvaluation(
        J=v[mdp.initial_index].copy(), grad=grad, V=v.T.copy(), mu=ctx.mu.T.copy(), probs=ctx.probs.copy()
    )


def _neighbourhood(mdp: JointMDP, i: int, kappa: int | None) -> tuple[int, ...]:
    if kappa is None:
        return tuple(range(mdp.n_agents))
    return khop(mdp.graph, i, kappa)


def action_averaged_q(
    mdp: JointMDP, theta: np.ndarray | None, i: int, kappa: int | None, *, probs: np.ndarray | None = None
) -> np.ndarray:
    """Qhat_i^m(s, a_i) of eq. (7) for every reachable joint state: (M, n_states, A).

    E[(1/N) sum_t (gamma^m)^t sum_{j in N_i^kappa} r_j^m | s_0 = s, a_{i,0} = a_i], a_{-i,0} and all later
    actions drawn from the policy. kappa=None uses every agent (the Qbar_i of the exact gradient).
    """
    if not 0 <= i < mdp.n_agents:
        raise ValueError(f"agent {i} outside 0..{mdp.n_agents - 1}")
    ctx = _ctx(mdp, theta, probs)
    return ctx.q_action_averaged(i, _neighbourhood(mdp, i, kappa)).transpose(2, 0, 1).copy()


def grad_app(
    mdp: JointMDP, theta: np.ndarray | None, kappa: int | None, *, probs: np.ndarray | None = None
) -> np.ndarray:
    """Approximated policy gradient (8) of every agent: (M, N, S, A); block i is grad_{theta_i} J_app,i^m.

    grad_app_i = sum_s mu^m(s) sum_{a_i} pi_i(a_i|s_i) (e_{a_i} - pi_i(.|s_i)) Qhat_i^m(s, a_i) at row s_i.
    """
    ctx = _ctx(mdp, theta, probs)
    out = np.empty((mdp.n_objectives, mdp.n_agents, mdp.n_local_states, mdp.n_local_actions))
    for i in range(mdp.n_agents):
        out[:, i] = ctx.grad_from_q(i, ctx.q_action_averaged(i, _neighbourhood(mdp, i, kappa)))
    return out


def truncation_error(
    mdp: JointMDP, theta: np.ndarray | None, kappa: int, *, probs: np.ndarray | None = None
) -> np.ndarray:
    """(M, N) ||grad_{theta_i} J_app,i^m - grad_{theta_i} J^m||_2 of Theorem 1 (9), exact, for every agent i.

    Qhat_i of (7) and the Qbar_i of the exact gradient are both linear in the set of agents whose rewards they
    sum, so the difference of the two gradients is (minus) the gradient (8) built from the rewards of the agents
    OUTSIDE N_i^kappa alone. Computing that directly keeps errors far below the gradient's own size exact
    (no cancellation between two large gradients); it is 0 once N_i^kappa holds every agent.
    """
    ctx = _ctx(mdp, theta, probs)
    out = np.zeros((mdp.n_objectives, mdp.n_agents))
    for i in range(mdp.n_agents):
        inside = set(_neighbourhood(mdp, i, kappa))
        outside = [j for j in range(mdp.n_agents) if j not in inside]
        if not outside:
            continue
        g = ctx.grad_from_q(i, ctx.q_action_averaged(i, outside))  # (M, S, A)
        out[:, i] = np.sqrt((g**2).sum(axis=(1, 2)))
    return out


def truncation_bound(gamma, reward_bound: float, kappa: int) -> np.ndarray:
    """The right side of Theorem 1 (9) / Lemma 5 (29) per objective: sqrt(2) R / (1 - gamma^m)^2 (gamma^m)^(kappa+1),
    R the reward bound of Assumption 2 (|r_i^m| <= R)."""
    g = np.asarray(gamma, dtype=np.float64).reshape(-1)
    return np.sqrt(2.0) * float(reward_bound) / (1.0 - g) ** 2 * g ** (kappa + 1)


def discounted_visitation(
    mdp: JointMDP, theta: np.ndarray | None = None, *, probs: np.ndarray | None = None
) -> np.ndarray:
    """(M, n_states) mu^m(s) = sum_t (gamma^m)^t Pr(s_t = s | s_0); d^{theta,m} of (5) is (1-gamma^m) mu^m."""
    return _ctx(mdp, theta, probs).mu.T.copy()


def pareto_stationarity(grad: np.ndarray) -> tuple[float, np.ndarray]:
    """min over the simplex of ||sum_m lambda_m grad^m||^2 (Definition 2) -> (value, lambda (M,)).

    grad has the objective on axis 0, any trailing shape (e.g. (M, N, S, A)).
    """
    g = np.asarray(grad, dtype=np.float64)
    flat = g.reshape(g.shape[0], -1)
    lam, val = min_norm_weights(flat @ flat.T)
    return val, lam
