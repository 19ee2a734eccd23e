"""The run configuration: one typed object per run, from defaults, a TOML file and CLI flags.

It lives below every process that reads it (agent, env server, launcher); the environment itself is built
from its `EnvConfig` (agent_node.runtime.envs, the environment registry) by env_server.factory.build_env, so an agent
process never constructs one.

Defaults reproduce the paper's setting (Section 5): N = 10 agents on a ring, kappa = 1, M = 3
objectives, starts b1..b5, b1..b5. `RunConfig.model_dump()` is written to every run directory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, SerializeAsAny, ValidationError, field_validator, model_validator

from momarl.agent_node.runtime.envs import EnvConfig, PathNetworkConfig, n_objectives, validate_env
from momarl.agent_node.runtime.faults import FaultConfig
from momarl.coordinator_free.graph import Graph, build_graph, parse_edge_list
from momarl.coordinator_free.params import PRESETS, AlgorithmParams


class UserError(ValueError):
    """A user mistake (configuration, flags, files named by the user): every entry point prints its message as
    one line and exits with status 2, never a traceback. The one user-error type of the project."""


def make_folder(path: Path, what: str = "folder") -> None:
    """mkdir -p a folder the user named (an output folder); one that cannot be made is a UserError."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {what} {path}: {e.strerror or e}") from None


