"""Critic and actor of the distributed algorithm against the exact joint MDP (small N)."""

from __future__ import annotations

import numpy as np

from momarl.coordinator_free.actor import policy_gradient_estimate
from momarl.coordinator_free.exact import JointMDP, action_averaged_q, discounted_visitation, evaluate
from momarl.coordinator_free.graph import ring
from momarl.coordinator_free.params import AlgorithmParams
from momarl.coordinator_free.policy import exploration_policy, sample_actions, softmax_policy
from momarl.env_server.path_network import PathNetworkEnv
from momarl.launch.engine import DistributedEngine


def _critic_errors(n_agents: int, iterations: int, checkpoints: tuple[int, ...], schedule: str, seed: int = 11):
    """Train only the critic (eta_theta ~ 0 keeps the policy fixed) and return, per checkpoint, the
    visitation-weighted relative RMS error of every agent's learned Q against the exact action-averaged
    Q (7) of the exploration policy, on a ring where kappa = 1 covers everybody (tabular features)."""
    env = PathNetworkEnv(n_agents=n_agents, graph=ring(n_agents))
    params = AlgorithmParams(iterations=iterations, horizon=10, critic_episodes=30, actor_episodes=1, epsilon=0.2,
                             eta_w=0.05, eta_w_schedule=schedule, eta_theta=1e-12, consensus_rounds=0,
                             k_lambda=1, theta_init_std=0.5)
    eng = DistributedEngine(env, params, seed=seed)
    theta0 = eng.theta()
    mdp = JointMDP(env)
    probs = exploration_policy(theta0, params.epsilon)
    mu = discounted_visitation(mdp, probs=probs)[0]  # all gammas are equal here
    out = []
    for t in range(1, iterations + 1):
        eng.run_iteration(t)
        if t not in checkpoints:
            continue
        assert np.abs(eng.theta() - theta0).max() < 1e-9  # the policy stayed put: policy evaluation
        errs = []
        for agent in eng.agents:
            q_true = action_averaged_q(mdp, None, agent.id, 1, probs=probs)  # (M, n, A)
            n, a_n = q_true.shape[1], q_true.shape[2]
            keys = agent.features.keys(np.repeat(mdp.states, a_n, axis=0)[:, list(agent.members)],
                                       np.tile(np.arange(a_n), n))
            q_learned = agent.critic.weights_of(keys).reshape(q_true.shape)
            weight = mu[:, None] * probs[agent.id][mdp.states[:, agent.id]]  # visitation of (s, a_i)
            weight = weight / weight.sum()
            err = np.sqrt((weight[None] * (q_learned - q_true) ** 2).sum(axis=(1, 2)))
            scale = np.sqrt((weight[None] * q_true**2).sum(axis=(1, 2)))
            assert np.all(scale > 0.5)  # an untrained critic (w = 0) has relative error 1
            errs.append(err / scale)
        out.append(np.array(errs))
    return out


def test_critic_converges_to_the_exact_local_q_n2():
    (err,) = _critic_errors(2, 400, (400,), "visit_harmonic")
    assert err.max() < 0.06, err


def test_critic_error_shrinks_with_samples_n3_both_step_rules():
    early, late = _critic_errors(3, 240, (30, 240), "visit_harmonic")
    assert late.max() < 0.6 * early.min(), (early, late)
    assert late.max() < 0.35, late
    # The paper's constant rate creeps up from w = 0 on rarely visited keys: slower, but it converges too.
    early, late = _critic_errors(3, 240, (30, 240), "constant")
    assert late.max() < 0.85 * early.min(), (early, late)


def test_actor_estimate_matches_exact_gradient_n3_ring():
    """(13)-(14) with the exact Q-hat as critic is an unbiased estimate of grad J^m (N = 3 ring, kappa = 1
    covers everybody, so there is no truncation bias; H = 40 leaves a negligible tail since every agent
    is absorbed long before). Tolerance from the sample standard error of the B episode estimates."""
    env = PathNetworkEnv(n_agents=3, graph=ring(3))
    rng = np.random.default_rng(5)
    theta = 0.5 * rng.standard_normal((3, 18, 4))
    mdp = JointMDP(env)
    exact = evaluate(mdp, theta).grad  # (M, N, S, A)
    q_hat = [action_averaged_q(mdp, theta, i, 1) for i in range(3)]  # (M, n_states, A)
    episodes, horizon = 4000, 40
    states = np.empty((episodes, horizon, 3), dtype=np.int64)
    actions = np.empty_like(states)
    s = np.repeat(env.initial_states()[None], episodes, axis=0)
    pi = softmax_policy(theta)
    for h in range(horizon):
        states[:, h] = s
        actions[:, h] = sample_actions(pi[np.arange(3), s], rng)
        s, _ = env.step(s, actions[:, h], rng)
    idx = mdp.index(states.reshape(-1, 3)).reshape(episodes, horizon)
    assert np.all(idx >= 0)
    gamma = np.asarray(env.gamma)
    z2 = []
    for i in range(3):
        q = q_hat[i][:, idx, actions[:, :, i]]  # (M, B, H)
        per_episode = np.stack([policy_gradient_estimate(theta[i], states[b:b + 1, :, i], actions[b:b + 1, :, i],
                                                         q[:, b:b + 1], gamma) for b in range(episodes)])
        mean = per_episode.mean(axis=0)
        se = per_episode.std(axis=0, ddof=1) / np.sqrt(episodes)
        live = se > 1e-12
        assert np.all(np.abs(exact[:, i][~live]) < 1e-9)  # never-visited entries: both zero
        diff = np.abs(mean - exact[:, i])
        assert np.all(diff[live] <= 5 * se[live] + 1e-9), float((diff[live] / se[live]).max())
        z2.append(((mean - exact[:, i])[live] / se[live]) ** 2)
    z2 = np.concatenate(z2)
    # A biased estimator shows up as a mean squared z-score well above 1.
    assert 0.5 < z2.mean() < 1.6, z2.mean()
    assert np.abs(exact).max() > 0.01  # the gradient is not trivially zero
