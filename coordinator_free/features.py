"""Feature map phi_i(s_{N_i^kappa}, a_i) of the local linear critic (10).

Default: one-hot over (neighbourhood joint state, local action), so d_i = |S_{N_i^kappa}| |A_i|.
A one-hot vector is held as the index of its single 1 (an int64 key), never as a dense vector:
d_i is 18^3 * 4 = 23,328 for a ring with kappa = 1 and 18^5 * 4 ~ 7.6 million with kappa = 2.
"""

from __future__ import annotations

import numpy as np

_INT64_LIMIT = 2**62


class OneHotFeatures:
    """phi_i for one agent: key = mixed-radix index of (s_j for j in members, in order; a_i)."""

    def __init__(self, n_members: int, n_local_states: int, n_local_actions: int):
        self.n_members = n_members
        self.n_local_states = n_local_states
        self.n_local_actions = n_local_actions
        dim = n_local_actions * n_local_states**n_members  # Python int: exact
        if dim >= _INT64_LIMIT:
            raise ValueError(
                f"one-hot feature dimension |S|^{n_members} * |A| = {dim:.3e} does not fit an int64 key; "
                "use a smaller kappa or a sparser graph"
            )
        self.dim = dim
        # strides[k] multiplies the state of the k-th member; the action has stride 1.
        self._strides = np.array(
            [n_local_actions * n_local_states ** (n_members - 1 - k) for k in range(n_members)], dtype=np.int64
        )

    def keys(self, member_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """member_states (..., n_members) ints, actions (...) ints -> int64 keys (...)."""
        return member_states.astype(np.int64) @ self._strides + actions.astype(np.int64)
