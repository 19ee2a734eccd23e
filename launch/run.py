"""A training run: the run directory and the training loop around an engine.

Run directory (named by what was run and its seed, see RunConfig.resolved_run_name):
  config.json     the resolved RunConfig
  metrics.jsonl   one IterationRecord per line, appended and flushed as training goes
  policy.npz      theta (N, 18, 4) float64 + metadata (and theta_t_hat, the uniform iterate)
  summary.json    final J^m (Monte Carlo, with standard errors), wall time, iterations
  faults.jsonl    (with faults) per iteration, per directed link: messages dropped / partitioned / late /
                  duplicated by the fault model; and events, e.g. {"t", "event": "fault_override", "version",
                  "faults"} when `momarl fault RUN_DIR ...` changed the faults (applied before iteration t)
"""

from __future__ import annotations

import io
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime import wire
from momarl.agent_node.runtime.checkpoint_format import unpack_checkpoint, version_stamp
from momarl.agent_node.runtime.config import RunConfig, UserError, make_folder
from momarl.agent_node.runtime.faults import LINK_KINDS, OverrideWatcher
from momarl.agent_node.runtime.rundir import JsonlWriter, RunDir, atomic_write, atomic_write_json
from momarl.env_server.factory import build_env
from momarl.env_server.rollout import monte_carlo_returns

from .engine import CentralizedEngine, DistributedEngine, IterationRecord
from .resume import check_train as check_train_resume
from .resume import trim_outputs
from .tblog import RunLogs

POLICY_FORMAT_VERSION = 1


def save_policy(path: Path, theta: np.ndarray, cfg: RunConfig, theta_t_hat: np.ndarray | None = None,
                t_hat: int | None = None) -> np.ndarray:
    """policy.npz: `theta` is the run's policy, per params.output_iterate: the last iterate (default), or Algorithm 3's
    output theta_T-hat (then the last iterate is kept as `theta_last`). Returns the policy that was saved as theta,
    the one the final evaluation scores."""
    uniform = cfg.params.output_iterate == "uniform"
    if uniform and theta_t_hat is None:
        raise ValueError("output_iterate = uniform but the run kept no uniform iterate")
    meta = {
        "format_version": POLICY_FORMAT_VERSION,
        "algorithm": cfg.algorithm,
        "seed": cfg.seed,
        "n_agents": cfg.env.n_agents,
        "graph": cfg.env.graph,
        "kappa": cfg.params.kappa,
        "iterations": cfg.params.iterations,
        "config_json": cfg.model_dump_json(),
        "output_iterate": cfg.params.output_iterate,
    }
    policy = np.asarray(theta_t_hat if uniform else theta, dtype=np.float64)
    arrays = {"theta": policy, "gamma": np.asarray(cfg.env.gamma, dtype=np.float64)}
    if uniform:
        arrays["theta_last"] = np.asarray(theta, dtype=np.float64)
    if theta_t_hat is not None:
        arrays["theta_t_hat"] = np.asarray(theta_t_hat, dtype=np.float64)
        arrays["t_hat"] = np.asarray(t_hat)
    buf = io.BytesIO()
    np.savez(buf, **arrays, **{k: np.asarray(v) for k, v in meta.items()})
    atomic_write(path, buf.getvalue())
    return policy


class MetricsWriter(JsonlWriter):
    """The metrics.jsonl of a run (train, launch, finalize): one IterationRecord per line, append-only whole lines,
    fsynced. Every writer of a run's metrics goes through this class. Each line also goes to the TensorBoard event
    file and progress.csv in the same folder (launch.tblog.RunLogs)."""

    def __init__(self, path: Path, fsync: bool = True):
        super().__init__(path, fsync)
        self.logs = RunLogs(self.path.parent)

    def write(self, rec: dict) -> None:
        super().write(rec)
        self.logs.write(rec)

    def close(self) -> None:
        super().close()
        self.logs.close()


def make_engine(cfg: RunConfig, env):
    if cfg.algorithm == "distributed":
        return DistributedEngine(env, cfg.params, cfg.seed, cfg.faults)
    if cfg.faults.active:
        raise UserError("faults apply to the distributed algorithm's links; the centralized baseline has none")
    return CentralizedEngine(env, cfg.params, cfg.seed)


def prepare_run_dir(cfg: RunConfig, engine: tuple[str, ...] = ()) -> Path:
    """Create the run directory (the default name with engine's words, RunConfig.resolved_run_name) and write
    config.json; one that already holds a run is refused, never overwritten."""
    files = RunDir(cfg.run_dir(engine))
    if files.metrics.exists():
        raise UserError(f"run directory {files.root} already holds a run; pass another --out or --run-name")
    make_folder(files.root, "run directory")
    try:
        atomic_write_json(files.config, json.loads(cfg.model_dump_json()))
    except OSError as e:  # a user's --out: one line, not a traceback
        raise UserError(f"cannot write {files.config}: {e.strerror or e}") from None
    return files.root


