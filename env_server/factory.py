"""Environments from their config, and the env-server core every engine uses.

The one place where an `EnvConfig` becomes an environment object (the env-server process, the in-process
engines and the evaluator call it; agent processes never do: they read the sizes from the run config). The
environment's kind (agent_node.runtime.envs) names its factory; the path network's is `path_network` below.
"""

from __future__ import annotations

import importlib

from momarl.agent_node.runtime.config import UserError, build_graph_from_config
from momarl.agent_node.runtime.envs import EnvConfig, PathNetworkConfig, env_kind, n_objectives
from momarl.coordinator_free.agent import STREAM_ENV, EnvSpec, agent_rng
from momarl.coordinator_free.graph import Graph
from momarl.coordinator_free.params import AlgorithmParams

from .base import NetworkedMOEnv
from .path_network import PathNetworkEnv
from .server import EnvServerCore


def path_network(env: PathNetworkConfig, graph: Graph) -> PathNetworkEnv:
    return PathNetworkEnv(n_agents=env.n_agents, graph=graph, p_block=env.p_block, bonuses=env.bonuses,
                          gamma=env.gamma)


def build_env(env: EnvConfig) -> NetworkedMOEnv:
    kind = env_kind(env.name)
    module, _, attr = kind.factory.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise UserError(f"env: environment {kind.name!r}: cannot load its factory {kind.factory} ({e})") from None
    graph = build_graph_from_config(env)
    try:
        built = factory(env, graph)
    except ValueError as e:
        raise UserError(f"env: {e}") from None
    m = n_objectives(env)
    if built.n_objectives != m or built.n_agents != env.n_agents:
        raise UserError(f"env: environment {kind.name!r} built an env with N = {built.n_agents}, M = "
                        f"{built.n_objectives} from a config of N = {env.n_agents}, M = {m}")
    return built


def env_spec_of(env) -> EnvSpec:
    """The sizes an agent needs of an environment (written to run_config.json for the agent processes)."""
    return EnvSpec(env.n_agents, env.n_local_states, env.n_local_actions, tuple(float(g) for g in env.gamma))


def make_env_server(env, params: AlgorithmParams, seed: int) -> EnvServerCore:
    """The env-server core of a run: the same RNG stream in every engine, hence the same trajectories."""
    return EnvServerCore(env, params.episodes, params.horizon, slice(params.critic_episodes, None),
                         agent_rng(seed, STREAM_ENV, 0))
