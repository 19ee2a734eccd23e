"""`--resume RUN_DIR`: continue a run whose processes were all killed, from their checkpoints (docs/PROTOCOL.md,
"Crash and restart"), to the theta of an uninterrupted run.

Before anything is started or written, the run directory is checked; a complete run, one written by another
version and a corrupt one each get a one-line UserError (exit 2) and are left unchanged:

  launch:  run_config.json readable; no summary.json; env_checkpoint.msgpack (the env server's, naming the
           iteration r it redoes) and every agent's agents/ckpt_<i>.msgpack readable, of this version and run, each
           holding the state after r - 1 (as its newest or its previous state); env_metrics.jsonl holds 1..r - 1
           (or 1..r - 2, the checkpoint has r - 1); metrics.jsonl holds 1..L with L <= r - 1.
  train:   config.json and checkpoint.msgpack (launch.engine.DistributedEngine.checkpoint after iteration c, with
           the metrics line of c) readable and of this version; metrics.jsonl holds 1..c or 1..c - 1.

Then the files the launcher (or train) writes are cut to the iterations they completed (`trim_outputs`):
metrics.jsonl, net_metrics.jsonl and faults.jsonl to the lines of t <= L (L: the last iteration both
metrics.jsonl and net_metrics.jsonl hold; a torn last line dropped), progress.csv
and the TensorBoard event files rebuilt from metrics.jsonl, so that after the resume every iteration appears
exactly once in each.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from momarl.agent_node.checkpoint import load_checkpoint
from momarl.agent_node.runtime.checkpoint_format import version_stamp
from momarl.agent_node.runtime.config import UserError, load_config
from momarl.agent_node.runtime.runconfig import RunFile, read_run_config
from momarl.agent_node.runtime.rundir import JsonlError, RunDir, atomic_write, read_jsonl
from momarl.env_server.checkpoint import load_env_checkpoint

from .tblog import RunLogs

SUPERVISOR_EVENTS = ("crash", "restart")  # faults.jsonl events the launcher writes itself (kept on a resume)


@dataclass
class LaunchResume:
    run_file: RunFile
    redo_from: int  # the iteration the env server redoes (every agent restores the state after it - 1)
    metrics_through: int  # metrics.jsonl holds 1..metrics_through


def _fail(run_dir: Path, why: str):
    raise UserError(f"cannot resume {run_dir}: {why}")


def _lines(run_dir: Path, path: Path) -> list[dict]:
    try:
        return read_jsonl(path)
    except JsonlError as e:
        _fail(run_dir, f"{path.name} is corrupt (line {e.lineno} is not a JSON object)")
    except OSError as e:
        _fail(run_dir, f"{path.name} is corrupt ({type(e).__name__})")


def _ts(run_dir: Path, path: Path) -> list[int]:
    out = []
    for r in _lines(run_dir, path):
        if not isinstance(r, dict) or not isinstance(r.get("t"), int):
            _fail(run_dir, f"{path.name} is corrupt (a line without an iteration)")
        out.append(r["t"])
    return out


def _common(run_dir: Path) -> RunDir:
    files = RunDir(run_dir)
    if not files.root.is_dir():
        raise UserError(f"cannot resume {run_dir}: no such directory")
    if files.summary.exists():
        _fail(run_dir, f"the run is complete ({files.summary.name} exists); nothing to resume")
    return files


def _metrics_through(run_dir: Path, files: RunDir, limit: int) -> int:
    ts = _ts(run_dir, files.metrics)
    if ts != list(range(1, len(ts) + 1)) or len(ts) > limit:
        _fail(run_dir, f"{files.metrics.name} holds iterations {_span(ts)}, not 1..L with L <= {limit}")
    return len(ts)


def _span(ts: list[int]) -> str:
    return "none" if not ts else f"{ts[0]}..{ts[-1]} ({len(ts)} lines)"


def check_launch(run_dir: Path) -> LaunchResume:
    files = _common(run_dir)
    if not files.run_config.exists():
        _fail(run_dir, f"no {files.run_config.name} (not a `momarl launch` run directory)")
    try:
        run_file = read_run_config(files.run_config)
    except UserError as e:
        _fail(run_dir, f"{e} (corrupt, or written by another version)")
    cfg, net, _ = run_file
    try:
        env_ck = load_env_checkpoint(files.env_checkpoint, net.run_id)
    except (ValueError, OSError) as e:
        _fail(run_dir, str(e))
    if env_ck is None:
        _fail(run_dir, f"no {files.env_checkpoint.name} (the env server never started)")
    r = int(env_ck["next_t"])
    if not 1 <= r <= cfg.params.iterations + 1:
        _fail(run_dir, f"{files.env_checkpoint.name} names iteration {r}, outside 1..{cfg.params.iterations + 1}")
    for i in range(cfg.env.n_agents):
        path = files.agent_checkpoint(i)
        try:
            ck = load_checkpoint(path, net.run_id, i)
        except Exception as e:  # noqa: BLE001 - msgpack raises several types for garbage
            _fail(run_dir, f"{path.name}: {e if isinstance(e, ValueError) else type(e).__name__}")
        if ck is None:
            _fail(run_dir, f"no {path.name} (agent {i} never started)")
        if ck.get("version") != version_stamp():
            _fail(run_dir, f"{path.name} was written by {ck.get('version') or 'an older version'}, this is "
                           f"{version_stamp()}")
        held = [int(x["t"]) for x in (ck, ck.get("prev")) if x is not None]
        if r - 1 not in held:
            _fail(run_dir, f"{path.name} holds the states after iterations {held}, not after {r - 1} (the env "
                           "server's checkpoint)")
        reported = [t for t in _ts(run_dir, files.agent_report(i)) if t >= r]
        if reported:
            _fail(run_dir, f"{files.agent_report(i).name} reports iteration {reported[0]} >= {r}")
    env_ts = _ts(run_dir, files.env_metrics)
    if env_ts not in (list(range(1, r)), list(range(1, r - 1))):
        _fail(run_dir, f"{files.env_metrics.name} holds iterations {_span(env_ts)}, not 1..{r - 1}")
    through = _metrics_through(run_dir, files, r - 1)
    net_ts = _ts(run_dir, files.net_metrics)  # written right after metrics.jsonl: may lack its last line
    net_through = next((k for k, t in enumerate(net_ts) if t != k + 1), len(net_ts))
    return LaunchResume(run_file, r, min(through, net_through))


def check_train(run_dir: Path, load_engine_checkpoint):
    """-> (the run's RunConfig, the engine checkpoint, metrics lines present). load_engine_checkpoint(path) returns
    the checkpoint dict or raises ValueError."""
    files = _common(run_dir)
    try:
        raw = json.loads(files.config.read_text())
    except FileNotFoundError:
        _fail(run_dir, f"no {files.config.name} (not a run directory)")
    except (ValueError, OSError) as e:
        _fail(run_dir, f"{files.config.name} is corrupt ({type(e).__name__})")
    try:
        cfg = load_config(None, raw)
    except UserError as e:
        _fail(run_dir, f"{files.config.name}: {e} (corrupt, or written by another version)")
    if cfg.algorithm != "distributed":
        _fail(run_dir, "only algorithm = distributed has checkpoints")
    try:
        ck = load_engine_checkpoint(files.train_checkpoint)
    except FileNotFoundError:
        _fail(run_dir, f"no {files.train_checkpoint.name}")
    except ValueError as e:
        _fail(run_dir, str(e))
    c = int(ck["t"])
    if not 0 <= c <= cfg.params.iterations:
        _fail(run_dir, f"{files.train_checkpoint.name} names iteration {c}, outside 0..{cfg.params.iterations}")
    return cfg, ck, _metrics_through(run_dir, files, c)


def _rewrite_jsonl(path: Path, lines: list[dict]) -> None:
    if not path.exists() and not lines:
        return
    atomic_write(path, "".join(json.dumps(x) + "\n" for x in lines).encode())


def trim_outputs(run_dir: Path, through: int) -> None:
    """metrics.jsonl, net_metrics.jsonl and faults.jsonl: the lines of iterations <= through, once each (and the
    launcher's own crash/restart events); progress.csv and TensorBoard events rebuilt from metrics.jsonl."""
    files = RunDir(run_dir)
    metrics = [r for r in read_jsonl(files.metrics) if r["t"] <= through]
    _rewrite_jsonl(files.metrics, metrics)
    seen: set[int] = set()
    net = []
    for r in read_jsonl(files.net_metrics):
        if r["t"] <= through and r["t"] not in seen:
            seen.add(r["t"])
            net.append(r)
    _rewrite_jsonl(files.net_metrics, net)
    _rewrite_jsonl(files.faults, [r for r in read_jsonl(files.faults)
                                  if r["t"] <= through or r.get("event") in SUPERVISOR_EVENTS])
    files.progress_csv.unlink(missing_ok=True)
    for p in files.tensorboard_events():
        os.unlink(p)
    logs = RunLogs(files.root)
    for rec in metrics:
        logs.write(rec)
    logs.close()
