"""Command-line flags generated from the config models: one documented field, one flag (as CleanRL's Args).

Every field of `PathNetworkConfig` (the built-in environment), `AlgorithmParams` and the scalar fields of
`RunConfig` becomes a flag named after it (`params.eta_theta` -> `--eta-theta`), typed from its annotation (bool
fields get `--x/--no-x`, Literal fields `choices`) and documented by the field's docstring. A new config field
therefore gets its flag and help text by being written down once. A few flags have short aliases kept for
compatibility (`--agents` for `--n-agents`). The fault flags (`--drop`, `--delay`, ...) set `faults.links.*` and
read durations such as 20ms.

`overrides(args)` turns the parsed flags into the nested dict `agent_node.runtime.config.load_config` layers over the
defaults and the TOML file; a flag not given leaves the field alone.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import sys
import textwrap
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from pydantic import ValidationError

from momarl.agent_node.runtime.config import (
    RunConfig,
    UserError,
    build_graph_from_config,
    format_validation_error,
    load_config,
)
from momarl.agent_node.runtime.envs import PathNetworkConfig
from momarl.agent_node.runtime.faults import LINK_KINDS, FaultConfig, LinkFaultKind
from momarl.agent_node.runtime.netmodels import Deadlines
from momarl.coordinator_free.graph import diameter, eccentricity
from momarl.coordinator_free.params import AlgorithmParams


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a class body (`x: int = 1` followed by `\"\"\"doc\"\"\"`), by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in zip(body, body[1:], strict=False):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def parse_duration_ms(text: str, flag: str) -> float:
    """'20ms', '0.5s' or a bare number of milliseconds."""
    t = text.strip().lower()
    try:
        if t.endswith("ms"):
            return float(t[:-2])
        if t.endswith("s"):
            return 1000.0 * float(t[:-1])
        return float(t)
    except ValueError:
        raise UserError(f"{flag}: cannot read a duration from {text!r} (use e.g. 20ms or 0.1s)") from None


@dataclass(frozen=True)
class Flag:
    """One command-line flag that sets one config field."""

    path: tuple[str, ...]  # where the value goes in the config dict, e.g. ("params", "eta_theta")
    names: tuple[str, ...]  # "--eta-theta", aliases after it
    kwargs: dict  # argparse keyword arguments (type, choices, nargs, action, help)
    convert: Callable[[object, str], object] | None = None  # value, flag name -> config value

    @property
    def dest(self) -> str:
        return "cfg__" + "__".join(self.path)


# Short names kept from earlier versions of the CLI (and used throughout the docs).
ALIASES = {("env", "n_agents"): ("--agents",)}
# Fields without a flag: what only a TOML file can say well (another environment comes with its own fields).
NO_FLAG = {("env", "name"), ("env", "module")}


def _strip_none(tp):
    """X | None -> X."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0] if len(rest) == 1 else typing.Union[tuple(rest)]  # noqa: UP007 - built at run time
    return tp


def _kwargs_for(tp, default) -> dict:
    tp = _strip_none(tp)
    origin = typing.get_origin(tp)
    if tp is bool:
        return {"action": argparse.BooleanOptionalAction}
    if tp in (int, float):
        return {"type": tp}
    if tp is Path:
        return {"type": Path}
    if origin is typing.Literal:
        return {"choices": [str(a) for a in typing.get_args(tp)]}
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis and args[0] in (int, float):
            return {"type": args[0], "nargs": "+"}
        if args and all(a is args[0] for a in args) and args[0] in (int, float):
            return {"type": args[0], "nargs": len(args)}
    return {"type": str}  # str, and unions such as Literal["inverse_square"] | float: pydantic validates


def _model_fields(cls) -> dict[str, tuple[object, object]]:
    """name -> (annotation, default) of a pydantic model or a stdlib dataclass."""
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls)
        return {f.name: (hints[f.name], f.default) for f in dataclasses.fields(cls)}
    return {name: (f.annotation, f.default) for name, f in cls.model_fields.items()}


def _help(doc: str, default) -> str:
    doc = doc.replace("%", "%%")
    if default is None or default is dataclasses.MISSING:
        return doc
    shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
    return f"{doc} (default: {shown})"