def final_evaluation(env, theta: np.ndarray, episodes: int, seed: int) -> dict:
    res = monte_carlo_returns(env, theta, episodes=episodes, horizon=None, seed=seed)
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.items() if k != "returns"}


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, int | float) else str(x)


def describe_faults(f) -> str:
    """A FaultConfig in a few words ("none" without faults)."""
    if not f.active:
        return "none"
    parts = []
    link = f.links
    every = [f"{k.label} {_num(getattr(link, k.field))}{' ms' if k.unit == 'ms' else ''}" if getattr(link, k.field)
             else "" for k in LINK_KINDS]
    if any(every):
        parts.append(", ".join(x for x in every if x) + " on every link")
    for what, items in (("per-link override", f.per_link), ("partition", f.partitions), ("crash", f.crashes)):
        if items:
            parts.append(f"{len(items)} {what}{'s' if len(items) != 1 else ''}")
    return "; ".join(parts) + f" (fault seed {f.seed}, round timeout {_num(f.round_timeout_ms)} ms)"


def describe_config(cfg: RunConfig, round_schedule: str | None = None) -> list[str]:
    """The resolved config in four lines for the start of a run (the whole of it goes to config.json)."""
    e, p = cfg.env, cfg.params
    head = (f"config: {cfg.algorithm}, N = {e.n_agents} agents on a {e.graph} graph, kappa = {p.kappa}, "
            f"T = {p.iterations} iteration{'s' if p.iterations != 1 else ''}, seed {cfg.seed}")
    per_it = (f"  per iteration: H = {p.horizon} steps, {p.actor_episodes} actor + {p.critic_episodes} critic "
              f"episodes; eta_theta = {_num(p.eta_theta)}")
    if cfg.algorithm == "distributed":
        per_it += f", max_policy_kl = {_num(p.max_policy_kl)}"
        cons = (f"  consensus: {p.consensus} ({p.consensus_protocol}, L = {p.consensus_rounds} rounds, "
                f"K_lambda = {p.k_lambda})")
    else:
        cons = "  consensus: none (the centralized baseline)"
    net = f"rounds: {round_schedule}; " if round_schedule is not None else ""
    return [head, per_it, cons, f"  {net}faults: {describe_faults(cfg.faults)}"]


def final_j_lines(summary: dict, params) -> list[str]:
    """The final-J lines of train, launch and finalize: the numbers, and what they measure next to the per-iteration
    estimate of the progress bar (a different quantity: short runs often show the two apart)."""
    parts = [f"J{m + 1} = {a:.4f} +/- {b:.4f}"
             for m, (a, b) in enumerate(zip(summary["final_J"], summary["final_J_se"], strict=True))]
    ev = summary.get("final_eval") or {}
    if ev.get("all_absorbed", True):
        run = f"run until every agent is absorbed ({ev['steps']} steps)" if "steps" in ev else "run to absorption"
    else:
        run = f"cut at {ev['steps']} steps (truncation bias <= {max(ev['truncation_bias_bound']):.1e})"
    return ["final J: " + ", ".join(parts),
            f"  = Monte Carlo of the final policy: {ev.get('episodes', '?')} episodes, {run};",
            f"  the progress bar's J: one iteration's {params.actor_episodes} actor episodes under theta_t, cut at "
            f"horizon H = {params.horizon}"]


TRAIN_CHECKPOINT_FORMAT = 1


def write_train_checkpoint(path: Path, t: int, engine, record: dict, fault_line: dict | None,
                           override_version: int) -> None:
    """checkpoint.msgpack after iteration t: the engine's state and the output lines of t (a kill before they are
    written loses nothing)."""
    atomic_write(path, wire.pack({"format": TRAIN_CHECKPOINT_FORMAT, "version": version_stamp(), "t": t,
                                  "engine": engine.checkpoint(), "record": json.dumps(record),
                                  "fault_line": None if fault_line is None else json.dumps(fault_line),
                                  "override_version": override_version}))


def load_train_checkpoint(path: Path) -> dict:
    """Raises FileNotFoundError, or ValueError for a file that is no checkpoint of this version."""
    return unpack_checkpoint(Path(path).read_bytes(), Path(path).name, "train", TRAIN_CHECKPOINT_FORMAT, "engine")


