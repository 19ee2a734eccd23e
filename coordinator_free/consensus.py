"""Average consensus with Metropolis weights (16) and the Frank-Wolfe step of Algorithm 2."""

from __future__ import annotations

import numpy as np


def metropolis_step(agent_id: int, own: np.ndarray, received: dict[int, np.ndarray],
                    weights: dict[int, float]) -> np.ndarray:
    """One averaging round, Algorithm 2 line 7: y_i <- sum_{j in N_i + i} w_ij y_j.

    Neighbours are summed in increasing id order so every host gets the same bits.
    """
    out = weights[agent_id] * own
    for j in sorted(received):
        out = out + weights[j] * received[j]
    return out


def frank_wolfe_update(lam: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
    """Algorithm 2 lines 12-13: u = argmin_m y^m, lambda <- (1 - a_k) lambda + a_k e_u, a_k = 2/(k+2).

    Ties go to the smallest index (np.argmin), the same on every agent.
    """
    alpha = 2.0 / (k + 2.0)
    out = (1.0 - alpha) * lam
    out[int(np.argmin(y))] += alpha
    return out
