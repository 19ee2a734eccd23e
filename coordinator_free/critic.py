"""Local linear TD critic of Algorithm 1 with the local TD error (12).

Features are 0/1 with a fixed number of active entries per sample (one for the one-hot phi_i,
N + 1 for the centralized baseline's concatenated one-hots plus bias), so Q^m(x) is the sum of
w^m over the active keys of x. Weights live in a sparse store that grows as keys are first seen;
an unseen key has weight 0, the initial value w_{i,0} = 0 of Algorithm 1.

Update rule. (11) as printed multiplies delta_k by phi at k + 1; we use standard TD(0), which
multiplies by phi at k (the gradient of the prediction phi_k^T w being corrected):

    delta_k = phi_k^T w - rbar_k - gamma phi_{k+1}^T w        (12)
    w      <- w - eta_k * delta_k * phi_k / nnz      (nnz = active features per sample; 1 for one-hot)

Step size: eta_k = eta_w (the paper's constant rate), or with `visit_harmonic` the per-key
eta_k = max(eta_w, 1 / n_k), n_k the number of updates of that key so far: a key's first updates
average its targets (fast start from w = 0 on keys seen a few times only), then the constant
rate takes over (tracking the moving policy).
"""

from __future__ import annotations

import numpy as np


class SparseLinearQ:
    """Per-objective linear Q over sparse 0/1 features: Q^m(x) = sum_{key in x} w^m[key]."""

    def __init__(self, n_objectives: int, initial_capacity: int = 256):
        self.n_objectives = n_objectives
        self._slot_of: dict[int, int] = {}
        self._w = np.zeros((n_objectives, initial_capacity))
        self._visits = np.zeros(initial_capacity, dtype=np.int64)

    @property
    def n_keys(self) -> int:
        """Number of feature keys seen so far (the memory actually used, out of d_i)."""
        return len(self._slot_of)

    def reset(self) -> None:
        """Back to w = 0 (Algorithm 1, line 2)."""
        self._slot_of.clear()
        self._w[:] = 0.0
        self._visits[:] = 0

    def export(self) -> dict:
        """The whole store as arrays (keys in slot order), for checkpoints."""
        n = len(self._slot_of)
        keys = np.fromiter(self._slot_of.keys(), dtype=np.int64, count=n)
        return {"keys": keys, "w": self._w[:, :n].copy(), "visits": self._visits[:n].copy()}

    @classmethod
    def from_export(cls, data: dict) -> SparseLinearQ:
        keys = np.asarray(data["keys"], dtype=np.int64)
        w = np.asarray(data["w"], dtype=np.float64)
        q = cls(w.shape[0], initial_capacity=max(256, len(keys)))
        q._slot_of = {int(k): n for n, k in enumerate(keys.tolist())}
        q._w[:, : len(keys)] = w
        q._visits[: len(keys)] = np.asarray(data["visits"], dtype=np.int64)
        return q

    def _slots(self, keys: np.ndarray, create: bool) -> np.ndarray:
        """Slot index of every key; unknown keys get a new zero slot (create) or -1."""
        flat = keys.reshape(-1)
        uniq, inverse = np.unique(flat, return_inverse=True)
        slot_of = self._slot_of
        out = np.empty(len(uniq), dtype=np.int64)
        for n, key in enumerate(uniq.tolist()):
            slot = slot_of.get(key)
            if slot is None:
                if not create:
                    out[n] = -1
                    continue
                slot = len(slot_of)
                slot_of[key] = slot
            out[n] = slot
        if create and len(slot_of) > self._w.shape[1]:
            grown = np.zeros((self.n_objectives, max(len(slot_of), 2 * self._w.shape[1])))
            grown[:, : self._w.shape[1]] = self._w
            visits = np.zeros(grown.shape[1], dtype=np.int64)
            visits[: len(self._visits)] = self._visits
            self._w, self._visits = grown, visits
        return out[inverse].reshape(keys.shape)

    def values(self, keys: np.ndarray) -> np.ndarray:
        """Q^m for samples whose active keys are keys (..., nnz) -> (M, ...); unseen keys count 0."""
        slots = self._slots(keys, create=False)
        w = np.concatenate([self._w, np.zeros((self.n_objectives, 1))], axis=1)  # slot -1 -> 0
        return w[:, slots].sum(axis=-1)

    def weights_of(self, keys: np.ndarray) -> np.ndarray:
        """w^m of individual keys (...,) -> (M, ...), 0 for unseen keys."""
        return self.values(keys[..., None])

    def td0(self, keys: np.ndarray, rbar: np.ndarray, gamma: np.ndarray, eta: float,
            visit_harmonic: bool = False) -> None:
        """Algorithm 1, lines 6-9, over trajectories in order.

        keys (n_traj, H, nnz): active feature keys of (s_{N_i^kappa,k}, a_{i,k});
        rbar (n_traj, H, M): TD reward of (12), e.g. (1/N) sum_{j in N_i^kappa} r_{j,k}^m.
        Pairs (k, k + 1) are taken within each trajectory only (episodes restart from s_0).
        """
        n_traj, horizon, nnz = keys.shape
        slots = self._slots(keys, create=True)
        w, visits = self._w, self._visits
        g = np.asarray(gamma, dtype=np.float64)
        if nnz == 1:
            # One-hot fast path: one column per sample.
            s = slots[..., 0]
            for e in range(n_traj):
                se, re = s[e].tolist(), rbar[e]
                for k in range(horizon - 1):
                    a, b = se[k], se[k + 1]
                    step = eta
                    if visit_harmonic:
                        visits[a] += 1
                        step = max(eta, 1.0 / visits[a])
                    delta = w[:, a] - re[k] - g * w[:, b]
                    w[:, a] -= step * delta
            return
        # Several active keys: each gets 1/nnz of the step, so one update moves the prediction by
        # step * delta as in the one-hot case (an unnormalized step of nnz * eta diverges once > 2).
        for e in range(n_traj):
            for k in range(horizon - 1):
                a, b = slots[e, k], slots[e, k + 1]
                step = eta
                if visit_harmonic:
                    visits[a] += 1
                    step = np.maximum(eta, 1.0 / visits[a])[None, :]
                delta = w[:, a].sum(axis=1) - rbar[e, k] - g * w[:, b].sum(axis=1)
                w[:, a] -= (step / nnz) * delta[:, None]
