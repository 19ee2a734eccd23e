"""Local policy-gradient estimate (13)-(14), optionally with an action-independent baseline.

    ghat_i^{m,b} = sum_{h<H} (gamma^m)^h (Qhat_i^m(s_{N_i^kappa,h}^b, a_{i,h}^b) - b_i^m(s_{N_i^kappa,h}^b))
                     * grad log pi_{theta_i}(a_{i,h}^b | s_{i,h}^b)                       (14)
    g_i^m(b+1)   = b/(b+1) g_i^m(b) + 1/(b+1) ghat_i^{m,b},  g_i^m = g_i^m(B)            (13)

(13) is the running mean of the B per-episode estimates; it is computed here as their mean. (14) as printed
has b_i = 0. Any b_i that depends on the state s_{N_i^kappa,h} only (not on a_{i,h}) leaves the expectation
unchanged, since E_{a ~ pi_i(.|s_i)}[grad log pi_i(a|s_i)] = 0; `critic_baseline` gives the critic's own value
b_i^m(s) = sum_a pi_i(a|s_i) Qhat_i^m(s, a), so (14) weighs the score by the critic's advantage. Q-hat is on
the scale of the returns (~ -2 on the path network) while its action differences are ~0.1: uncentred, the
score times ~ -2 is mostly noise (docs/BENCHMARKS.md, the N = 3 collapses).
"""

from __future__ import annotations

import numpy as np

from .policy import softmax_policy


def critic_baseline(theta_i: np.ndarray, states: np.ndarray, q_all: np.ndarray) -> np.ndarray:
    """b_i^m = sum_a pi_i(a | s_i) Qhat_i^m(s, a): theta_i (S, A), states (B, H) of agent i, q_all (M, B, H, A)
    the critic at every own action of each sample (the other agents' states and actions as sampled).
    Returns (M, B, H)."""
    pi = softmax_policy(theta_i)[states]  # (B, H, A)
    return np.einsum("bha,mbha->mbh", pi, q_all)


def policy_gradient_estimate(
    theta_i: np.ndarray, states: np.ndarray, actions: np.ndarray, q: np.ndarray, gamma: np.ndarray,
    baseline: np.ndarray | None = None,
) -> np.ndarray:
    """g_i^m for every objective m.

    theta_i (S, A); states, actions (B, H) of agent i; q (M, B, H): critic values
    Qhat_i^m(s_{N_i^kappa,h}^b, a_{i,h}^b); gamma (M,); baseline (M, B, H) or None (= 0, (14) as printed).
    Returns (M, S, A).
    """
    n_states, n_actions = theta_i.shape
    n_obj = q.shape[0]
    n_ep, horizon = states.shape
    pi = softmax_policy(theta_i)[states]  # (B, H, A)
    score = -pi
    np.put_along_axis(score, actions[..., None], np.take_along_axis(score, actions[..., None], -1) + 1.0, -1)
    discount = np.asarray(gamma, dtype=np.float64)[:, None] ** np.arange(horizon)[None, :]  # (M, H)
    weight = q if baseline is None else q - baseline
    coef = discount[:, None, :] * weight  # (M, B, H)
    contrib = coef[..., None] * score[None]  # (M, B, H, A)
    rows = states.reshape(-1)
    g = np.zeros((n_obj, n_states, n_actions))
    for m in range(n_obj):
        np.add.at(g[m], rows, contrib[m].reshape(-1, n_actions))
    return g / n_ep