class RunConfig(BaseModel):
    """Everything a training run needs; logged at the start of every run."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    algorithm: Literal["distributed", "centralized"] = "distributed"
    """distributed: Algorithm 3 (one state machine per agent); centralized: the MOAC baseline."""
    seed: int = Field(0, ge=0)
    """Seed of every random stream (initial theta, actions, transitions, T-hat)."""
    preset: Literal["default", "paper"] = "default"
    """Named algorithm parameters (coordinator_free.params.PRESETS) under [params] and the flags: default = the
    embedded defaults; paper = the algorithm as printed (constant eta_w, critic restarted from w = 0, Metropolis
    averaging, no trust region, theta_T-hat as the policy). config.json shows the resolved values."""
    env: SerializeAsAny[EnvConfig] = PathNetworkConfig()
    """The environment: [env] name selects its config model (agent_node.runtime.envs); default the path network."""
    params: AlgorithmParams = AlgorithmParams()
    """Algorithm hyper-parameters (coordinator_free.params.AlgorithmParams)."""
    faults: FaultConfig = FaultConfig()
    """Injected link faults (drops, delays, duplicates, partitions, crashes); none by default."""
    out: Path = Path("runs")
    """Parent folder of run directories."""
    run_name: str | None = None
    """Run directory name; default <algorithm>-N<n>-<graph>-k<kappa>-T<iterations>[-<engine>][-<faults>]-s<seed>
    (the engine and its round schedule when not `train`'s, the injected faults when any: see run_name_tags)."""
    progress: bool = True
    """Show a progress bar."""

    @field_validator("env", mode="before")
    @classmethod
    def _env_of_its_kind(cls, v):
        return validate_env(v)

    @model_validator(mode="before")
    @classmethod
    def _fault_seed_follows_seed(cls, data):
        """faults.seed not given: the run's seed, so that a seed sweep also varies the fault realization (an explicit
        faults.seed fixes it). Resolved here, so config.json and every process see the concrete value."""
        if not isinstance(data, dict):
            return data
        seed = data.get("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            return data  # the seed's own validation reports it
        f = data.get("faults")
        if f is None:
            return {**data, "faults": {"seed": seed}}
        if isinstance(f, dict) and "seed" not in f:
            return {**data, "faults": {**f, "seed": seed}}
        if isinstance(f, FaultConfig) and "seed" not in f.model_fields_set:
            return {**data, "faults": f.model_copy(update={"seed": seed})}
        return data

    @model_validator(mode="after")
    def _lambda_init_size(self) -> RunConfig:
        m = n_objectives(self.env)
        if self.params.lambda_init is not None and len(self.params.lambda_init) != m:
            raise ValueError(f"params.lambda_init has {len(self.params.lambda_init)} entries; the environment has "
                             f"M = {m} objectives")
        return self

    def resolved_run_name(self, engine: tuple[str, ...] = ()) -> str:
        """run_name, or the default name. engine: the words naming the engine where it is not `train`'s, e.g.
        ("launch",) or ("launch", "lockstep") (the caller knows its defaults)."""
        if self.run_name:
            return self.run_name
        e, p = self.env, self.params
        tags = "".join(f"-{t}" for t in (*engine, *fault_tags(self.faults, self.seed)))
        return f"{self.algorithm}-N{e.n_agents}-{e.graph}-k{p.kappa}-T{p.iterations}{tags}-s{self.seed}"

    def run_dir(self, engine: tuple[str, ...] = ()) -> Path:
        return self.out / self.resolved_run_name(engine)


def _g(x: float) -> str:
    return f"{x:g}"


def fault_tags(f: FaultConfig, seed: int) -> list[str]:
    """The words of a default run name that tell the injected faults apart: [] without faults; drop0.3, delay20ms,
    jitter10ms, dup0.1 for the faults of every link; a short hash of the rest of the schedule (per-link overrides,
    partitions, crashes); the fault seed when it is not the run's; the round timeout when not the default."""
    if not f.active:
        return []
    link = f.links
    every = ((f"drop{_g(link.drop)}", link.drop), (f"delay{_g(link.delay_ms)}ms", link.delay_ms),
             (f"jitter{_g(link.jitter_ms)}ms", link.jitter_ms), (f"dup{_g(link.duplicate)}", link.duplicate))
    tags = [t for t, v in every if v]
    if f.per_link or f.partitions or f.crashes:
        import hashlib

        rest = f.model_dump_json(include={"per_link", "partitions", "crashes"})
        kinds = "".join(k for k, v in (("link", f.per_link), ("part", f.partitions), ("crash", f.crashes)) if v)
        tags.append(f"{kinds}{hashlib.sha1(rest.encode()).hexdigest()[:6]}")
    if f.seed != seed:
        tags.append(f"fs{f.seed}")
    if f.round_timeout_ms != FaultConfig.model_fields["round_timeout_ms"].default:
        tags.append(f"rt{_g(f.round_timeout_ms)}ms")
    return tags


def format_validation_error(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"] if not str(x).startswith("function-"))
        msg = e["msg"].removeprefix("Value error, ")
        lines.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(dict.fromkeys(lines))


def load_config(path: Path | None = None, overrides: dict | None = None) -> RunConfig:
    """Defaults <- TOML file <- overrides (nested dicts, e.g. {"env": {"n_agents": 4}})."""
    data: dict = {}
    if path is not None:
        import tomllib  # here, not at the top: a runtime process reads its JSON run config and never a TOML file

        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise UserError(f"config file not found: {path}") from None
        except tomllib.TOMLDecodeError as e:
            raise UserError(f"{path}: invalid TOML: {e}") from None
    for key, value in (overrides or {}).items():
        if isinstance(value, dict):
            section = data.setdefault(key, {})
            if not isinstance(section, dict):
                raise UserError(f"{key} must be a table")
            section.update(value)
        else:
            data[key] = value
    preset = data.get("preset", "default")
    if preset not in PRESETS:
        raise UserError(f"preset: must be one of {', '.join(PRESETS)}, got {preset!r}")
    if not isinstance(data.get("params", {}), dict):
        raise UserError("params must be a table")
    data["params"] = {**PRESETS[preset], **data.get("params", {})}  # what is given explicitly wins over the preset
    try:
        return RunConfig.model_validate(data)
    except ValidationError as e:
        raise UserError(format_validation_error(e)) from None


def build_graph_from_config(env: EnvConfig) -> Graph:
    edges = None
    if env.graph == "edges":
        try:
            text = Path(env.edges_file).read_text()
        except OSError as e:
            raise UserError(f"cannot read edges_file {env.edges_file}: {e.strerror}") from None
        edges = parse_edge_list(text)
    try:
        return build_graph(env.graph, env.n_agents, radius=env.graph_radius, seed=env.graph_seed, edges=edges)
    except ValueError as e:
        raise UserError(f"env.graph: {e}") from None
