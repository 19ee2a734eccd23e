"""Tabular softmax policy (1), its score function, and the epsilon-exploration policy of Algorithm 1.

theta_i has shape (|S_i|, |A_i|); a joint theta has shape (N, |S_i|, |A_i|).
"""

from __future__ import annotations

import numpy as np


def softmax_policy(theta: np.ndarray) -> np.ndarray:
    """pi_theta(a | s) of eq. (1) for every state: softmax over the last axis.

    Works for one agent (S, A) or a stack (N, S, A); subtracts the row max for stability.
    """
    z = theta - theta.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def exploration_policy(theta: np.ndarray, epsilon: float) -> np.ndarray:
    """pi^eps(a | s) = (1 - eps) pi_theta(a | s) + eps / |A| (Algorithm 1, line 2)."""
    n_actions = theta.shape[-1]
    return (1.0 - epsilon) * softmax_policy(theta) + epsilon / n_actions


def sample_actions(probs_rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw one action per row of probabilities (..., A) by inverse CDF with one uniform per row."""
    cdf = np.cumsum(probs_rows, axis=-1)
    u = rng.random(probs_rows.shape[:-1])[..., None]
    # Clip guards against cdf[-1] < 1 by rounding.
    return np.minimum((u >= cdf).sum(axis=-1), probs_rows.shape[-1] - 1).astype(np.int64)


def score_function(theta_i: np.ndarray, state: int, action: int) -> np.ndarray:
    """grad_{theta_i} log pi_{theta_i}(a | s) as a dense (S, A) array: row s is e_a - pi(. | s), others 0."""
    grad = np.zeros_like(theta_i, dtype=np.float64)
    grad[state] = -softmax_policy(theta_i[state])
    grad[state, action] += 1.0
    return grad


def max_state_kl(theta_i: np.ndarray, step: np.ndarray, scale: float = 1.0) -> float:
    """max_s KL(pi_theta(. | s) || pi_{theta + scale * step}(. | s)) over the rows of theta_i (S, A)."""
    z = theta_i - theta_i.max(axis=-1, keepdims=True)
    log_p = z - np.log(np.exp(z).sum(axis=-1, keepdims=True))
    z_new = theta_i + scale * step
    z_new = z_new - z_new.max(axis=-1, keepdims=True)
    log_q = z_new - np.log(np.exp(z_new).sum(axis=-1, keepdims=True))
    return float(np.max(np.sum(np.exp(log_p) * (log_p - log_q), axis=-1)))


def kl_trust_region_scale(theta_i: np.ndarray, step: np.ndarray, max_kl: float, bisections: int = 30) -> float:
    """The largest c in (0, 1] with max_s KL(pi_theta(.|s) || pi_{theta + c step}(.|s)) <= max_kl.

    Along a line the KL is log E_p[exp(c d)] - c E_p[d] per state (d = that state's row of step): convex in c,
    0 with slope 0 at c = 0, so it grows monotonically and bisection finds the boundary. Deterministic (a fixed
    number of halvings), so every host computes the same bits.
    """
    rows = np.any(step != 0.0, axis=-1)  # states without gradient keep their policy: KL 0
    theta_i, step = theta_i[rows], step[rows]
    if not rows.any() or max_state_kl(theta_i, step) <= max_kl:
        return 1.0
    lo, hi = 0.0, 1.0  # KL(lo) <= max_kl < KL(hi)
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        if max_state_kl(theta_i, step, mid) <= max_kl:
            lo = mid
        else:
            hi = mid
    return lo
