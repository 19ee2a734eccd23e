"""The actor estimate (14) with the critic-value baseline (actor_baseline = "critic_value") against its definition:
per sample, and in expectation over every trajectory of a tiny MDP (the baseline leaves E[g] unchanged)."""

from __future__ import annotations

import itertools

import numpy as np

from momarl.coordinator_free.actor import critic_baseline, policy_gradient_estimate
from momarl.coordinator_free.agent import EnvSpec
from momarl.coordinator_free.centralized import CentralizedMOAC
from momarl.coordinator_free.critic import SparseLinearQ
from momarl.coordinator_free.features import OneHotFeatures
from momarl.coordinator_free.params import AlgorithmParams
from momarl.coordinator_free.policy import score_function, softmax_policy

GAMMA = np.array([0.9, 0.6])


def _tiny(seed: int = 0):
    """One agent, 3 states, 2 actions: a random kernel P (S, A, S), logits theta (S, A), a fixed critic Q (M, S, A)."""
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(3), size=(3, 2))
    theta = rng.normal(size=(3, 2))
    q = rng.normal(loc=-2.0, scale=0.3, size=(2, 3, 2))  # on the scale of the path network's Q-hat
    return p, theta, q


def _closed_form(pi, p, q, horizon):
    """sum_h gamma^h sum_s d_h(s) pi(.|s) (Q(s, .) - V(s)): the estimate's expectation, from the exact occupancy."""
    occupancy = np.zeros((horizon, 3))
    occupancy[0, 0] = 1.0
    for h in range(1, horizon):
        occupancy[h] = np.einsum("s,sa,sat->t", occupancy[h - 1], pi, p)
    closed = np.zeros((2, 3, 2))
    for m, h, s in itertools.product(range(2), range(horizon), range(3)):
        closed[m, s] += GAMMA[m] ** h * occupancy[h, s] * pi[s] * (q[m, s] - pi[s] @ q[m, s])
    return closed


def test_baseline_estimate_matches_its_definition_per_sample():
    rng = np.random.default_rng(1)
    s_n, a_n, b, h = 4, 3, 3, 5
    theta = rng.normal(size=(s_n, a_n))
    states = rng.integers(0, s_n, size=(b, h))
    actions = rng.integers(0, a_n, size=(b, h))
    q_all = rng.normal(size=(2, b, h, a_n))  # Q-hat at every own action of each sample
    q = np.take_along_axis(q_all, np.broadcast_to(actions[None, ..., None], (2, b, h, 1)), -1)[..., 0]
    base = critic_baseline(theta, states, q_all)
    got = policy_gradient_estimate(theta, states, actions, q, GAMMA, base)
    pi = softmax_policy(theta)
    want = np.zeros((2, s_n, a_n))
    for m, bb, hh in itertools.product(range(2), range(b), range(h)):
        v = sum(pi[states[bb, hh], a] * q_all[m, bb, hh, a] for a in range(a_n))  # sum_a pi(a|s) Q-hat(s, a)
        want[m] += GAMMA[m] ** hh * (q[m, bb, hh] - v) * score_function(theta, states[bb, hh], actions[bb, hh]) / b
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def _estimates(theta, q, states, actions, baseline: bool):
    qs = q[:, states, actions]
    base = critic_baseline(theta, states, q[:, states, :]) if baseline else None
    return policy_gradient_estimate(theta, states, actions, qs, GAMMA, base)


