"""`momarl study STUDY.toml --out DIR [--workers W] [--fail-fast]`: conditions x seeds as ordinary runs, in
parallel, resumable, with a paired comparison against a baseline condition.

The study file (TOML):

  name = "drops"
  baseline = "fault-free"        # the condition every other one is compared with, paired by seed (default: the first)
  seeds = [0, 1, 2, 3, 4]
  engine = "train"               # or "launch"; a condition may override it
  eval_episodes = 500            # Monte Carlo episodes of each run's summary.json (optional)
  [base]                         # the run config of `momarl train --config` (algorithm, preset, [env], [params],
  [base.env]                     #   [faults]) and [base.launch]: the launch options (tls, insecure, restarts, host
  n_agents = 10                  #   and the deadline fields of runtime.netmodels.Deadlines, e.g. round_schedule)
  [base.params]
  iterations = 300
  [[condition]]
  name = "fault-free"
  [[condition]]
  name = "drop"
  faults = { links = { drop = [0.1, 0.3] } }   # a list over a one-value field: conditions drop-0.1, drop-0.3

A condition overrides any of these fields (tables merge field by field); a list where the field holds one value
(for a field that holds a list, a list of lists) expands into one condition per value, named <name>-<value> (with
several lists: the product, named <name>-<field><value>-...). Every (condition, seed) is a cell, an ordinary run
directory DIR/runs/<condition>-s<seed>/ (seed = that seed; the fault seed follows it unless the file fixes it).

DIR holds:
  runs/<cell>/         the run directories
  cells/<cell>.json    what the cell runs (config, engine, launch options): a rerun compares it with the study file
  logs/<cell>.log      the output of the cell's process
  state.json           every cell's state (pending, running, done, failed, interrupted), log tail of a failure
  study.toml           the study file as last run
  study.json, study.csv, summary.md, curves.png, comparison.png   the report (launch.study_report)

Running: each cell is a child process in its own session, so a cell never sees the terminal's Ctrl-C, forked
from the study's fork server (multiprocessing "forkserver" with the cell's modules preloaded: the Python start and
imports are paid once per study, not once per cell; `python -m momarl.launch.study --cell SPEC --run-dir DIR`
runs one cell by hand the same way); the runner ends them all (SIGTERM, which a launched cell turns into ending its own
processes, then SIGKILL). At most W cores' worth of cells run at once (default: the CPU count): an in-process
cell counts 1, a launched cell its N + 1 processes. The same command again skips the cells with a summary.json,
continues an interrupted cell with the existing `--resume` (its checkpoints) and starts one without a checkpoint
again after moving its directory to runs/.attempts/ (nothing is deleted); a cell whose settings the study file no
longer gives is refused in one line (new cells just run). A failed cell is recorded (state.json, with the tail
of its log) and the others go on, unless --fail-fast.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import itertools
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import ValidationError

from momarl.agent_node.runtime.config import (
    RunConfig,
    UserError,
    build_graph_from_config,
    format_validation_error,
    load_config,
    make_folder,
)
from momarl.agent_node.runtime.netmodels import Deadlines
from momarl.agent_node.runtime.rundir import RunDir, atomic_write, atomic_write_json

from .flags import _model_fields, _strip_none, read_toml
from .procs import killpg, last_lines

ENGINES = ("train", "launch")
TOP_KEYS = ("name", "description", "baseline", "seeds", "engine", "eval_episodes", "base", "condition")
CONFIG_KEYS = ("algorithm", "preset", "env", "params", "faults")  # RunConfig fields a study sets
CONDITION_KEYS = ("name", "engine", "eval_episodes", "launch", *CONFIG_KEYS)
LAUNCH_OPTIONS = {"tls": bool, "insecure": bool, "restarts": int, "host": str}  # LaunchOptions a study sets
CELL_PRELOAD = ["momarl.launch.study", "momarl.launch.run", "momarl.launch.launch"]  # what a cell imports
TERM_GRACE_S = 10.0  # a launched cell ends its N + 1 processes within launch.procs' grace (3 s) and finalizes nothing
POLL_S = 0.2
LOG_TAIL_LINES = 15
STATES = ("pending", "running", "done", "failed", "interrupted")


# ----------------------------------------------------------------------------------------------- the study file
@dataclass(frozen=True)
class Condition:
    name: str
    engine: str
    config: dict  # the RunConfig fields of CONFIG_KEYS (base merged with the condition)
    launch: dict  # LAUNCH_OPTIONS and Deadlines fields
    eval_episodes: int


@dataclass(frozen=True)
class Study:
    name: str
    baseline: str
    seeds: tuple[int, ...]
    conditions: tuple[Condition, ...]
    source: str = ""  # the study file's text (copied to DIR/study.toml)
    description: str = ""

    def condition(self, name: str) -> Condition:
        return next(c for c in self.conditions if c.name == name)


@dataclass(frozen=True)
class Cell:
    condition: str
    seed: int
    engine: str
    config: RunConfig
    launch: dict
    eval_episodes: int

    @property
    def name(self) -> str:
        return cell_name(self.condition, self.seed)

    @property
    def cost(self) -> int:
        """Cores' worth: 1 in-process, N + 1 processes launched."""
        return 1 if self.engine == "train" else self.config.env.n_agents + 1

    def spec(self) -> dict:
        return {"condition": self.condition, "seed": self.seed, "engine": self.engine,
                "config": json.loads(self.config.model_dump_json()), "launch": self.launch,
                "eval_episodes": self.eval_episodes}


