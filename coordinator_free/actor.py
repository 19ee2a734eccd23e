"""Local policy-gradient estimate (13)-(14).

    ghat_i^{m,b} = sum_{h<H} (gamma^m)^h Qhat_i^m(s_{N_i^kappa,h}^b, a_{i,h}^b)
                     * grad log pi_{theta_i}(a_{i,h}^b | s_{i,h}^b)                       (14)
    g_i^m(b+1)   = b/(b+1) g_i^m(b) + 1/(b+1) ghat_i^{m,b},  g_i^m = g_i^m(B)            (13)

(13) is the running mean of the B per-episode estimates; it is computed here as their mean.
"""

from __future__ import annotations

import numpy as np

from .policy import softmax_policy


def policy_gradient_estimate(
    theta_i: np.ndarray, states: np.ndarray, actions: np.ndarray, q: np.ndarray, gamma: np.ndarray
) -> np.ndarray:
    """g_i^m for every objective m.

    theta_i (S, A); states, actions (B, H) of agent i; q (M, B, H): critic values
    Qhat_i^m(s_{N_i^kappa,h}^b, a_{i,h}^b); gamma (M,). Returns (M, S, A).
    """
    n_states, n_actions = theta_i.shape
    n_obj = q.shape[0]
    n_ep, horizon = states.shape
    pi = softmax_policy(theta_i)[states]  # (B, H, A)
    score = -pi
    np.put_along_axis(score, actions[..., None], np.take_along_axis(score, actions[..., None], -1) + 1.0, -1)
    discount = np.asarray(gamma, dtype=np.float64)[:, None] ** np.arange(horizon)[None, :]  # (M, H)
    coef = discount[:, None, :] * q  # (M, B, H)
    contrib = coef[..., None] * score[None]  # (M, B, H, A)
    rows = states.reshape(-1)
    g = np.zeros((n_obj, n_states, n_actions))
    for m in range(n_obj):
        np.add.at(g[m], rows, contrib[m].reshape(-1, n_actions))
    return g / n_ep
