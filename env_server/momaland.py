"""The path network as a MOMAland-style PettingZoo `ParallelEnv` (vector rewards).

    from momarl.env_server.momaland import parallel_env
    env = parallel_env(n_agents=3)
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)   # rewards[a].shape == (3,)

It is a thin adapter around env_server.path_network.PathNetworkEnv: one joint episode is the (1, N) batch of
that env, every transition and reward comes from `PathNetworkEnv.step`, and nothing of the dynamics is
re-implemented here. Conventions, as in MOMAland (momaland.utils.env.MOParallelEnv):

- agents "agent_0" .. "agent_{N-1}" (agent i of the path network);
- observation_space(a) = Discrete(18): the agent's own node, in the spec's index order (b1 = 0 .. e3 = 17),
  which is all a tabular policy softmax(theta[i, s_i]) reads; `state()` is the joint node vector (N,) and
  `state_space` is MultiDiscrete([18] * N);
- action_space(a) = Discrete(4): 0 = stay, j = j-th successor (beyond the out-degree = stay);
- reward_space(a) = reward_spaces[a] = Box(low, high, shape=(M,), float64), M = 3 objectives; rewards are
  float64 numpy arrays of shape (M,), undiscounted (the discounts are in `self.gamma`, one per objective);
- an agent is *terminated* when it reaches a destination (e1..e3; absorbing, reward 0 afterwards) and then
  leaves `agents`; every agent still moving is *truncated* after `max_cycles` steps (default: the horizon
  at which the discounted tail of any objective is below 1e-6, env_server.rollout.default_horizon, the same
  cap the Monte Carlo evaluator uses). A terminated agent sits on a destination node, which never blocks
  anyone (blocking is only onto non-destination nodes), so leaving it out changes nothing for the others.

Seeding: `reset(seed=s)` makes the transition generator `np.random.default_rng(s)`; every `step` is exactly
`PathNetworkEnv.step(states[None, :], actions[None, :], rng)` with the actions of agents that already left
set to 0 (stay), so it draws one rng.random((1, N)) per step, as a one-episode batch of the env does.
`reset()` without a seed keeps the generator. Action spaces are seeded separately (PettingZoo convention).

Needs the optional extra `momaland` (pettingzoo + gymnasium). MOMAland itself is not needed: its
`mo_parallel_to_aec` and `api_test` accept this env when it is installed.
"""

from __future__ import annotations

import numpy as np
from gymnasium.spaces import Box, Discrete, MultiDiscrete
from pettingzoo import ParallelEnv

from .path_network import FIRST_DESTINATION, N_ACTIONS, N_NODES, N_OBJECTIVES, NODE_NAMES, PathNetworkEnv
from .rollout import default_horizon

__all__ = ["PathNetworkParallelEnv", "parallel_env", "raw_env"]


def parallel_env(**kwargs) -> PathNetworkParallelEnv:
    """MOMAland's factory name: the parallel path-network env (kwargs: see PathNetworkParallelEnv)."""
    return PathNetworkParallelEnv(**kwargs)


def raw_env(**kwargs) -> PathNetworkParallelEnv:
    return PathNetworkParallelEnv(**kwargs)


