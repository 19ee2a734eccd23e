"""One agent of Algorithm 3 as a transport-agnostic state machine.

`DistributedAgent.iteration(t)` is a generator. It yields requests and is sent the responses:

    EnvRequest(t, h, actions)            -> EnvResponse(states (E,), rewards (E, M) | None)
    NeighbourRequest(t, phase, rnd, out) -> dict {neighbour id: payload} of what arrived

A host (the in-process engine, or the Zenoh agent process) only carries these payloads; the
agent never sees a transport. Because both hosts drive this same generator with the same
inputs, they produce the same bits.

One policy iteration t (Algorithm 3):
 1. rollout: E = critic_episodes + actor_episodes episodes from s_0, stepped together for H steps.
    Critic episodes act with pi^eps (Algorithm 1, line 3), actor episodes with pi_theta (line 8).
    Actions depend on the agent's own state only, so no neighbour data is needed while acting.
 2. relay (kappa rounds): trajectories (states of all episodes, rewards of the critic episodes)
    travel hop by hop, so that agent i ends with those of every j in N_i^kappa (Alg. 1 line 5,
    Alg. 3 line 9).
 3. critic: TD(0) on the critic episodes with the local TD error (12).
 4. actor: g_i^m from (13)-(14) on the actor episodes.
 5. lambda-hat: Algorithm 2 (K_lambda Frank-Wolfe steps, each with M parallel consensus runs of
    L Metropolis rounds) or Gram mode (one consensus of L rounds on the local Gram matrix).
 6. updates (17) and (18).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .actor import critic_baseline, policy_gradient_estimate
from .consensus import RatioConsensus, metropolis_step
from .critic import SparseLinearQ
from .features import OneHotFeatures
from .graph import Graph, khop, metropolis_row
from .minnorm import frank_wolfe_update, frank_wolfe_weights, min_norm_weights
from .params import AlgorithmParams
from .policy import exploration_policy, kl_trust_region_scale, sample_actions, softmax_policy
from .schedule import CONSENSUS_VALUE, PHASE_ALG2, PHASE_GRAM, PHASE_RELAY, relay_plan, state_dtype

# Seed-sequence spawn keys: one independent stream per purpose (and per agent).
STREAM_ENV = 0
STREAM_AGENT_ACTIONS = 1
STREAM_AGENT_INIT = 2
STREAM_UNIFORM_ITERATE = 3



# A consensus result with an entry beyond this (or not a number) can only come from a neighbour's absurd values:
# honest Gram entries and lambdas are many orders smaller, and near 1e308 LAPACK's norms overflow (lstsq then hung).
SANE_LIMIT = 1e150


def _sane(x: np.ndarray) -> bool:
    return bool(np.all(np.abs(x) <= SANE_LIMIT))  # NaN fails the comparison


def agent_rng(seed: int, stream: int, agent_id: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, agent_id)))


def uniform_iterate(seed: int, iterations: int) -> int:
    """T-hat of Algorithm 3 line 17, drawn uniformly from 1..T; every agent draws the same one."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(STREAM_UNIFORM_ITERATE,)))
    return int(rng.integers(1, iterations + 1))


@dataclass(frozen=True)
class EnvRequest:
    t: int
    h: int  # -1: ask for s_0 (no actions); 0..H-1: actions for step h
    actions: np.ndarray | None


@dataclass(frozen=True)
class EnvResponse:
    states: np.ndarray  # (E,) own local state after the step (s_0 for h = -1)
    rewards: np.ndarray | None  # (E, M) own reward of step h (None for h = -1)


@dataclass(frozen=True)
class NeighbourRequest:
    t: int
    phase: str
    rnd: int
    outgoing: dict[int, dict]  # neighbour id -> payload


@dataclass(frozen=True)
class EnvSpec:
    """What an agent knows about the environment: sizes and discounts, not the dynamics."""

    n_agents: int
    n_local_states: int
    n_local_actions: int
    gamma: tuple[float, ...]

    @property
    def n_objectives(self) -> int:
        return len(self.gamma)


