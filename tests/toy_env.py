"""A toy environment registered from outside the package (tests/test_env_registry.py trains on it).

Every agent walks a line of `size` cells, starting in the middle; its two objectives pay for being at the left end
and at the right end, and every move costs a little in both. Actions: 0 = left, 1 = stay, 2 = right (stay is not
action 0, so a run on it shows whether the runtime takes "stay" from the environment). A move succeeds with
probability p_move; transitions and rewards are an agent's own (interaction_hops = 0).

Selected by `[env] name = "toy_line"` and `module = "toy_env"` (this file's directory on PYTHONPATH).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from momarl.agent_node.runtime.envs import EnvConfig, EnvKind, register_env
from momarl.coordinator_free.graph import Graph

LEFT, STAY, RIGHT = 0, 1, 2
MOVE_COST = 0.1


class ToyLineConfig(EnvConfig):
    name: Literal["toy_line"] = "toy_line"
    size: int = Field(3, ge=2, le=50)
    """Cells of the line."""
    p_move: float = Field(0.8, gt=0.0, le=1.0)
    """Probability that a move succeeds."""
    gamma: tuple[float, float] = (0.8, 0.8)
    """Discount of each objective."""


class ToyLineEnv:
    n_objectives = 2
    n_local_actions = 3
    interaction_hops = 0

    def __init__(self, cfg: ToyLineConfig, graph: Graph):
        if not all(0.0 < g < 1.0 for g in cfg.gamma):
            raise ValueError(f"gamma must lie in (0, 1), got {cfg.gamma}")
        self.n_agents, self.graph = cfg.n_agents, graph
        self.n_local_states, self.p_move = cfg.size, cfg.p_move
        self.gamma = np.asarray(cfg.gamma, dtype=np.float64)
        self.reward_bound = 1.0

    def initial_states(self) -> np.ndarray:
        return np.full(self.n_agents, self.n_local_states // 2, dtype=np.int64)

    def _target(self, states, actions) -> np.ndarray:
        return np.clip(states + (np.asarray(actions) - STAY), 0, self.n_local_states - 1)

    def rewards(self, states, actions) -> np.ndarray:
        cost = MOVE_COST * (np.asarray(actions) != STAY)
        ends = np.stack([states == 0, states == self.n_local_states - 1], axis=-1).astype(np.float64)
        return ends - cost[..., None]

    def next_state_probs(self, states, actions) -> np.ndarray:
        e, n = states.shape
        probs = np.zeros((e, n, self.n_local_states))
        ei, ni = np.meshgrid(np.arange(e), np.arange(n), indexing="ij")
        probs[ei, ni, states] += 1.0 - self.p_move
        probs[ei, ni, self._target(states, actions)] += self.p_move
        return probs

    def step(self, states, actions, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        moved = rng.random(states.shape) < self.p_move
        nxt = np.where(moved, self._target(states, actions), states).astype(np.int64)
        return nxt, self.rewards(states, actions)


def build(cfg: ToyLineConfig, graph: Graph) -> ToyLineEnv:
    return ToyLineEnv(cfg, graph)


KIND = register_env(EnvKind("toy_line", ToyLineConfig, "toy_env:build",
                            n_objectives=lambda cfg: ToyLineEnv.n_objectives, stay_action=lambda cfg: STAY))