def train(cfg: RunConfig | None, on_iteration: Callable[[IterationRecord], None] | None = None,
          eval_episodes: int = 500, log=print, resume: Path | None = None) -> dict:
    """Train per cfg; writes the run directory and returns the summary dict. resume: continue that run directory
    from its checkpoint.msgpack instead (its own config; cfg is ignored) to the same theta as an uninterrupted run;
    a complete, foreign or corrupt directory raises UserError and is left unchanged (launch.resume)."""
    ck = None
    if resume is not None:
        cfg, ck, through = check_train_resume(Path(resume), load_train_checkpoint)
    env = build_env(cfg.env)
    run_dir = prepare_run_dir(cfg) if ck is None else Path(resume)
    files = RunDir(run_dir)
    first_t = 1
    if ck is not None:
        first_t = int(ck["t"]) + 1
        trim_outputs(run_dir, through)
        log(f"resuming {run_dir} from its checkpoint after iteration {first_t - 1}")
    log(f"run directory: {run_dir} (config.json there: the whole config)")
    for line in describe_config(cfg):
        log(line)
    engine = make_engine(cfg, env)
    writer = MetricsWriter(files.metrics)
    fault_log = JsonlWriter(files.faults) if cfg.faults.active or files.faults.exists() else None
    overrides = OverrideWatcher(files.faults_override)
    checkpoints = isinstance(engine, DistributedEngine)  # the centralized baseline has none
    if ck is not None:
        engine.restore(ck["engine"])
        overrides.version = int(ck["override_version"])
        if through < first_t - 1:  # killed between the checkpoint and its lines
            if ck["fault_line"] is not None:
                fault_log = fault_log or JsonlWriter(files.faults)
                fault_log.write(json.loads(ck["fault_line"]))
            writer.write(json.loads(ck["record"]))
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.params.iterations, initial=first_t - 1, desc=cfg.algorithm, unit="it", file=sys.stderr,
                   dynamic_ncols=True)
    start = time.perf_counter()
    try:
        for t in range(first_t, cfg.params.iterations + 1):
            ov = overrides.poll(t)  # `momarl fault RUN_DIR ...`: new faults from this iteration on
            if ov is not None and hasattr(engine, "set_faults"):
                engine.set_faults(ov.faults)
                fault_log = fault_log or JsonlWriter(files.faults)
                fault_log.write({"t": t, "event": "fault_override", "version": ov.version,
                                 "faults": json.loads(ov.faults.model_dump_json())})
                log(f"iteration {t}: fault override version {ov.version} applied")
            rec = engine.run_iteration(t)
            tally = getattr(engine, "last_fault_tally", None)
            fault_line = None if tally is None else {"t": t, **tally.to_json()}
            if checkpoints:  # `momarl train --resume` continues from here, bit for bit
                write_train_checkpoint(files.train_checkpoint, t, engine, rec.to_json(), fault_line, overrides.version)
            if fault_log is not None and fault_line is not None:
                fault_log.write(fault_line)
            writer.write(rec.to_json())
            if on_iteration:
                on_iteration(rec)
            if bar is not None:
                bar.set_postfix_str("J=" + ",".join(f"{j:.3f}" for j in rec.j_mean) + f" |g|={rec.g_norm:.3g}")
                bar.update(1)
    finally:
        writer.close()
        if fault_log is not None:
            fault_log.close()
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - start
    theta = engine.theta()
    t_hat_theta = engine.theta_at_t_hat()
    t_hat = engine.agents[0].t_hat if t_hat_theta is not None else None
    return write_results(files, cfg, env, theta, t_hat_theta, t_hat, eval_episodes, wall)


def write_results(files: RunDir, cfg: RunConfig, env, theta: np.ndarray, theta_t_hat: np.ndarray | None,
                  t_hat: int | None, eval_episodes: int, wall_time_s: float, extra: dict | None = None) -> dict:
    """The end of every run (train, launch, finalize): policy.npz, the Monte Carlo evaluation of its policy and
    summary.json (the keys of every run, then extra: a multi-process run's startup and network totals). Returns
    the summary."""
    policy = save_policy(files.policy, theta, cfg, theta_t_hat, t_hat)
    evaluation = final_evaluation(env, policy, eval_episodes, cfg.seed + 1_000_003)
    summary = {
        "algorithm": cfg.algorithm,
        "seed": cfg.seed,
        "iterations": cfg.params.iterations,
        "wall_time_s": wall_time_s,
        "wall_time_per_iteration_s": wall_time_s / cfg.params.iterations,
        "final_J": evaluation.get("mean"),
        "final_J_se": evaluation.get("stderr"),
        "final_eval": evaluation,
        "final_policy": cfg.params.output_iterate,  # which iterate final_J scores (policy.npz theta)
        "run_dir": str(files.root),
        **(extra or {}),
    }
    atomic_write_json(files.summary, summary)
    return summary
