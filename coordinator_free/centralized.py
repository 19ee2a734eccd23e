"""Centralized baseline of Section 5: a multi-objective actor-critic in the style of MOAC
(Zhou et al., 2024) with a linear critic over the *global* state-action space.

One learner sees the joint state and joint action. Same policy class (the product of the agents'
tabular softmax policies), same sample budget per iteration as the distributed algorithm
(critic_episodes with pi^eps, actor_episodes with pi_theta, horizon H), same TD rule and
gradient estimator; what differs is the critic and the weights:

- critic features: concatenated per-agent one-hots of (s_j, a_j) plus a bias, i.e.
  Q^m(s, a) = w_0^m + sum_j w_j^m[s_j, a_j], dimension 1 + N |S_i| |A_i|; TD reward
  (1/N) sum_j r_j^m. This is a linear approximation of the global Q^m (4); it cannot represent
  interactions between agents, which is the approximation error the paper points to.
- policy gradient: (14) with that global Q-hat for every agent's block (minus the same actor_baseline as the
  distributed agents use, with agent i's action swapped in the global Q-hat).
- multi-gradient weights: lambda-hat is the exact min-norm solution of (15) on the full gradients
  (no consensus needed: the learner holds every block), then (17) and (18), with the same trust region
  (max_policy_kl) on every agent's block as the distributed agents apply to their own.
"""

from __future__ import annotations

import numpy as np

from .actor import critic_baseline, policy_gradient_estimate
from .agent import STREAM_AGENT_ACTIONS, STREAM_AGENT_INIT, EnvSpec, agent_rng
from .critic import SparseLinearQ
from .minnorm import min_norm_weights
from .params import AlgorithmParams
from .policy import exploration_policy, kl_trust_region_scale, sample_actions, softmax_policy

CENTRAL_ID = -1  # stream id of the single learner


class CentralizedMOAC:
    def __init__(self, env_spec: EnvSpec, params: AlgorithmParams, seed: int):
        self.spec = env_spec
        self.params = params
        self.gamma = np.asarray(env_spec.gamma, dtype=np.float64)
        n, s, a = env_spec.n_agents, env_spec.n_local_states, env_spec.n_local_actions
        self._rng = agent_rng(seed, STREAM_AGENT_ACTIONS, 2**31 + 1)
        init = agent_rng(seed, STREAM_AGENT_INIT, 2**31 + 1)
        self.theta = params.theta_init_std * init.standard_normal((n, s, a))
        self.critic = SparseLinearQ(env_spec.n_objectives)
        self.lam = params.initial_lambda(env_spec.n_objectives)
        self._offsets = 1 + np.arange(n, dtype=np.int64) * (s * a)  # key 0 is the bias
        self.last_lambda_hat = self.lam.copy()
        self.last_g_sq_norm = 0.0

    def feature_keys(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """(..., N) joint states and actions -> (..., N + 1) active keys (bias first)."""
        per_agent = self._offsets + states * self.spec.n_local_actions + actions
        bias = np.zeros(states.shape[:-1] + (1,), dtype=np.int64)
        return np.concatenate([bias, per_agent], axis=-1)

    def act(self, states: np.ndarray) -> np.ndarray:
        """Joint actions (E, N): pi^eps in the critic episodes, pi_theta in the actor episodes."""
        n_c = self.params.critic_episodes
        agents = np.arange(self.spec.n_agents)
        probs = np.empty(states.shape + (self.spec.n_local_actions,))
        probs[:n_c] = exploration_policy(self.theta, self.params.epsilon)[agents, states[:n_c]]
        probs[n_c:] = softmax_policy(self.theta)[agents, states[n_c:]]
        return sample_actions(probs, self._rng)

    def _baseline(self, i: int, states: np.ndarray, keys: np.ndarray) -> np.ndarray | None:
        """actor_baseline for agent i's block: sum_b pi_i(b|s_i) Qhat(s, (b, a_{-i})), the global Q-hat with agent
        i's own action swapped for each b (the others' actions as sampled: independent of a_i under the product
        policy, so the baseline is action-independent for agent i). (M, B, H) or None."""
        if self.params.actor_baseline == "none":
            return None
        n_a = self.spec.n_local_actions
        swapped = np.repeat(keys[..., None, :], n_a, axis=-2)  # (B, H, A, N + 1)
        swapped[..., i + 1] = (self._offsets[i] + states[..., i] * n_a)[..., None] + np.arange(n_a)
        return critic_baseline(self.theta[i], states[..., i], self.critic.values(swapped))

    def learn(self, t: int, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """One policy iteration from the batch: states, actions (E, H, N), rewards (E, H, N, M)."""
        p = self.params
        n_c = p.critic_episodes
        keys = self.feature_keys(states, actions)  # (E, H, N + 1)
        if not p.critic_warm_start:
            self.critic.reset()
        self.critic.td0(keys[:n_c], rewards[:n_c].mean(axis=2), self.gamma, p.eta_w,
                           visit_harmonic=p.eta_w_schedule == "visit_harmonic")
        q = self.critic.values(keys[n_c:])  # (M, B, H)
        g = np.stack(
            [policy_gradient_estimate(self.theta[i], states[n_c:, :, i], actions[n_c:, :, i], q, self.gamma,
                                      self._baseline(i, states[n_c:], keys[n_c:]))
             for i in range(self.spec.n_agents)],
            axis=1,
        )  # (M, N, S, A)
        g_flat = g.reshape(self.spec.n_objectives, -1)
        lam_hat, _ = min_norm_weights(g_flat @ g_flat.T)
        eta_l = p.eta_lambda_at(t)
        self.lam = (1.0 - eta_l) * self.lam + eta_l * lam_hat
        direction = np.tensordot(self.lam, g, axes=1)
        step = p.eta_theta * direction
        if p.max_policy_kl != "off":  # the distributed agents' rule, on every agent's block of the product policy
            step = np.stack([kl_trust_region_scale(self.theta[i], step[i], p.max_policy_kl) * step[i]
                             for i in range(self.spec.n_agents)])
        self.theta = self.theta + step
        self.last_lambda_hat = lam_hat
        self.last_g_sq_norm = float(np.sum(direction**2))