@dataclass
class IterationReport:
    """Diagnostics of one agent after iteration t (for metrics; not used by the algorithm)."""

    t: int
    agent_id: int
    lambda_hat: np.ndarray
    lam: np.ndarray
    g_sq_norm: float  # ||g_{i,t}||^2 with g_{i,t} = sum_m lambda_t^m g_{i,t}^m
    g_obj_sq_norms: np.ndarray  # (M,) ||g_{i,t}^m||^2
    critic_keys: int
    consensus_value: np.ndarray | None = None  # the last averaged quantity (y of Algorithm 2 or the Gram matrix)
    missing: dict[str, int] = field(default_factory=dict)
    step_scale: float = 1.0  # the trust region's factor c on eta_theta g_{i,t} (1: not clipped)


class DistributedAgent:
    """Agent i of Algorithm 3."""

    def __init__(self, agent_id: int, graph: Graph, env_spec: EnvSpec, params: AlgorithmParams, seed: int):
        self.id = agent_id
        self.graph = graph
        self.spec = env_spec
        self.params = params
        self.seed = seed
        self.gamma = np.asarray(env_spec.gamma, dtype=np.float64)
        self.neighbours = graph.neighbours(agent_id)
        self.members = khop(graph, agent_id, params.kappa)  # N_i^kappa, i included, sorted
        self.weights = metropolis_row(graph, agent_id)
        self.features = OneHotFeatures(len(self.members), env_spec.n_local_states, env_spec.n_local_actions)
        self.critic = SparseLinearQ(env_spec.n_objectives)
        self._action_rng = agent_rng(seed, STREAM_AGENT_ACTIONS, agent_id)
        init_rng = agent_rng(seed, STREAM_AGENT_INIT, agent_id)
        self.theta = params.theta_init_std * init_rng.standard_normal(
            (env_spec.n_local_states, env_spec.n_local_actions)
        )
        m = env_spec.n_objectives
        self.lam = params.initial_lambda(m)  # lambda_{i,0}
        self.t_hat = uniform_iterate(seed, params.iterations) if params.keep_uniform_iterate else None
        self.theta_at_t_hat: np.ndarray | None = None
        self.last_report: IterationReport | None = None
        self.last_member_states: np.ndarray | None = None
        self._last_consensus_value: np.ndarray | None = None
        self.completed_iterations = 0
        self.insane_consensus = 0  # consensus results replaced because a neighbour's values made them absurd (_sane)
        self._relay_plan = relay_plan(graph, agent_id, params.kappa)  # the schedule's, shared with the hosts
        self._state_dtype = state_dtype(env_spec.n_local_states)

    # ----- helpers -----
    def _act(self, states: np.ndarray, pi_eps: np.ndarray, pi: np.ndarray) -> np.ndarray:
        """Actions for all E episodes: pi^eps for critic episodes, pi_theta for actor episodes (the tables of
        exploration_policy and softmax_policy of this iteration's theta)."""
        n_c = self.params.critic_episodes
        probs = np.empty((len(states), self.spec.n_local_actions))
        probs[:n_c] = pi_eps[states[:n_c]]
        probs[n_c:] = pi[states[n_c:]]
        return sample_actions(probs, self._action_rng)

    def iteration(self, t: int):
        """Generator running policy iteration t (see the module docstring)."""
        p = self.params
        n_c, horizon = p.critic_episodes, p.horizon
        missing: dict[str, int] = {}

        # 1. rollout
        resp = yield EnvRequest(t, -1, None)
        states = np.empty((p.episodes, horizon), dtype=np.int64)
        actions = np.empty((p.episodes, horizon), dtype=np.int64)
        rewards = np.empty((p.episodes, horizon, self.spec.n_objectives))
        current = np.asarray(resp.states, dtype=np.int64)
        pi_eps, pi = exploration_policy(self.theta, p.epsilon), softmax_policy(self.theta)  # theta is fixed here
        for h in range(horizon):
            states[:, h] = current
            actions[:, h] = self._act(current, pi_eps, pi)
            resp = yield EnvRequest(t, h, actions[:, h].copy())
            rewards[:, h] = resp.rewards
            current = np.asarray(resp.states, dtype=np.int64)

        # 2. relay kappa hops; each hop takes relay_repeats rounds, and every message acknowledges what the
        #    sender holds ("have"), so later rounds re-send only what a neighbour is still missing.
        known = {self.id: {"s": states.astype(self._state_dtype), "r": rewards[:n_c]}}
        for hop, sends in enumerate(self._relay_plan):
            acked: dict[int, set[int]] = {n: set() for n in self.neighbours}
            for rep in range(p.relay_repeats):
                outgoing = {}
                for n in self.neighbours:
                    todo = [j for j in sends.get(n, ()) if j in known and j not in acked[n]]
                    outgoing[n] = {"traj": {j: known[j] for j in todo}, "have": sorted(known)}
                received = yield NeighbourRequest(t, PHASE_RELAY, hop * p.relay_repeats + rep, outgoing)
                for n, msg in received.items():
                    acked.setdefault(n, set()).update(int(x) for x in msg["have"])
                    for j, traj in msg["traj"].items():
                        known.setdefault(int(j), traj)
        absent = [j for j in self.members if j not in known]
        if absent:
            # A hop did not deliver before its deadline: without s_{N_i^kappa} there are no features, so
            # this agent skips its critic and actor step (g_i = 0) but still takes part in consensus.
            missing[PHASE_RELAY] = len(absent)
            g = np.zeros((self.spec.n_objectives,) + self.theta.shape)
        else:
            member_states = np.stack([np.asarray(known[j]["s"], dtype=np.int64) for j in self.members], axis=-1)
            keys = self.features.keys(member_states, actions)  # (E, H)
            self.last_member_states = member_states  # s_{N_i^kappa} of every step, for diagnostics and tests

            # 3. critic (Algorithm 1); the TD reward is (1/N) sum_{j in N_i^kappa} r_j (12)
            if not p.critic_warm_start:
                self.critic.reset()
            rbar = sum(np.asarray(known[j]["r"]) for j in self.members) / self.spec.n_agents
            self.critic.td0(keys[:n_c, :, None], rbar, self.gamma, p.eta_w,
                           visit_harmonic=p.eta_w_schedule == "visit_harmonic")

            # 4. actor (13)-(14)
            q = self.critic.values(keys[n_c:, :, None])  # (M, B, H)
            baseline = None
            if p.actor_baseline == "critic_value":  # the action has stride 1 in the key: swap it for every a
                all_actions = (keys[n_c:] - actions[n_c:])[..., None] + np.arange(self.spec.n_local_actions)
                baseline = critic_baseline(self.theta, states[n_c:], self.critic.values(all_actions[..., None]))
            g = policy_gradient_estimate(self.theta, states[n_c:], actions[n_c:], q, self.gamma, baseline)
        g_flat = g.reshape(self.spec.n_objectives, -1)

        # 5. lambda-hat (and, with lambda_consensus, the network's estimate of lambda_{t-1})
        if p.consensus == "algorithm2":
            lam_hat, lam_prev = yield from self._algorithm2(t, g_flat, missing)
        else:
            lam_hat, lam_prev = yield from self._gram_mode(t, g_flat, missing)

        if not (_sane(lam_hat) and _sane(lam_prev)):  # as in _gram_mode: a neighbour's absurd consensus values
            self.insane_consensus += 1
            lam_hat = lam_hat if _sane(lam_hat) else np.full(len(self.lam), 1.0 / len(self.lam))
            lam_prev = lam_prev if _sane(lam_prev) else self.lam

        # 6. updates (17), (18)
        eta_l = p.eta_lambda_at(t)
        self.lam = (1.0 - eta_l) * lam_prev + eta_l * lam_hat
        direction = np.tensordot(self.lam, g, axes=1)  # g_{i,t} = sum_m lambda_t^m g_{i,t}^m
        if self.t_hat == t:
            self.theta_at_t_hat = self.theta.copy()  # theta_{T-hat}: the policy iteration T-hat ran with
        step = p.eta_theta * direction
        step_scale = 1.0
        if p.max_policy_kl != "off":  # trust region on agent i's own policy change (local information only)
            step_scale = kl_trust_region_scale(self.theta, step, p.max_policy_kl)
        self.theta = self.theta + step_scale * step
        self.completed_iterations = t
        self.last_report = IterationReport(
            t=t, agent_id=self.id, lambda_hat=lam_hat, lam=self.lam.copy(),
            g_sq_norm=float(np.sum(direction**2)), g_obj_sq_norms=np.sum(g_flat**2, axis=1),
            critic_keys=self.critic.n_keys, consensus_value=self._last_consensus_value, missing=missing,
            step_scale=step_scale,
        )

    def _consensus(self, t: int, phase: str, rnd0: int, value: np.ndarray, key: str, missing: dict):
        """L Metropolis rounds on `value`; yields one NeighbourRequest per round.

        protocol "ratio": robust ratio consensus (a lost message's mass arrives with the next one).
        protocol "metropolis": Metropolis averaging (16); a neighbour whose value did not arrive before the
        round's deadline is replaced by the last value received from it in this run (footnote 1 of the
        paper), or by the agent's own value if none came yet.
        Missing messages are counted in `missing`.
        """
        if self.params.consensus_protocol == "ratio":
            ratio = RatioConsensus(self.id, self.neighbours, value)
            for rnd in range(self.params.consensus_rounds):
                outgoing = dict.fromkeys(self.neighbours, ratio.message())  # one payload, broadcast; key unused
                received = yield NeighbourRequest(t, phase, rnd0 + rnd, outgoing)
                ratio.receive(received)
                self._count_missing(missing, phase, received)
            self._last_consensus_value = ratio.estimate()
            return self._last_consensus_value
        last: dict[int, np.ndarray] = {}
        for rnd in range(self.params.consensus_rounds):
            payload = {key: value}  # one object for all neighbours: the same value is broadcast
            outgoing = dict.fromkeys(self.neighbours, payload)
            received = yield NeighbourRequest(t, phase, rnd0 + rnd, outgoing)
            for j, msg in received.items():
                last[j] = np.asarray(msg[key])
            self._count_missing(missing, phase, received)
            value = metropolis_step(self.id, value, {j: last.get(j, value) for j in self.neighbours}, self.weights)
        self._last_consensus_value = value
        return value

    def _consensus_with_lambda(self, t: int, phase: str, rnd0: int, value: np.ndarray, key: str,
                               lam_prev: np.ndarray, missing: dict):
        """One consensus run on `value`; with params.lambda_consensus lambda_prev rides along, appended as the last
        M entries (a vector) or the last row (a matrix): schedule.consensus_shape. Returns (value, lambda_prev)."""
        if not self.params.lambda_consensus:
            value = yield from self._consensus(t, phase, rnd0, value, key, missing)
            return value, lam_prev
        n = len(value)
        tail = lam_prev if value.ndim == 1 else lam_prev[None, :]
        both = yield from self._consensus(t, phase, rnd0, np.concatenate([value, tail]), key, missing)
        self._last_consensus_value = both[:n]
        return both[:n], both[n:].reshape(lam_prev.shape)

    def _count_missing(self, missing: dict, phase: str, received: dict) -> None:
        absent = sum(1 for j in self.neighbours if j not in received)
        if absent:
            missing[phase] = missing.get(phase, 0) + absent

    def _algorithm2(self, t: int, g_flat: np.ndarray, missing: dict | None = None):
        """Algorithm 2: Frank-Wolfe on (15) with consensus-averaged gradients of J^g.

        Returns (lambda-hat_t, the lambda_{t-1} update (17) starts from). With lambda_consensus every run also
        averages lambda_{t-1} (the last M of its 2M values; each run starts from the previous run's estimate)."""
        p = self.params
        m = self.spec.n_objectives
        missing = {} if missing is None else missing
        lam = np.full(m, 1.0 / m)
        lam_prev = self.lam
        for k in range(p.k_lambda):
            x = lam @ g_flat  # x_{i,t}(k) = sum_m lambda_{i,m}(k) g_{i,t}^m
            y = g_flat @ x  # y_{i,t}^m(k, 0) = <x_{i,t}(k), g_{i,t}^m>, the M runs side by side
            y, lam_prev = yield from self._consensus_with_lambda(t, PHASE_ALG2, k * p.consensus_rounds, y,
                                                                 CONSENSUS_VALUE[PHASE_ALG2], lam_prev, missing)
            lam = frank_wolfe_update(lam, y, k)
        return lam, lam_prev

    def _gram_mode(self, t: int, g_flat: np.ndarray, missing: dict | None = None):
        """Gram mode: average the local Gram matrices, then solve the M x M problem (15) locally.

        Returns (lambda-hat_t, the lambda_{t-1} update (17) starts from); with lambda_consensus lambda_{t-1} is
        averaged as an extra row of the Gram matrix."""
        missing = {} if missing is None else missing
        local = g_flat @ g_flat.T
        gram, lam_prev = yield from self._consensus_with_lambda(t, PHASE_GRAM, 0, local, CONSENSUS_VALUE[PHASE_GRAM],
                                                                self.lam, missing)
        if not _sane(gram):  # only a neighbour's absurd values get here: solve on what this agent knows itself
            self.insane_consensus += 1
            gram = local if _sane(local) else np.eye(len(local))
        if self.params.gram_solver == "exact":
            return min_norm_weights(gram)[0], lam_prev
        return frank_wolfe_weights(gram, self.params.k_lambda), lam_prev

    def policy_probs(self) -> np.ndarray:
        return softmax_policy(self.theta)

    # ----- checkpoints (crash and restart) -----
    CHECKPOINT_VERSION = 1

    def checkpoint(self) -> dict:
        """Everything that evolves across iterations, as arrays and plain values (no I/O here).

        Taken between iterations; `restore` of it continues bit for bit as if never interrupted.
        """
        rng_state = self._action_rng.bit_generator.state
        return {
            "version": self.CHECKPOINT_VERSION,
            "agent_id": self.id,
            "seed": self.seed,
            "completed_iterations": self.completed_iterations,
            "theta": self.theta.copy(),
            "lam": self.lam.copy(),
            "theta_at_t_hat": None if self.theta_at_t_hat is None else self.theta_at_t_hat.copy(),
            "critic": self.critic.export(),
            # 128-bit generator words do not fit msgpack/npz integers: keep them as text
            "rng_state": _stringify_ints(rng_state),
        }

    def restore(self, ckpt: dict) -> None:
        if ckpt.get("version") != self.CHECKPOINT_VERSION:
            raise ValueError(f"checkpoint version {ckpt.get('version')} != {self.CHECKPOINT_VERSION}")
        if ckpt["agent_id"] != self.id or ckpt["seed"] != self.seed:
            raise ValueError(f"checkpoint of agent {ckpt['agent_id']} seed {ckpt['seed']} given to agent "
                             f"{self.id} seed {self.seed}")
        theta = np.asarray(ckpt["theta"], dtype=np.float64)
        if theta.shape != self.theta.shape:
            raise ValueError(f"checkpoint theta shape {theta.shape} != {self.theta.shape}")
        self.completed_iterations = int(ckpt["completed_iterations"])
        self.theta = theta.copy()
        self.lam = np.asarray(ckpt["lam"], dtype=np.float64).copy()
        t_hat = ckpt.get("theta_at_t_hat")
        self.theta_at_t_hat = None if t_hat is None else np.asarray(t_hat, dtype=np.float64).copy()
        self.critic = SparseLinearQ.from_export(ckpt["critic"])
        self._action_rng.bit_generator.state = _unstringify_ints(ckpt["rng_state"])


def _stringify_ints(obj):
    if isinstance(obj, dict):
        return {k: _stringify_ints(v) for k, v in obj.items()}
    if isinstance(obj, bool) or not isinstance(obj, int):
        return obj
    return {"__int__": str(obj)}


def _unstringify_ints(obj):
    if isinstance(obj, dict):
        if set(obj) == {"__int__"}:
            return int(obj["__int__"])
        return {k: _unstringify_ints(v) for k, v in obj.items()}
    return obj