def cell_name(condition: str, seed: int) -> str:
    return f"{condition}-s{seed}"


def _merge(base: dict, over: dict) -> dict:
    """Tables merge field by field; any other value replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _field_kind(path: tuple[str, ...]) -> str | None:
    """'one' (a field that holds one value), 'many' (a tuple, list or mapping), 'table' (a nested model) or None."""
    if path and path[0] == "launch":
        return "one" if len(path) == 2 else None
    cls = RunConfig
    for i, key in enumerate(path):
        fields = _model_fields(cls)
        if key not in fields:
            return None
        tp = _strip_none(fields[key][0])
        if isinstance(tp, type) and (dataclasses.is_dataclass(tp) or hasattr(tp, "model_fields")):
            if i == len(path) - 1:
                return "table"
            cls = tp
            continue
        if i != len(path) - 1:
            return None
        origin = typing.get_origin(tp)
        return "many" if origin in (tuple, list, dict) or tp in (tuple, list, dict) else "one"
    return None


def _sweeps(d: dict, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], list]]:
    """The (path, values) of every list that expands a condition: a list at a one-value field (engine included),
    a list of lists at a field that holds a list."""
    out = []
    for k, v in d.items():
        path = (*prefix, k)
        kind = "one" if path == ("engine",) else _field_kind(path)
        if isinstance(v, dict):
            if kind in ("table", None):  # a nested model, the launch table (a mapping field is a value)
                out += _sweeps(v, path)
        elif isinstance(v, list) and v and (kind == "one" or (kind == "many" and all(isinstance(x, list) for x in v))):
            out.append((path, v))
    return out


def _set(d: dict, path: tuple[str, ...], value) -> dict:
    if len(path) == 1:
        return {**d, path[0]: value}
    return {**d, path[0]: _set(d.get(path[0], {}), path[1:], value)}


def _word(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return "_".join(_word(x) for x in v)
    return str(v).lower() if isinstance(v, bool) else str(v)


def expand(cond: dict) -> list[tuple[str | None, dict]]:
    """A condition with list-valued one-value fields -> [(name, condition)], one per combination."""
    sweeps = _sweeps({k: v for k, v in cond.items() if k != "name"})
    name = cond.get("name")
    if not sweeps:
        return [(name, cond)]
    out = []
    for combo in itertools.product(*(vals for _, vals in sweeps)):
        c = dict(cond)
        for (path, _), v in zip(sweeps, combo, strict=True):
            c = _set(c, path, v)
        if len(sweeps) == 1:
            words = [_word(combo[0])] if name else [f"{sweeps[0][0][-1]}-{_word(combo[0])}"]
        else:
            words = [f"{path[-1]}{_word(v)}" for (path, _), v in zip(sweeps, combo, strict=True)]
        out.append(("-".join([name, *words] if name else words), c))
    return out


def _check_launch_table(t, where: str) -> dict:
    if not isinstance(t, dict):
        raise UserError(f"{where}: launch must be a table (e.g. launch = {{ round_schedule = \"lockstep\" }})")
    deadline_fields = Deadlines.model_fields
    for k, v in t.items():
        if k in LAUNCH_OPTIONS:
            tp = LAUNCH_OPTIONS[k]
            if not isinstance(v, tp) or (tp is int and isinstance(v, bool)):
                raise UserError(f"{where}: launch.{k} must be a {tp.__name__}, got {v!r}")
            if k == "restarts" and v < 0:
                raise UserError(f"{where}: launch.restarts must be >= 0, got {v}")
        elif k not in deadline_fields:
            known = ", ".join([*LAUNCH_OPTIONS, *deadline_fields])
            raise UserError(f"{where}: unknown launch option {k!r} (known: {known})")
    if t.get("insecure") and t.get("tls"):
        raise UserError(f"{where}: launch.insecure turns authentication off; it cannot be combined with tls")
    try:
        Deadlines(**{k: v for k, v in t.items() if k in deadline_fields})
    except ValidationError as e:
        raise UserError(f"{where}: launch.{format_validation_error(e)}") from None
    return t


def _check_config_table(d: dict, where: str, allowed: tuple[str, ...]) -> None:
    for k in d:
        if k not in allowed:
            hint = " (the seeds come from the study's seeds = [...])" if k == "seed" else \
                " (every cell writes under --out)" if k in ("out", "run_name") else ""
            raise UserError(f"{where}: unknown field {k!r}{hint}; known: {', '.join(allowed)}")


def _eval_episodes(v, where: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise UserError(f"{where}: eval_episodes must be an integer >= 1, got {v!r}")
    return v


def parse_study(data: dict, where: str = "study", source: str = "") -> Study:
    """A study from the parsed TOML; UserError (one line naming the place) for anything the runs would refuse."""
    for k in data:
        if k not in TOP_KEYS:
            hint = " (did you mean [[condition]]?)" if k in ("conditions", "cond") else ""
            raise UserError(f"{where}: unknown field {k!r}{hint}; known: {', '.join(TOP_KEYS)}")
    name = data.get("name", Path(where).stem)
    if not isinstance(name, str) or not name:
        raise UserError(f"{where}: name must be a non-empty string")
    seeds = data.get("seeds")
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        raise UserError(f"{where}: seeds must be a list of seeds, e.g. seeds = [0, 1, 2] (got {seeds})")
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise UserError(f"{where}: seeds must be a non-empty list of integers >= 0, e.g. seeds = [0, 1, 2]")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"{where}: seeds lists a seed twice: {seeds}")
    engine = data.get("engine", "train")
    if engine not in ENGINES:
        raise UserError(f"{where}: engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    eval_episodes = _eval_episodes(data.get("eval_episodes", 500), where)
    base = data.get("base", {})
    if not isinstance(base, dict):
        raise UserError(f"{where}: base must be a table ([base], [base.env], [base.params], ...)")
    _check_config_table(base, f"{where}: [base]", (*CONFIG_KEYS, "launch"))
    base_launch = _check_launch_table(base.get("launch", {}), f"{where}: [base]")
    raw = data.get("condition")
    if raw is None:
        raise UserError(f"{where}: no [[condition]]: name at least one (e.g. [[condition]] name = \"fault-free\")")
    if not isinstance(raw, list) or not all(isinstance(c, dict) for c in raw):
        raise UserError(f"{where}: condition must be an array of tables ([[condition]])")
    conditions: list[Condition] = []
    for k, cond in enumerate(raw, start=1):
        place = f"{where}: [[condition]] {k}" + (f" ({cond['name']!r})" if isinstance(cond.get("name"), str) else "")
        _check_config_table(cond, place, CONDITION_KEYS)
        if "name" in cond and (not isinstance(cond["name"], str) or not cond["name"]):
            raise UserError(f"{place}: name must be a non-empty string")
        expanded = expand(cond)
        if expanded[0][0] is None:
            raise UserError(f"{place}: a condition needs a name")
        for cname, c in expanded:
            cplace = place if len(expanded) == 1 else f"{place} -> {cname!r}"
            if not all(ch.isalnum() or ch in "-_." for ch in cname):
                raise UserError(f"{cplace}: the name {cname!r} may hold letters, digits, '-', '_' and '.' only "
                                "(it names the cell's folder)")
            c_engine = c.get("engine", engine)
            if c_engine not in ENGINES:
                raise UserError(f"{cplace}: engine must be one of {', '.join(ENGINES)}, got {c_engine!r}")
            cfg = _merge({k2: v for k2, v in base.items() if k2 != "launch"},
                         {k2: v for k2, v in c.items() if k2 in CONFIG_KEYS})
            try:
                resolved = load_config(None, {**cfg, "seed": seeds[0], "progress": False})
            except UserError as e:
                raise UserError(f"{cplace}: {e}") from None
            try:
                build_graph_from_config(resolved.env)  # an edge list that cannot be read, a graph that cannot be
            except UserError as e:
                raise UserError(f"{cplace}: {e}") from None
            launch_opts = {**base_launch, **_check_launch_table(c.get("launch", {}), cplace)}
            if c_engine == "launch" and resolved.algorithm != "distributed":
                raise UserError(f"{cplace}: engine = launch runs algorithm = distributed only")
            if c_engine == "train" and resolved.faults.crashes:
                raise UserError(f"{cplace}: faults.crashes kill processes of a launched run; set engine = \"launch\"")
            if c_engine == "train" and resolved.algorithm == "centralized" and resolved.faults.active:
                raise UserError(f"{cplace}: faults apply to the distributed algorithm's links; the centralized "
                                "baseline has none")
            conditions.append(Condition(cname, c_engine, cfg, launch_opts,
                                        _eval_episodes(c.get("eval_episodes", eval_episodes), cplace)))
    names = [c.name for c in conditions]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UserError(f"{where}: condition name {dup[0]!r} is given twice (every condition needs its own name)")
    baseline = data.get("baseline", names[0])
    if baseline not in names:
        raise UserError(f"{where}: baseline {baseline!r} is not a condition (conditions: {', '.join(names)})")
    return Study(name, baseline, tuple(seeds), tuple(conditions), source, str(data.get("description", "")))


def load_study(path: Path) -> Study:
    path = Path(path)
    data = read_toml(path, "study file")
    return parse_study(data, str(path), path.read_text())


def conditions_baseline_first(study: Study) -> list[Condition]:
    """The study's conditions, the baseline first, then the file's order (the order of cells and of the tables)."""
    return sorted(study.conditions, key=lambda c: c.name != study.baseline)


def cells_of(study: Study, out: Path) -> list[Cell]:
    """Every (condition, seed), seed by seed and in each seed the baseline first, then the file's order: a study
    stopped part way has every condition at the seeds done, paired with the baseline."""
    runs = Path(out) / "runs"
    order = conditions_baseline_first(study)
    cells = []
    for s in study.seeds:
        for c in order:
            cfg = load_config(None, {**c.config, "seed": s, "out": str(runs), "run_name": cell_name(c.name, s),
                                     "progress": False})
            cells.append(Cell(c.name, s, c.engine, cfg, c.launch, c.eval_episodes))
    return cells


# ----------------------------------------------------------------------------------------------- the study folder
@dataclass(frozen=True)
class StudyDir:
    root: Path

    @property
    def runs(self) -> Path:
        return self.root / "runs"

    @property
    def attempts(self) -> Path:
        return self.runs / ".attempts"

    def run_dir(self, cell: str) -> Path:
        return self.runs / cell

    def spec(self, cell: str) -> Path:
        return self.root / "cells" / f"{cell}.json"

    def log(self, cell: str) -> Path:
        return self.root / "logs" / f"{cell}.log"

    @property
    def state(self) -> Path:
        return self.root / "state.json"

    @property
    def study_toml(self) -> Path:
        return self.root / "study.toml"


def _comparable(spec: dict) -> dict:
    cfg = {k: v for k, v in spec["config"].items() if k not in ("out", "run_name", "progress")}
    return {**spec, "config": cfg}


def cell_status(d: StudyDir, cell: Cell) -> str:
    """done (summary.json), resume (a checkpoint to continue from), restart (started, nothing to continue from) or
    new."""
    files = RunDir(d.run_dir(cell.name))
    if files.summary.exists():
        return "done"
    if not files.root.exists():
        return "new"
    ck = files.env_checkpoint if cell.engine == "launch" else files.train_checkpoint
    if ck.exists():
        return "resume"
    return "restart" if any(files.root.iterdir()) else "new"


def check_specs(d: StudyDir, cells: list[Cell], study_path: str) -> None:
    """A cell already written with other settings than the study file now gives: one line, nothing started."""
    for c in cells:
        try:
            old = json.loads(d.spec(c.name).read_text())
        except FileNotFoundError:
            if RunDir(d.run_dir(c.name)).config.exists():
                raise UserError(f"{d.run_dir(c.name)} holds a run the study did not start (no {d.spec(c.name)}); "
                                "pass another --out") from None
            continue
        except (OSError, ValueError):
            raise UserError(f"{d.spec(c.name)} is unreadable; pass another --out") from None
        if _comparable(old) != _comparable(c.spec()):
            raise UserError(f"{study_path}: cell {c.name} in {d.root} was run with other settings than the study "
                            "file now gives it (the file changed); restore the file, or pass another --out")


# ----------------------------------------------------------------------------------------------- the runner
class CellProcess:
    """One cell's process, forked from the study's fork server: its own session (the runner's killpg(pid) ends it
    and every process it started), stdin /dev/null, stdout and stderr appended to its log. poll() and wait() as
    subprocess.Popen's (a negative code: the signal that ended it)."""

    _ctx = None

    def __init__(self, spec: Path, run_dir: Path, resume: bool, log: Path):
        if CellProcess._ctx is None:
            CellProcess._ctx = multiprocessing.get_context("forkserver")
            CellProcess._ctx.set_forkserver_preload(CELL_PRELOAD)
        argv = ["--cell", str(spec), "--run-dir", str(run_dir)] + (["--resume"] if resume else [])
        self._proc = CellProcess._ctx.Process(target=_forked_cell, args=(argv, str(log)), name=run_dir.name)
        self._proc.start()
        self.pid: int = self._proc.pid

    def poll(self) -> int | None:
        return self._proc.exitcode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired(f"cell process {self.pid}", timeout or 0.0)
        return self._proc.exitcode

    def signal(self, sig: int) -> None:
        """sig to the cell's session, and to the process itself in case it has not made its session yet."""
        killpg(self.pid, sig)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(self.pid, sig)