def _generated(section: tuple[str, ...], cls, skip: set[str] = frozenset()) -> list[Flag]:
    docs = field_docs(cls)
    out = []
    for name, (tp, default) in _model_fields(cls).items():
        path = (*section, name)
        if name in skip or path in NO_FLAG:
            continue
        kw = _kwargs_for(tp, default)
        if "choices" not in kw and "action" not in kw:
            nargs = kw.get("nargs")
            kw["metavar"] = (name.upper(),) * nargs if isinstance(nargs, int) else name.upper()
        kw["help"] = _help(docs.get(name, ""), default)
        out.append(Flag(path, (f"--{name.replace('_', '-')}", *ALIASES.get(path, ())), kw))
    return out


def _duration(value, flag: str) -> float:
    return parse_duration_ms(str(value), flag)


def _kind_flag(k: LinkFaultKind) -> Flag:
    if k.unit == "ms":
        return Flag(("faults", "links", k.field), (k.flag,),
                    {"metavar": "DURATION", "help": k.help + " (e.g. 20ms, 0.1s)"}, _duration)
    return Flag(("faults", "links", k.field), (k.flag,), {"type": float, "metavar": "P", "help": k.help})


@cache
def fault_flags() -> tuple[Flag, ...]:
    """The fault flags, one per fault kind (agent_node.runtime.faults.LINK_KINDS) plus FaultConfig's seed and round
    deadline: `momarl fault` takes them all, the training commands those of `train_fault_flags` (the rest via
    --config / --fault-schedule)."""
    fault = field_docs(FaultConfig)
    return (
        *(_kind_flag(k) for k in LINK_KINDS if k.train_flag),
        Flag(("faults", "seed"), ("--fault-seed",), {"type": int, "metavar": "SEED", "help": fault["seed"]}),
        *(_kind_flag(k) for k in LINK_KINDS if not k.train_flag),
        Flag(("faults", "round_timeout_ms"), ("--round-timeout",),
             {"metavar": "DURATION", "help": fault["round_timeout_ms"] + " (e.g. 200ms)"}, _duration),
    )


def _fault_flags() -> list[Flag]:
    """The training commands' fault flags (unlike `momarl fault`'s, a flag not given means the default)."""
    train = {k.field for k in LINK_KINDS if k.train_flag}
    out = []
    for f in fault_flags():
        if f.path == ("faults", "seed"):
            out.append(dataclasses.replace(f, kwargs={**f.kwargs, "help": f.kwargs["help"] + " (default: --seed)"}))
        elif f.path[:2] == ("faults", "links") and f.path[2] in train:
            out.append(f)
    return out


@cache
def train_flags() -> tuple[Flag, ...]:
    """The flags of every command that runs a training (train, launch, compose)."""
    top = [f for f in _generated((), RunConfig) if f.path[0] not in ("env", "params", "faults")]
    env = _generated(("env",), PathNetworkConfig)  # the built-in's fields; another environment's: in a TOML file
    return tuple(top + env + _generated(("params",), AlgorithmParams) + _fault_flags())


def add_train_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="TOML file with top-level fields and [env], [params], [faults] tables "
                   "(flags override it)")
    groups = {"": p.add_argument_group("run"), "env": p.add_argument_group("environment (PathNetworkConfig)"),
              "params": p.add_argument_group("algorithm (AlgorithmParams)"),
              "faults": p.add_argument_group("injected faults (FaultConfig)")}
    for f in train_flags():
        group = groups[f.path[0] if len(f.path) > 1 else ""]
        group.add_argument(*f.names, dest=f.dest, default=None, **f.kwargs)
    groups["faults"].add_argument("--fault-schedule", type=Path,
                                  help="TOML file with [links], [per_link], [[partitions]], [[crashes]] "
                                       "(docs/USAGE.md, Faults)")
    p.add_argument("--eval-episodes", type=int, default=500, help="Monte Carlo episodes for summary.json")


def read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{what} not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: invalid TOML: {e}") from None