class PathNetworkParallelEnv(ParallelEnv):
    """PettingZoo ParallelEnv with MOMAland's vector rewards around a PathNetworkEnv.

    Either pass `path_env` (an existing PathNetworkEnv, used as is) or the PathNetworkEnv keyword arguments
    (n_agents, graph, p_block, bonuses, time_cost, collision_penalty, gamma).
    """

    metadata = {"render_modes": ["ansi"], "name": "mopath_network_v0", "is_parallelizable": True}

    def __init__(self, path_env: PathNetworkEnv | None = None, max_cycles: int | None = None,
                 render_mode: str | None = None, **env_kwargs) -> None:
        if path_env is None:
            path_env = PathNetworkEnv(**env_kwargs)
        elif env_kwargs:
            raise ValueError("pass either path_env or PathNetworkEnv keyword arguments, not both")
        if not isinstance(path_env, PathNetworkEnv):
            raise ValueError(f"path_env must be a PathNetworkEnv, got {type(path_env).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.path_env = path_env
        self.render_mode = render_mode
        self.gamma = np.array(path_env.gamma, dtype=np.float64)
        if max_cycles is None:
            max_cycles = default_horizon(path_env.gamma, path_env.reward_bound)
        if isinstance(max_cycles, bool) or not isinstance(max_cycles, int | np.integer) or max_cycles < 1:
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles!r}")
        self.max_cycles = int(max_cycles)
        n = path_env.n_agents
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        # Tight per-objective reward bounds: r^m in {0, -tc, -tc - cp, bonus_m - tc}.
        tc, cp = path_env.time_cost, path_env.collision_penalty
        values = np.stack([np.zeros(N_OBJECTIVES), np.full(N_OBJECTIVES, -tc), np.full(N_OBJECTIVES, -tc - cp),
                           np.asarray(path_env.bonuses) - tc])
        self._reward_space = Box(low=values.min(axis=0), high=values.max(axis=0), shape=(N_OBJECTIVES,),
                                 dtype=np.float64)
        # One space object per agent (PettingZoo requires the same object on every call for an agent).
        self.observation_spaces = {a: Discrete(N_NODES) for a in self.possible_agents}
        self.action_spaces = {a: Discrete(N_ACTIONS) for a in self.possible_agents}
        self.reward_spaces = {a: self._reward_space for a in self.possible_agents}
        self.state_space = MultiDiscrete(np.full(n, N_NODES, dtype=np.int64))
        self._states = np.asarray(path_env.initial_states(), dtype=np.int64).copy()
        self._rng = np.random.default_rng()
        self._t = 0

    # ---------------------------------------------------------------------------------------- spaces

    def observation_space(self, agent: str) -> Discrete:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> Discrete:
        return self.action_spaces[agent]

    def reward_space(self, agent: str) -> Box:
        """MOMAland: the space of agent's vector reward, shape (M,)."""
        return self.reward_spaces[agent]

    @property
    def num_objectives(self) -> int:
        return N_OBJECTIVES

    # ------------------------------------------------------------------------------------------- API

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._states = np.asarray(self.path_env.initial_states(), dtype=np.int64).copy()
        self._t = 0
        absorbed = self._states >= FIRST_DESTINATION
        self.agents = [a for a, done in zip(self.possible_agents, absorbed, strict=True) if not done]
        return {a: int(self._states[self._index[a]]) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict):
        live = list(self.agents)
        joint = np.zeros(len(self.possible_agents), dtype=np.int64)  # agents that left: stay
        for a in live:
            if a not in actions:
                raise ValueError(f"no action for live agent {a}")
            act = actions[a]
            if not self.action_spaces[a].contains(act):
                raise ValueError(f"action {act!r} of {a} is not in {self.action_spaces[a]}")
            joint[self._index[a]] = int(act)
        nxt, rew = self.path_env.step(self._states[None, :], joint[None, :], self._rng)
        self._states = nxt[0]
        self._t += 1
        rewards, terminations, truncations, observations, infos = {}, {}, {}, {}, {}
        for a in live:
            i = self._index[a]
            rewards[a] = rew[0, i].copy()
            terminations[a] = bool(self._states[i] >= FIRST_DESTINATION)
            truncations[a] = (not terminations[a]) and self._t >= self.max_cycles
            observations[a] = int(self._states[i])
            infos[a] = {}
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The joint state: every agent's node (N,), int64."""
        return self._states.copy()

    def render(self):
        if self.render_mode is None:
            return None
        return f"t={self._t} " + " ".join(f"{a}@{NODE_NAMES[int(self._states[self._index[a]])]}"
                                         for a in self.possible_agents)

    def close(self) -> None:
        pass
