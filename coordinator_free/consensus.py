"""Average consensus with Metropolis weights (16)."""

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
