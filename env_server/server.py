"""Env-server core: steps the joint transition for a batch of episodes; shared by both engines.

It never relays anything between agents: agent i gets only its own local state and reward.
Per iteration: `begin(t)` -> s_0 for all E episodes, then H calls of `step(actions)`.
It also measures, as an observer outside the algorithm, the discounted return of the actor
episodes: the per-iteration J^m estimate (truncated at H) and its standard error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class IterationReturns:
    t: int
    j_mean: np.ndarray  # (M,) mean over actor episodes of (1/N) sum_h sum_i gamma^h r
    j_se: np.ndarray  # (M,) standard error of that mean
    env_steps: int  # joint env steps taken this iteration (episodes x horizon)


class EnvServerCore:
    def __init__(self, env, episodes: int, horizon: int, actor_slice: slice, rng: np.random.Generator):
        self.env = env
        self.episodes = episodes
        self.horizon = horizon
        self.actor_slice = actor_slice
        self.rng = rng
        self.gamma = np.asarray(env.gamma, dtype=np.float64)
        self._states: np.ndarray | None = None
        self._h = 0
        self._t = 0
        self._returns: np.ndarray | None = None

    def begin(self, t: int) -> np.ndarray:
        """Reset every episode to s_0; returns states (E, N)."""
        self._t = t
        self._h = 0
        s0 = np.asarray(self.env.initial_states(), dtype=np.int64)
        self._states = np.repeat(s0[None, :], self.episodes, axis=0)
        self._returns = np.zeros((self.episodes, len(self.gamma)))
        return self._states

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """actions (E, N) -> (next states (E, N), rewards (E, N, M))."""
        if self._states is None:
            raise RuntimeError("step() before begin()")
        if self._h >= self.horizon:
            raise RuntimeError(f"step {self._h} beyond horizon {self.horizon}")
        nxt, rew = self.env.step(self._states, actions, self.rng)
        self._returns += (self.gamma**self._h)[None, :] * rew.mean(axis=1)
        self._states = nxt
        self._h += 1
        return nxt, rew

    def finish(self) -> IterationReturns:
        r = self._returns[self.actor_slice]
        n = r.shape[0]
        se = r.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.full(r.shape[1], np.nan)
        return IterationReturns(self._t, r.mean(axis=0), se, self.episodes * self.horizon)
