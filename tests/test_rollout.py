import math

import numpy as np
import pytest

from momarl.coordinator_free.graph import line
from momarl.env_server.path_network import NODE_NAMES, PathNetworkEnv
from momarl.env_server.rollout import default_horizon, monte_carlo_returns

IDX = {name: i for i, name in enumerate(NODE_NAMES)}
BIG = 50.0  # logit gap: exp(-50) ~ 2e-22, i.e. deterministic in float64


def deterministic_theta(n, moves):
    """moves: per agent a dict node name -> action taken with probability 1 (others: stay)."""
    theta = np.zeros((n, 18, 4))
    theta[:, :, 0] = BIG
    for i, m in enumerate(moves):
        for node, act in m.items():
            theta[i, IDX[node]] = 0.0
            theta[i, IDX[node], act] = BIG
    return theta


def test_default_horizon():
    # 0.9^H * 1.5 / 0.1 <= 1e-6  <=>  H >= log(1e-7 / 1.5) / log(0.9) = 156.5...
    assert default_horizon([0.9, 0.9, 0.9], 1.5) == 157
    assert default_horizon([0.5, 0.9, 0.0], 1.5) == 157  # the largest gamma decides
    assert default_horizon([0.0], 1.5) == 1
    assert default_horizon([0.9], 1e-8) == 0
    for g in (0.3, 0.9, 0.99):
        h = default_horizon([g], 2.0)
        assert g**h * 2.0 / (1 - g) <= 1e-6 < g ** (h - 1) * 2.0 / (1 - g)


def test_single_agent_deterministic_path():
    env = PathNetworkEnv(1, gamma=(0.9, 0.8, 0.5))
    theta = deterministic_theta(1, [{"b1": 1, "c1": 1, "d1": 1}])  # b1 -> c1 -> d1 -> e1
    res = monte_carlo_returns(env, theta, episodes=5, horizon=None, seed=0)
    g = np.array([0.9, 0.8, 0.5])
    # Rewards: -0.5, -0.5, then -0.5 + bonus_1 = 0 in objective 1 (-0.5 in the others), then 0 forever.
    expected = -0.5 - 0.5 * g + g**2 * np.array([0.0, -0.5, -0.5])
    np.testing.assert_allclose(expected, [-0.95, -1.22, -0.875])
    np.testing.assert_allclose(res["mean"], expected, atol=1e-12)
    np.testing.assert_allclose(res["returns"], np.tile(expected, (5, 1)), atol=1e-12)
    np.testing.assert_allclose(res["stderr"], 0.0, atol=1e-12)
    assert res["steps"] == 3 and res["all_absorbed"] is True
    assert res["horizon"] == 157 and res["episodes"] == 5
    np.testing.assert_array_equal(res["truncation_bias_bound"], 0.0)


def test_explicit_horizon_truncates_and_reports_bias():
    env = PathNetworkEnv(1)
    theta = deterministic_theta(1, [{"b1": 1, "c1": 1, "d1": 1}])
    res = monte_carlo_returns(env, theta, episodes=2, horizon=2, seed=0)
    np.testing.assert_allclose(res["mean"], [-0.95, -0.95, -0.95], atol=1e-12)
    assert res["steps"] == 2 and res["all_absorbed"] is False
    np.testing.assert_allclose(res["truncation_bias_bound"], 0.81 * env.reward_bound / 0.1)
    res0 = monte_carlo_returns(env, theta, episodes=2, horizon=0, seed=0)
    np.testing.assert_array_equal(res0["mean"], 0.0)


def test_two_agents_blocking_closed_form():
    """Agent 1: b2 -> c1, then parks on c1. Agent 0: at b1 stays or tries c1 with prob 1/2 each;
    from t = 1 on c1 is occupied by its neighbour (penalty -1, blocked w.p. 1/2); then c1 -> d1 -> e1."""
    gamma = np.array([0.9, 0.8, 0.5])
    env = PathNetworkEnv(2, line(2), gamma=tuple(gamma))
    theta = deterministic_theta(2, [{"c1": 1, "d1": 1}, {"b2": 1}])
    theta[0, IDX["b1"]] = [0.0, 0.0, -BIG, -BIG]
    res = monte_carlo_returns(env, theta, episodes=4000, horizon=None, seed=1)

    r_d = np.array([0.0, -0.5, -0.5])  # d1 -> e1
    v_c = -0.5 + gamma * r_d  # value of agent 0 on c1
    q = 0.5 + 0.5 * 0.5  # P(agent 0 still on b1 next step), t >= 1
    v_b = (-1.0 + gamma * (1 - q) * v_c) / (1 - gamma * q)  # on b1 at t >= 1: E[r] = (-0.5 - 1.5) / 2
    v0 = -0.5 + gamma * (0.5 * v_b + 0.5 * v_c)  # at t = 0 c1 is still empty
    v1 = -0.5 / (1 - gamma)
    j = (v0 + v1) / 2
    assert res["all_absorbed"] is False and res["steps"] == res["horizon"] == 157
    assert np.all(res["truncation_bias_bound"] <= 1e-6)
    assert np.all(res["stderr"] > 0)
    assert np.all(np.abs(res["mean"] - j) <= 5 * res["stderr"] + 1e-6), (res["mean"], j, res["stderr"])
    np.testing.assert_allclose(res["stderr"], res["returns"].std(axis=0, ddof=1) / math.sqrt(4000))


def test_reproducible_and_seed_dependent():
    env = PathNetworkEnv(4)
    theta = np.random.default_rng(0).normal(size=(4, 18, 4))
    a = monte_carlo_returns(env, theta, episodes=50, horizon=30, seed=7)
    b = monte_carlo_returns(env, theta, episodes=50, horizon=30, seed=7)
    c = monte_carlo_returns(env, theta, episodes=50, horizon=30, seed=8)
    np.testing.assert_array_equal(a["returns"], b["returns"])
    assert not np.array_equal(a["returns"], c["returns"])


def test_large_n_is_fast():
    env = PathNetworkEnv(1000)
    theta = np.zeros((1000, 18, 4))
    res = monte_carlo_returns(env, theta, episodes=16, horizon=40, seed=0)
    assert res["returns"].shape == (16, 3)


def test_bad_inputs():
    env = PathNetworkEnv(2)
    with pytest.raises(ValueError, match="theta"):
        monte_carlo_returns(env, np.zeros((3, 18, 4)), episodes=2, horizon=None, seed=0)
    with pytest.raises(ValueError, match="episodes"):
        monte_carlo_returns(env, np.zeros((2, 18, 4)), episodes=0, horizon=None, seed=0)
    with pytest.raises(ValueError, match="horizon"):
        monte_carlo_returns(env, np.zeros((2, 18, 4)), episodes=2, horizon=-1, seed=0)