def _forked_cell(argv: list[str], log: str) -> None:
    """The fork server's child of one cell: its session, its log as stdout and stderr, then the cell."""
    os.setsid()
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.close(null)
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115 (the process's own stdout until it ends)
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    os.environ["PYTHONUNBUFFERED"] = "1"  # the processes a launched cell starts write their lines as they go
    sys.exit(_cell_main(argv))


@dataclass
class Running:
    cell: Cell
    proc: CellProcess
    started: float
    resumed: bool


@dataclass
class RunnerOptions:
    out: Path
    workers: int | None = None
    """Cores' worth of cells at once (default: the CPU count); a launched cell counts N + 1."""
    fail_fast: bool = False
    progress: bool = True
    log: typing.Callable[[str], None] = field(default=lambda s: print(s, flush=True))
    on_cell_done: typing.Callable[[], None] | None = None
    """Called after each finished cell while others remain (the command refreshes the report with it)."""


class StudyInterrupted(KeyboardInterrupt):
    pass


class Runner:
    def __init__(self, study: Study, opts: RunnerOptions, study_path: str = "study"):
        self.study, self.opts, self.study_path = study, opts, study_path
        self.dir = StudyDir(Path(opts.out))
        self.cells = cells_of(study, self.dir.root)
        self.budget = opts.workers or len(os.sched_getaffinity(0)) or 1
        self.state: dict[str, dict] = {}
        self.running: dict[str, Running] = {}

    # -- state.json
    def _load_state(self) -> None:
        try:
            old = json.loads(self.dir.state.read_text()).get("cells", {})
        except (OSError, ValueError, AttributeError):
            old = {}
        for c in self.cells:
            st = dict(old.get(c.name, {}))
            st.update({"condition": c.condition, "seed": c.seed, "engine": c.engine,
                       "run_dir": str(self.dir.run_dir(c.name)), "log": str(self.dir.log(c.name))})
            status = cell_status(self.dir, c)
            if status == "done":
                st["state"] = "done"
            elif st.get("state") not in ("failed", "interrupted"):
                st["state"] = "pending"
            self.state[c.name] = st

    def _save_state(self) -> None:
        atomic_write_json(self.dir.state, {"name": self.study.name, "baseline": self.study.baseline,
                                           "workers": self.budget, "updated": time.time(), "cells": self.state})

    # -- cells
    def _start(self, cell: Cell) -> None:
        d = self.dir
        status = cell_status(d, cell)
        run_dir = d.run_dir(cell.name)
        if status == "restart":  # started, but nothing to continue from: keep it aside, start again
            make_folder(d.attempts, "folder")
            k = 1
            while (d.attempts / f"{cell.name}-{k}").exists():
                k += 1
            shutil.move(str(run_dir), str(d.attempts / f"{cell.name}-{k}"))
        make_folder(d.spec(cell.name).parent)
        make_folder(d.log(cell.name).parent)
        atomic_write_json(d.spec(cell.name), cell.spec())
        proc = CellProcess(d.spec(cell.name), run_dir, status == "resume", d.log(cell.name))
        self.running[cell.name] = Running(cell, proc, time.perf_counter(), status == "resume")
        self.state[cell.name].update({"state": "running", "pid": proc.pid, "started": time.time(),
                                      "resumed": status == "resume"})
        self.state[cell.name].pop("log_tail", None)
        self._save_state()

    def _finish(self, r: Running, rc: int) -> str:
        del self.running[r.cell.name]
        st = self.state[r.cell.name]
        wall = time.perf_counter() - r.started
        st.update({"finished": time.time(), "wall_s": wall, "rc": rc})
        st.pop("pid", None)
        summary = RunDir(self.dir.run_dir(r.cell.name)).summary
        if rc == 0 and summary.exists():
            st["state"] = "done"
            s = json.loads(summary.read_text())
            j = s.get("final_J") or []
            mean = sum(j) / len(j) if j else float("nan")
            line = (f"{r.cell.name} done in {wall:.1f} s{' (resumed)' if r.resumed else ''}: J = "
                    + ", ".join(f"{x:.4f}" for x in j) + f" (mean {mean:.4f})")
        else:
            st["state"] = "failed"
            st["log_tail"] = last_lines(self.dir.log(r.cell.name), LOG_TAIL_LINES)
            how = f"exit status {rc}" if rc >= 0 else f"killed by signal {-rc}"
            line = f"{r.cell.name} FAILED ({how}) after {wall:.1f} s; log {self.dir.log(r.cell.name)}"
        self._save_state()
        return line

    def stop_all(self, why: str = "interrupted") -> None:
        """End every running cell: SIGTERM to each (a launched cell ends its own processes), then SIGKILL."""
        for r in self.running.values():
            r.proc.signal(signal.SIGTERM)
        deadline = time.monotonic() + TERM_GRACE_S
        for r in self.running.values():
            try:
                r.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for r in list(self.running.values()):
            r.proc.signal(signal.SIGKILL)
            try:
                r.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
            self.state[r.cell.name].update({"state": why, "finished": time.time()})
            self.state[r.cell.name].pop("pid", None)
        self.running.clear()
        self._save_state()

    def _cost(self, cell: Cell) -> int:
        return min(cell.cost, self.budget)

    def run(self) -> dict:
        """Run every cell not done; returns {state: count}. Raises KeyboardInterrupt after ending every cell."""
        d = self.dir
        make_folder(d.root, "study folder")
        with study_lock(d):
            return self._run()

    def _run(self) -> dict:
        d = self.dir
        check_specs(d, self.cells, self.study_path)
        if self.study.source:  # a study built in code (a benchmark) has no file to copy
            atomic_write(d.study_toml, self.study.source.encode())
        self._load_state()
        todo = [c for c in self.cells if self.state[c.name]["state"] != "done"]
        skipped = len(self.cells) - len(todo)
        self._save_state()
        log = self.opts.log
        log(f"study {self.study.name}: {len(self.cells)} cells ({len(self.study.conditions)} conditions x "
            f"{len(self.study.seeds)} seeds), {skipped} done already, {len(todo)} to run; {self.budget} cores' "
            f"worth at once (a launched cell counts N + 1)")
        bar = None
        total_it = sum(c.config.params.iterations for c in todo)
        if self.opts.progress and todo:
            from tqdm import tqdm

            bar = tqdm(total=total_it, desc=f"study {self.study.name}", unit="it", file=sys.stderr,
                       dynamic_ncols=True)
            log = bar.write
        finished_it = 0
        done = failed = 0
        queue = list(todo)
        previous = None
        if threading_main():
            previous = signal.signal(signal.SIGTERM, _sigterm)
        try:
            while queue or self.running:
                used = sum(self._cost(r.cell) for r in self.running.values())
                while queue and (not self.running or used + self._cost(queue[0]) <= self.budget):
                    cell = queue.pop(0)
                    self._start(cell)
                    used += self._cost(cell)
                for r in list(self.running.values()):
                    rc = r.proc.poll()
                    if rc is None:
                        continue
                    line = self._finish(r, rc)
                    ok = self.state[r.cell.name]["state"] == "done"
                    done += ok
                    failed += not ok
                    finished_it += r.cell.config.params.iterations
                    n_fin = skipped + done + failed
                    log(f"[{n_fin}/{len(self.cells)}] {line}")
                    if self.opts.on_cell_done is not None and (queue or self.running):
                        self.opts.on_cell_done()
                    if not ok:
                        tail = self.state[r.cell.name].get("log_tail")
                        if tail:
                            log(tail)
                        if self.opts.fail_fast:
                            self.stop_all("interrupted")
                            for c in queue:
                                self.state[c.name]["state"] = "pending"
                            queue = []
                            break
                if bar is not None:
                    live = sum(min(RunDir(d.run_dir(r.cell.name)).progress(), r.cell.config.params.iterations)
                               for r in self.running.values())
                    n_now = min(total_it, finished_it + live)
                    post = f"cells done {skipped + done}/{len(self.cells)}" + (f", {failed} failed" if failed else "")
                    if n_now != bar.n or post != bar.postfix:
                        bar.n = n_now
                        bar.set_postfix_str(post)  # refreshes; tqdm's own estimate of the time left
                time.sleep(POLL_S)
        except BaseException:  # Ctrl-C, SIGTERM, or the runner's own failure: no cell outlives it
            self.stop_all("interrupted")
            raise
        finally:
            if bar is not None:
                bar.close()
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        counts = {s: 0 for s in STATES}
        for st in self.state.values():
            counts[st["state"]] += 1
        return counts


@contextlib.contextmanager
def study_lock(d: StudyDir):
    """One runner per study folder: a second `momarl study` on it is refused (two would start the same cells)."""
    path = d.root / ".lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise UserError(f"{d.root} is being run by another momarl study (pid {other or '?'}); wait for it or "
                            "end it first") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _sigterm(signum, _frame):
    raise KeyboardInterrupt


