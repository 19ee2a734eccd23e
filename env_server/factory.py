"""Environments from their config, and the env-server core every engine uses.

The one place where an `EnvConfig` becomes an environment object (the env-server process, the in-process
engines and the evaluator call it; agent processes never do: they read the sizes from the run config).
"""

from __future__ import annotations

from momarl.agent_node.config import EnvConfig, UserError, build_graph_from_config
from momarl.coordinator_free.agent import STREAM_ENV, EnvSpec, agent_rng
from momarl.coordinator_free.params import AlgorithmParams

from .path_network import PathNetworkEnv
from .server import EnvServerCore


def build_env(env: EnvConfig) -> PathNetworkEnv:
    graph = build_graph_from_config(env)
    try:
        return PathNetworkEnv(n_agents=env.n_agents, graph=graph, p_block=env.p_block,
                              bonuses=env.bonuses, gamma=env.gamma)
    except ValueError as e:
        raise UserError(f"env: {e}") from None


def env_spec_of(env) -> EnvSpec:
    """The sizes an agent needs of an environment (written to run_config.json for the agent processes)."""
    return EnvSpec(env.n_agents, env.n_local_states, env.n_local_actions, tuple(float(g) for g in env.gamma))


def make_env_server(env, params: AlgorithmParams, seed: int) -> EnvServerCore:
    """The env-server core of a run: the same RNG stream in every engine, hence the same trajectories."""
    return EnvServerCore(env, params.episodes, params.horizon, slice(params.critic_episodes, None),
                         agent_rng(seed, STREAM_ENV, 0))
