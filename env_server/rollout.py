"""Monte Carlo estimate of J^m(theta) = E[(1/N) sum_t sum_i gamma_m^t r_{i,t}^m] under the softmax policy."""

from __future__ import annotations

import math

import numpy as np

from momarl.coordinator_free.policy import sample_actions, softmax_policy

TRUNCATION_TOL = 1e-6


def default_horizon(gamma, reward_bound: float, tol: float = TRUNCATION_TOL) -> int:
    """Smallest H >= 0 with max_m gamma_m^H * R / (1 - gamma_m) <= tol."""
    g = np.asarray(gamma, dtype=np.float64).reshape(-1)
    gmax = float(g.max())  # the bound is monotone in gamma, so the largest one decides
    r = float(reward_bound)
    if r / (1 - gmax) <= tol:
        return 0
    if gmax == 0.0:
        return 1
    h = max(0, math.ceil(math.log(tol * (1 - gmax) / r) / math.log(gmax)))
    # Fix up float rounding of the logarithms against the defining inequality.
    while h > 0 and gmax ** (h - 1) * r / (1 - gmax) <= tol:
        h -= 1
    while gmax**h * r / (1 - gmax) > tol:
        h += 1
    return h


def monte_carlo_returns(env, theta: np.ndarray, episodes: int, horizon: int | None, seed: int) -> dict:
    """Roll out `episodes` episodes of the softmax policy softmax(theta[i, s_i]) from env.initial_states().

    Draw order per step t (reproducible for a seed): actions with sample_actions (one
    rng.random((E, N)) draw), then env.step(states, actions, rng). horizon None: the default_horizon
    of env.gamma and env.reward_bound. Either way the loop stops once every agent of every episode is
    absorbed (env.is_absorbing, optional), after which all rewards are 0, so that stop is exact.

    Returns a dict: mean (M,) and stderr (M,) of J^m, returns (E, M) per-episode discounted returns
    (agent-averaged), episodes, horizon (the cap), steps (steps simulated), all_absorbed,
    truncation_bias_bound (M,): |E[truncated] - J^m| <= gamma_m^steps R / (1 - gamma_m), 0 if absorbed.
    """
    n, s_, a_ = env.n_agents, env.n_local_states, env.n_local_actions
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape != (n, s_, a_):
        raise ValueError(f"theta must have shape (N, |S_i|, |A_i|) = {(n, s_, a_)}, got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta has non-finite entries")
    if isinstance(episodes, bool) or not isinstance(episodes, int | np.integer) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    gamma = np.asarray(env.gamma, dtype=np.float64).reshape(-1)
    r_bound = float(env.reward_bound)
    if horizon is None:
        horizon = default_horizon(gamma, r_bound)
    elif isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 0:
        raise ValueError(f"horizon must be an integer >= 0 or None, got {horizon!r}")
    horizon = int(horizon)
    episodes = int(episodes)

    rng = np.random.default_rng(seed)
    pi = softmax_policy(theta)  # (N, S, A)
    agent_idx = np.arange(n)[None, :]
    states = np.tile(np.asarray(env.initial_states(), dtype=np.int64), (episodes, 1))
    returns = np.zeros((episodes, len(gamma)))
    discount = np.ones_like(gamma)
    is_absorbing = getattr(env, "is_absorbing", None)
    all_absorbed = False
    steps = 0
    for _ in range(horizon):
        if is_absorbing is not None and bool(np.all(is_absorbing(states))):
            all_absorbed = True
            break
        actions = sample_actions(pi[agent_idx, states], rng)
        states, rewards = env.step(states, actions, rng)
        returns += discount * rewards.mean(axis=1)
        discount = discount * gamma
        steps += 1
    else:
        if is_absorbing is not None and bool(np.all(is_absorbing(states))):
            all_absorbed = True

    if all_absorbed:
        bias = np.zeros_like(gamma)
    else:
        bias = gamma**steps * r_bound / (1 - gamma)
    mean = returns.mean(axis=0)
    stderr = returns.std(axis=0, ddof=1) / math.sqrt(episodes) if episodes > 1 else np.zeros_like(mean)
    return {
        "mean": mean,
        "stderr": stderr,
        "returns": returns,
        "episodes": episodes,
        "horizon": horizon,
        "steps": steps,
        "all_absorbed": all_absorbed,
        "truncation_bias_bound": bias,
        "seed": int(seed),
    }
