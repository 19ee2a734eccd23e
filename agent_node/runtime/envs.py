"""The environment registry: an environment's name -> its config model, its factory, M and its "stay" action.

Everything the runtime needs to know of an environment without building one lives in its `EnvKind`: the
pydantic model of its [env] table (a subclass of `EnvConfig`, which holds what every process reads: N and the
communication graph), the number of objectives M and the action that keeps an agent where it is (used for an
agent whose action missed its deadline and for the stay-forever reference point of `momarl front`). The
factory is named by a "module:callable" string, so this layer imports no environment code:
env_server.factory.build_env imports it and calls `callable(config, graph)`.

A user's environment is registered by their own module (`register_env` at import) and selected by
`[env] name = ...` with `module = ...` naming that module: every process (the launched agents and env server
too) imports it before it reads the rest of the table, so the module must be importable there (installed, or
on PYTHONPATH). docs/USAGE.md ("Your own environment") shows one.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer, model_validator

from momarl.coordinator_free.graph import GRAPH_KINDS

BUILTIN = "path_network"


class EnvConfig(BaseModel):
    """What every environment's [env] table holds: its name, N and the communication graph G. An environment's
    own config model subclasses it with `name: Literal["<its name>"] = "<its name>"` and its own fields."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    name: str = BUILTIN
    """Environment name (agent_node.runtime.envs registry)."""
    module: str | None = None
    """Python module that registers this environment (agent_node.runtime.envs.register_env), imported by every process
    before the table is read; None: a built-in environment."""
    n_agents: int = Field(10, ge=1, le=100_000)
    """N: number of agents."""
    graph: str = "ring"
    """Communication graph G: ring, line, grid, complete, random_geometric, edges."""
    graph_radius: float | None = Field(None, gt=0)
    """Connection radius of random_geometric (points uniform in the unit square)."""
    graph_seed: int = 0
    """Seed of the random_geometric point positions."""
    edges_file: Path | None = None
    """File of 'i j' lines (0-based agent ids) for graph = edges."""

    @field_validator("graph")
    @classmethod
    def _known_graph(cls, v: str) -> str:
        if v not in GRAPH_KINDS:
            raise ValueError(f"unknown graph {v!r}; choose one of {', '.join(GRAPH_KINDS)}")
        return v

    @model_validator(mode="after")
    def _graph_options(self) -> EnvConfig:
        if self.graph == "random_geometric" and self.graph_radius is None:
            raise ValueError("graph = random_geometric needs graph_radius (e.g. 0.3)")
        if self.graph == "edges" and self.edges_file is None:
            raise ValueError("graph = edges needs edges_file")
        return self

    @model_serializer(mode="wrap")
    def _without_empty_module(self, handler):
        # a built-in's table (config.json, run_config.json) reads as it did before environments had modules
        data = handler(self)
        if isinstance(data, dict) and data.get("module", "") is None:
            del data["module"]
        return data


class PathNetworkConfig(EnvConfig):
    """The paper's robot path network (../shared/spec/path_network.md), the built-in environment."""

    name: Literal["path_network"] = "path_network"
    """Environment name; path_network is the built-in, others are registered (agent_node.runtime.envs)."""
    n_agents: int = Field(10, ge=1, le=100_000)
    """N: number of agents (robots); agent i starts at b_{(i mod 5)+1}."""
    p_block: float = Field(0.5, ge=0.0, le=1.0)
    """Probability that a move onto a node occupied by a 1-hop neighbour is blocked."""
    bonuses: tuple[float, float, float] = (0.5, 1.5, 1.0)
    """Arrival bonus at e1, e2, e3 (objectives 1, 2, 3)."""
    gamma: tuple[float, float, float] = (0.9, 0.9, 0.9)
    """Discount factor gamma^m of each objective, in (0, 1)."""

    @field_validator("gamma")
    @classmethod
    def _gamma_range(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(0.0 < g < 1.0 for g in v):
            raise ValueError(f"every gamma must lie in (0, 1), got {v}")
        return v


@dataclass(frozen=True)
class EnvKind:
    """One environment as the runtime sees it before building it."""

    name: str
    config: type[EnvConfig]  # the model of its [env] table; its `name` field defaults to `name`
    factory: str  # "module:callable", called as callable(config, graph) -> the env (env_server.base protocol)
    n_objectives: Callable[[EnvConfig], int]  # M of the env this config builds
    stay_action: Callable[[EnvConfig], int | None]  # the local action that keeps an agent in place; None: none


_KINDS: dict[str, EnvKind] = {}


def register_env(kind: EnvKind) -> EnvKind:
    """Make `kind` selectable as [env] name = kind.name. Registering the same name again with the same factory
    replaces it (a module imported twice); another factory under a taken name is an error."""
    if not (isinstance(kind.config, type) and issubclass(kind.config, EnvConfig)):
        raise ValueError(f"environment {kind.name!r}: config must be a subclass of EnvConfig, got {kind.config!r}")
    default = kind.config.model_fields["name"].default
    if default != kind.name:
        raise ValueError(f"environment {kind.name!r}: its config's name field defaults to {default!r}")
    module, sep, attr = kind.factory.partition(":")
    if not (module and sep and attr):
        raise ValueError(f"environment {kind.name!r}: factory must read 'module:callable', got {kind.factory!r}")
    old = _KINDS.get(kind.name)
    if old is not None and old.factory != kind.factory:
        raise ValueError(f"environment {kind.name!r} is already registered (factory {old.factory})")
    _KINDS[kind.name] = kind
    return kind


def env_kind(name: str) -> EnvKind:
    try:
        return _KINDS[name]
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; registered: {', '.join(sorted(_KINDS))} (an environment "
                         "of your own needs module = the module that registers it)") from None


def env_names() -> tuple[str, ...]:
    return tuple(sorted(_KINDS))


def n_objectives(env: EnvConfig) -> int:
    """M of the environment `env` configures."""
    return int(env_kind(env.name).n_objectives(env))


def stay_action(env: EnvConfig) -> int | None:
    """The local action that keeps an agent where it is in the environment `env` configures (None: there is none)."""
    return env_kind(env.name).stay_action(env)


def validate_env(value) -> EnvConfig:
    """An [env] table (a dict) -> the config model of the environment it names, after importing its module."""
    if isinstance(value, EnvConfig):
        env_kind(value.name)
        return value
    if not isinstance(value, dict):
        raise ValueError("must be a table")
    module = value.get("module")
    if module is not None:
        if not isinstance(module, str) or not module:
            raise ValueError(f"module must be a module name, got {module!r}")
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise ValueError(f"cannot import module {module!r} ({e}); is it installed or on PYTHONPATH?") from None
    name = value.get("name", BUILTIN)
    if not isinstance(name, str):
        raise ValueError(f"name must be a string, got {name!r}")
    return env_kind(name).config.model_validate(value)


register_env(EnvKind(BUILTIN, PathNetworkConfig, "momarl.env_server.factory:path_network",
                     n_objectives=lambda env: len(env.bonuses),  # one objective per destination's bonus
                     stay_action=lambda env: 0))  # action 0 = stay (path_network.md)