def test_baseline_leaves_the_exact_expectation_unchanged():
    """E[g] over all trajectories of H = 3 steps from s_0 = 0, enumerated with their probabilities: the same with and
    without the baseline, and equal to sum_h gamma^h sum_s Pr(s_h = s) sum_a pi(a|s) (e_a - pi(.|s)) Q-hat(s, a)."""
    p, theta, q = _tiny()
    pi = softmax_policy(theta)
    horizon = 3
    exp_plain = np.zeros((2, 3, 2))
    exp_base = np.zeros((2, 3, 2))
    for traj in itertools.product(range(2), range(3), range(2), range(3), range(2)):
        a0, s1, a1, s2, a2 = traj
        states, actions = np.array([[0, s1, s2]]), np.array([[a0, a1, a2]])
        prob = pi[0, a0] * p[0, a0, s1] * pi[s1, a1] * p[s1, a1, s2] * pi[s2, a2]
        exp_plain += prob * _estimates(theta, q, states, actions, baseline=False)
        exp_base += prob * _estimates(theta, q, states, actions, baseline=True)
    closed = _closed_form(pi, p, q, horizon)
    np.testing.assert_allclose(exp_plain, closed, atol=1e-12)
    np.testing.assert_allclose(exp_base, closed, atol=1e-12)


def test_baseline_estimate_is_unbiased_to_sampling_error_and_has_less_variance():
    p, theta, q = _tiny(2)
    pi = softmax_policy(theta)
    rng = np.random.default_rng(5)
    n, horizon = 4000, 3
    states = np.zeros((n, horizon), dtype=np.int64)
    actions = np.zeros((n, horizon), dtype=np.int64)
    for h in range(horizon):
        actions[:, h] = (rng.random(n)[:, None] > np.cumsum(pi[states[:, h]], axis=1)).sum(1)
        if h + 1 < horizon:
            cdf = np.cumsum(p[states[:, h], actions[:, h]], axis=1)
            states[:, h + 1] = np.minimum((rng.random(n)[:, None] > cdf).sum(1), 2)
    per_ep = {b: np.stack([_estimates(theta, q, states[e:e + 1], actions[e:e + 1], b) for e in range(n)])
              for b in (False, True)}
    closed = _closed_form(pi, p, q, horizon)
    for b in (False, True):
        mean, se = per_ep[b].mean(0), per_ep[b].std(0, ddof=1) / np.sqrt(n)
        assert np.all(np.abs(mean - closed) <= 4.5 * se + 1e-12), b
    # The uncentred Q-hat ~ -2 multiplies the score: its spread is far larger than the centred one's.
    assert per_ep[True].var(0).sum() < 0.1 * per_ep[False].var(0).sum()


def test_agent_key_swap_is_the_feature_key_of_each_action():
    """The agent swaps the action inside a one-hot key as keys - a + b (the action has stride 1)."""
    f = OneHotFeatures(n_members=3, n_local_states=5, n_local_actions=4)
    rng = np.random.default_rng(0)
    ms = rng.integers(0, 5, size=(6, 3))
    acts = rng.integers(0, 4, size=6)
    for b in range(4):
        np.testing.assert_array_equal(f.keys(ms, acts) - acts + b, f.keys(ms, np.full(6, b)))


def test_centralized_baseline_is_the_global_q_with_the_own_action_swapped():
    spec = EnvSpec(n_agents=3, n_local_states=4, n_local_actions=3, gamma=(0.9, 0.8))
    learner = CentralizedMOAC(spec, AlgorithmParams(theta_init_std=1.0), seed=0)
    rng = np.random.default_rng(1)
    learner.critic = SparseLinearQ(2)
    all_keys = np.arange(1 + 3 * 4 * 3)[None, None, :, None]
    learner.critic.td0(np.repeat(all_keys, 2, axis=1).reshape(1, -1, 1), rng.normal(size=(1, 2 * all_keys.size, 2)),
                       np.array([0.9, 0.8]), eta=0.5)  # some non-zero weights on every key
    states = rng.integers(0, 4, size=(2, 5, 3))
    actions = rng.integers(0, 3, size=(2, 5, 3))
    keys = learner.feature_keys(states, actions)
    pi = softmax_policy(learner.theta)
    for i in range(3):
        got = learner._baseline(i, states, keys)
        want = np.zeros((2, 2, 5))
        for b in range(3):
            swapped = actions.copy()
            swapped[..., i] = b
            want += pi[i][states[..., i], b][None] * learner.critic.values(learner.feature_keys(states, swapped))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