# ----------------------------------------------------------------------------------------------- one cell
def run_cell(spec_path: Path, run_dir: Path, resume: bool) -> int:
    """The child process of one cell: `momarl train` or `momarl launch` of the spec (or --resume of run_dir)."""
    from .run import final_j_lines, train

    spec = json.loads(Path(spec_path).read_text())
    cfg = RunConfig.model_validate(spec["config"])
    episodes = int(spec["eval_episodes"])
    if spec["engine"] == "train":
        summary = train(None if resume else cfg, eval_episodes=episodes, resume=run_dir if resume else None)
    else:
        from . import launch as launcher
        from .procs import LaunchError

        lo = spec["launch"]
        deadlines = Deadlines(**{k: v for k, v in lo.items() if k in Deadlines.model_fields})
        opts = launcher.LaunchOptions(run=cfg, eval_episodes=episodes, auth=not lo.get("insecure", False),
                                      tls=bool(lo.get("tls", False)), host=lo.get("host", "127.0.0.1"),
                                      deadlines=deadlines, restarts=int(lo.get("restarts", 0)),
                                      resume=run_dir if resume else None)
        signal.signal(signal.SIGTERM, _sigterm)  # unwinds through launch()'s `finally`: every process ends
        try:
            summary = launcher.launch(opts)
        except LaunchError as e:
            print(f"momarl launch: error: {e}", flush=True)
            return 1
    print("\n".join(final_j_lines(summary, cfg.params)), flush=True)
    return 0


# ----------------------------------------------------------------------------------------------- command line
def add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", type=Path, help="the study file (TOML; see studies/ for examples)")
    p.add_argument("--out", type=Path, required=True, help="the study folder (runs/, logs/, study.json, ...)")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="cores' worth of cells at once (default: the CPU count); a launched cell counts its N + 1 "
                        "processes")
    p.add_argument("--fail-fast", action="store_true", help="stop every cell when one fails")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--report-only", action="store_true", help="write the report of the cells done, run nothing")


def _cell_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="momarl study --cell")
    p.add_argument("--cell", type=Path, required=True)
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--resume", action="store_true")
    a = p.parse_args(argv)
    try:
        return run_cell(a.cell, a.run_dir, a.resume)
    except UserError as e:
        print(f"momarl study cell: error: {e}", flush=True)
        return 2
    except KeyboardInterrupt:
        print("momarl study cell: interrupted", flush=True)
        return 130


if __name__ == "__main__":
    sys.exit(_cell_main(sys.argv[1:]))
