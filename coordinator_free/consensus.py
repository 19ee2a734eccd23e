"""Average consensus with Metropolis weights (16)."""

from __future__ import annotations

import numpy as np

RATIO_SUM, RATIO_WEIGHT = "sy", "sz"  # a ratio-consensus message: the running sums of the value and of the weight


def metropolis_step(agent_id: int, own: np.ndarray, received: dict[int, np.ndarray],
                    weights: dict[int, float]) -> np.ndarray:
    """One averaging round, Algorithm 2 line 7: y_i <- sum_{j in N_i + i} w_ij y_j.

    Neighbours are summed in increasing id order so every host gets the same bits.
    """
    out = weights[agent_id] * own
    for j in sorted(received):
        out = out + weights[j] * received[j]
    return out


class RatioConsensus:
    """Robust ratio consensus by exchange of running sums (Hadjicostis, Vaidya, Dominguez-Garcia,
    "Robust distributed average consensus via exchange of running sums", IEEE TAC 2016).

    Agent i holds a value mass y_i and a weight mass z_i (initially its value and 1). Each round it keeps
    1/D_i of both (D_i = |N_i| + 1) and adds the other shares to running sums sigma_i that it broadcasts;
    a receiver adds the increase of a neighbour's running sum since the last one it saw. A message that is
    lost is therefore not lost mass: its share arrives with the next message that gets through. Hence
      sum_i y_i + sum_{links j->i} (sigma_j - rho_ij) = sum_i y_i(0)          (mass invariant)
    and y_i / z_i -> the exact average of the initial values as long as every link delivers infinitely
    often. Duplicates add nothing; an out-of-date running sum (smaller weight sum) is ignored.
    """

    def __init__(self, agent_id: int, neighbours: tuple[int, ...], value: np.ndarray):
        self.id = agent_id
        self.neighbours = tuple(neighbours)
        self.share = 1.0 / (len(self.neighbours) + 1)
        self.y = np.array(value, dtype=np.float64, copy=True)
        self.z = 1.0
        self.sigma_y = np.zeros_like(self.y)
        self.sigma_z = 0.0
        self.rho_y = {j: np.zeros_like(self.y) for j in self.neighbours}
        self.rho_z = dict.fromkeys(self.neighbours, 0.0)

    def message(self) -> dict:
        """Split the masses for this round; returns the payload broadcast to every neighbour."""
        self.y = self.y * self.share
        self.z = self.z * self.share
        self.sigma_y = self.sigma_y + self.y
        self.sigma_z = self.sigma_z + self.z
        return {RATIO_SUM: self.sigma_y, RATIO_WEIGHT: self.sigma_z}

    def receive(self, received: dict[int, dict]) -> None:
        """Absorb the running sums that arrived (in increasing sender id, so every host gets the same bits)."""
        for j in sorted(received):
            msg = received[j]
            sz = float(msg[RATIO_WEIGHT])
            if j not in self.rho_z or sz <= self.rho_z[j]:
                continue  # not a neighbour, a duplicate or an out-of-date sum: nothing new
            sy = np.asarray(msg[RATIO_SUM], dtype=np.float64)
            self.y = self.y + (sy - self.rho_y[j])
            self.z = self.z + (sz - self.rho_z[j])
            self.rho_y[j] = sy
            self.rho_z[j] = sz

    def estimate(self) -> np.ndarray:
        return self.y / self.z