def overrides(args) -> dict:
    """The given train flags as the nested override dict of load_config (the fault schedule file first)."""
    o: dict = {}
    if getattr(args, "fault_schedule", None) is not None:
        o["faults"] = read_toml(args.fault_schedule, "fault schedule")
    for f in train_flags():
        value = getattr(args, f.dest, None)
        if value is None:
            continue
        if f.convert is not None:
            value = f.convert(value, f.names[0])
        node = o
        for key in f.path[:-1]:
            node = node.setdefault(key, {})
        node[f.path[-1]] = list(value) if isinstance(value, list) else value
    return o


def check_eval_episodes(args) -> int:
    if args.eval_episodes < 1:
        raise UserError("--eval-episodes must be >= 1")
    return args.eval_episodes


# ----------------------------------------------------------------------------- deadlines (launch, compose)
# Generated from momarl.agent_node.runtime.netmodels.Deadlines like the train flags; a field named x_s gets the
# flag --x.
DEADLINE_ALIASES = {"neighbour_round_timeout_s": ("--neighbour-timeout",)}


@cache
def deadline_flags() -> tuple[Flag, ...]:
    docs = field_docs(Deadlines)
    out = []
    for name, (tp, default) in _model_fields(Deadlines).items():
        kw = _kwargs_for(tp, default)
        if "choices" not in kw:
            kw["metavar"] = "S" if name.endswith("_s") else "MS" if name.endswith("_ms") else name.upper()
        kw["help"] = _help(docs.get(name, ""), default)
        flag = "--" + name.removesuffix("_s").replace("_", "-")
        out.append(Flag(("deadlines", name), (flag, *DEADLINE_ALIASES.get(name, ())), kw))
    return tuple(out)


def add_deadline_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("deadlines (momarl.agent_node.runtime.netmodels.Deadlines)")
    for f in deadline_flags():
        g.add_argument(*f.names, dest="deadline__" + f.path[-1], default=None, **f.kwargs)


def deadlines_from_args(args) -> Deadlines:
    """The deadline flags (None: the default) -> Deadlines."""
    given = {}
    for f in deadline_flags():
        v = getattr(args, "deadline__" + f.path[-1], None)
        if v is not None:
            if isinstance(v, float) and v <= 0:
                raise UserError(f"{f.names[0]} must be > 0")
            given[f.path[-1]] = v
    try:
        return Deadlines(**given)
    except ValidationError as e:
        raise UserError(format_validation_error(e)) from None


def kappa_notice(cfg: RunConfig) -> str | None:
    """A one-line notice when kappa is beyond the graph's diameter: every agent's kappa-hop neighbourhood is then
    the whole graph, as with kappa = diameter (fewer relay rounds). None otherwise, or when the diameter would be
    costly to find (it takes a breadth-first search from every node)."""
    k, n = cfg.params.kappa, cfg.env.n_agents
    if k <= 1 or n == 1:
        return None
    graph = build_graph_from_config(cfg.env)
    if k <= eccentricity(graph, 0):  # the eccentricity of node 0 <= diameter: the common case
        return None
    if n * (n + len(graph.edges)) > 5_000_000:
        return None
    diam = diameter(graph)
    if k <= diam:
        return None
    return (f"note: kappa = {k} is beyond the diameter ({diam}) of this {cfg.env.graph} graph of {n} agents: "
            f"every agent sees every other's state and reward, as with kappa = {diam} (fewer relay rounds)")


def load_run_config(args) -> RunConfig:
    """--config FILE and the train flags -> the resolved RunConfig (and the kappa notice on stderr)."""
    cfg = load_config(args.config, overrides(args))
    note = kappa_notice(cfg)
    if note:
        print(f"momarl: {note}", file=sys.stderr)
    return cfg


def resume_conflicts(args) -> list[str]:
    """The training and deadline flags given with --resume (a resumed run keeps the config it was started with)."""
    given = [name for name, dest in (("--config", "config"), ("--fault-schedule", "fault_schedule"))
             if getattr(args, dest, None) is not None]
    given += [f.names[0] for f in train_flags() if getattr(args, f.dest, None) is not None and f.path != ("progress",)]
    given += [f.names[0] for f in deadline_flags() if getattr(args, "deadline__" + f.path[-1], None) is not None]
    given += [name for name, dest in (("--tls", "tls"), ("--insecure", "insecure")) if getattr(args, dest, False)]
    return given
