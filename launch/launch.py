"""`momarl launch`: the multi-process run over Zenoh on this machine.

Same options and the same run directory as `momarl train` (config.json, metrics.jsonl, policy.npz,
summary.json), plus:
  run_config.json         the RunConfig + the `network` section every process reads
  logs/<process>.log      stdout and stderr of env_server and agent_<i>
  env_metrics.jsonl       written by the env server (J estimates, its network counters)
  agents/                 written by the agents (per-iteration reports, theta_<i>.npy)
  net_metrics.jsonl       per iteration: messages, rejected/stale/missing counts, env round trips
  ready.json              written by the env server once every agent is ready (the start barrier)
  pids.json               process name -> pid (each is also its process group id)

It spawns the env server and N agent processes (subprocess, each in its own process group; the
launcher never opens a Zenoh session), waits for the readiness handshake, shows progress from
env_metrics.jsonl, merges the env's and agents' lines into metrics.jsonl (the keys of
launch.record.IterationRecord) and, on completion, Ctrl-C or the failure of any process, ends
them all (SIGTERM, then SIGKILL, to each process group).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime.config import RunConfig, UserError
from momarl.agent_node.runtime.netmodels import INSECURE_WARNING, Deadlines, NetworkConfig
from momarl.agent_node.runtime.runconfig import default_network, read_run_config, write_run_config
from momarl.agent_node.runtime.rundir import JsonlWriter, RunDir, atomic_write_json
from momarl.env_server.factory import build_env, env_spec_of

from .dashboard import DashboardConfig, DashboardError, DashboardServer, start_in_thread
from .flags import (
    add_deadline_flags,
    add_train_flags,
    check_eval_episodes,
    deadlines_from_args,
    load_run_config,
    resume_conflicts,
)
from .procs import Child, LaunchError, ProcessGroup
from .record import MetricsMerger, network_totals
from .resume import check_launch as check_launch_resume
from .resume import trim_outputs
from .run import MetricsWriter, describe_config, final_j_lines, prepare_run_dir, write_results
from .supervise import Supervisor, write_fault_history

POLL_S = 0.02


@dataclass
class LaunchOptions:
    run: RunConfig
    eval_episodes: int = 500
    auth: bool = True  # usrpwd: a process accepts links from its graph neighbours only (False: anyone, --insecure)
    tls: bool = False  # mutual TLS + access control, certificates in <run_dir>/tls (--tls)
    host: str = "127.0.0.1"
    deadlines: Deadlines = field(default_factory=Deadlines)
    run_id: str | None = None
    express: bool = True
    python: str = sys.executable
    restarts: int = 0  # restarts of a crashed process (agent or env server) before the run fails (launch.supervise)
    resume: Path | None = None  # continue this run directory from its checkpoints (launch.resume)
    dashboard: DashboardServer | None = None  # --dashboard: serves this run's live page (launch.dashboard)


def engine_tags(deadlines: Deadlines) -> tuple[str, ...]:
    """The words of a launched run's default name: launch, and the round schedule when it is not the default."""
    default = Deadlines.model_fields["round_schedule"].default
    return ("launch",) if deadlines.round_schedule == default else ("launch", deadlines.round_schedule)


def children_for(run_dir: Path, n: int, python: str) -> list[Child]:
    files = RunDir(run_dir)
    rc = str(files.run_config)
    out = [Child("env_server", [python, "-m", "momarl.env_server.process", "--run-config", rc],
                 files.process_log("env_server"))]
    out += [Child(f"agent_{i}", [python, "-m", "momarl.agent_node", "--run-config", rc, "--agent", str(i)],
                  files.process_log(f"agent_{i}")) for i in range(n)]
    return out


@dataclass
class _PreparedRun:
    """A run directory ready for its processes: a new one with its run config, or a resumed one trimmed to its
    last iteration that every process reported."""
    cfg: RunConfig
    dir: Path
    files: RunDir
    net: NetworkConfig
    through: int
    """The iterations metrics.jsonl holds already (0 for a new run)."""
    resumed: bool


class _LiveOutputs:
    """What the launcher writes while the run goes: metrics.jsonl and net_metrics.jsonl (the merged iterations),
    and the progress bar (cfg.progress)."""

    def __init__(self, files: RunDir, cfg: RunConfig, through: int):
        self.metrics = MetricsWriter(files.metrics)
        self.net = JsonlWriter(files.net_metrics)
        self.bar = None
        if cfg.progress:
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.params.iterations, initial=through, desc="launch", unit="it", file=sys.stderr,
                            dynamic_ncols=True)

    def write(self, records: list, nets: list[dict], on_iteration=None) -> None:
        for rec, netrec in zip(records, nets, strict=True):
            self.metrics.write(rec.to_json())
            self.net.write(netrec)
            if on_iteration:
                on_iteration(rec)

    def show(self, new_env: list[dict]) -> None:
        if self.bar is not None:
            for e in new_env:
                self.bar.set_postfix_str("J=" + ",".join(f"{j:.3f}" for j in e["j_mean"]))
                self.bar.update(1)

    def close(self) -> None:
        self.metrics.close()
        self.net.close()
        if self.bar is not None:
            self.bar.close()


class _StartBarrier:
    """The wait for ready.json (the env server writes it once every agent is ready): the startup timeout, and
    10 s more for the processes' own start."""

    def __init__(self, files: RunDir, n: int, startup_timeout_s: float, start: float, log):
        self.files, self.n, self.timeout_s, self.start, self.log = files, n, startup_timeout_s, start, log
        self.deadline = time.monotonic() + startup_timeout_s + 10.0
        self.ready_at: float | None = None
        """Seconds from the start to the run's readiness; None until then."""

    def check(self) -> None:
        """Raises LaunchError past the deadline."""
        if self.files.ready.exists():
            self.ready_at = time.perf_counter() - self.start
            self.log(f"all {self.n} agents and the env server ready after {self.ready_at:.2f} s")
        elif time.monotonic() > self.deadline:
            raise LaunchError(f"the run was not ready within {self.timeout_s:.0f} s; see {self.files.logs}")


def launch(opts: LaunchOptions, log=print, on_iteration=None) -> dict:
    """Run per opts; writes the run directory and returns the summary dict. Raises LaunchError."""
    run = _prepare_run(opts, log)
    n = run.cfg.env.n_agents
    group = ProcessGroup(children_for(run.dir, n, opts.python), run.files.pids)
    merger = MetricsMerger(run.dir, n)
    merger.next_t = run.through + 1
    sup = Supervisor(run.dir, run.cfg, group, merger, opts.restarts, log, resumed_through=run.through)
    merger.gone = sup.gone
    out = _LiveOutputs(run.files, run.cfg, run.through)
    start = time.perf_counter()
    barrier = _StartBarrier(run.files, n, opts.deadlines.startup_timeout_s, start, log)
    spawned_epoch = time.time()
    try:
        group.start(append=run.resumed)
        atomic_write_json(run.files.pids, {c.name: c.pid for c in group.children})
        _supervise(sup, merger, out, barrier, opts.deadlines.finish_timeout_s, on_iteration)
    finally:
        group.kill_all()
        sup.close()
        out.close()
    wall = time.perf_counter() - start
    return _finish_launched_run(run, merger, sup, opts.eval_episodes, log, wall_time_s=wall,
                                startup_s=barrier.ready_at, spawned_epoch=spawned_epoch)


def _prepare_run(opts: LaunchOptions, log) -> _PreparedRun:
    """The run directory with its run config (a resumed run: its own, and opts take on its config and deadlines).
    Raises before any process starts."""
    resumed = None
    if opts.resume is not None:  # a UserError (one line, exit 2) leaves the directory as it is
        resumed = check_launch_resume(opts.resume)
        opts.run = resumed.run_file.cfg
        opts.deadlines = resumed.run_file.net.deadlines
    cfg = opts.run
    if cfg.algorithm != "distributed":
        raise LaunchError("momarl launch runs algorithm = distributed only (use `momarl train` for centralized)")
    spec = env_spec_of(build_env(cfg.env))  # also fails early on a bad graph, before any process starts
    run_dir = prepare_run_dir(cfg, engine_tags(opts.deadlines)) if resumed is None else Path(opts.resume)
    if opts.dashboard is not None:
        opts.dashboard.add_run(run_dir)
        log(f"dashboard: {opts.dashboard.url}")
    files = RunDir(run_dir)
    through = 0
    if resumed is None:
        net = default_network(cfg.env.n_agents, run_id=opts.run_id, host=opts.host, auth=opts.auth,
                              deadlines=opts.deadlines, express=opts.express, tls_dir=files.tls if opts.tls else None)
        write_run_config(files.run_config, cfg, net, spec)
    else:
        net, through = resumed.run_file.net, resumed.metrics_through
        trim_outputs(run_dir, through)
        log(f"resuming: metrics.jsonl holds iterations 1..{through}; the env server redoes iteration "
            f"{resumed.redo_from}")
    log(f"run directory: {run_dir} (config.json there: the whole config)")
    for line in describe_config(cfg, opts.deadlines.round_schedule):
        log(line)
    return _PreparedRun(cfg=cfg, dir=run_dir, files=files, net=net, through=through, resumed=resumed is not None)


def _merge_new_iterations(merger: MetricsMerger, sup: Supervisor, out: _LiveOutputs, on_iteration=None) -> list:
    """Writes the iterations that every process has reported since the last call. -> the env server's new lines."""
    new_env, records, nets = merger.poll()
    sup.iterations_done([rec.t for rec in records])
    out.write(records, nets, on_iteration)
    return new_env


def _supervise(sup: Supervisor, merger: MetricsMerger, out: _LiveOutputs, barrier: _StartBarrier,
               finish_timeout_s: float, on_iteration) -> None:
    """Polls until every process is done: failures and restarts, the start barrier, the merged iterations."""
    while True:
        sup.check(barrier.ready_at is not None)  # failures (restart policy), the crash schedule
        sup.check_finish(finish_timeout_s)  # no process outlives the run's end for long
        if barrier.ready_at is None:
            barrier.check()
        out.show(_merge_new_iterations(merger, sup, out, on_iteration))
        if sup.all_done():
            _merge_new_iterations(merger, sup, out)  # what the processes wrote after the last poll
            return
        time.sleep(POLL_S)


def _finish_launched_run(run: _PreparedRun, merger: MetricsMerger, sup: Supervisor, eval_episodes: int, log, *,
                         wall_time_s: float, startup_s: float | None, spawned_epoch: float) -> dict:
    """After every process exited: a complete run (LaunchError if not), lost agents' policy from their
    checkpoints, then policy.npz and summary.json."""
    iterations = run.cfg.params.iterations
    if merger.next_t != iterations + 1:
        raise LaunchError(f"every process exited but only {merger.next_t - 1} of {iterations} "
                          "iterations were reported")
    lost = sup.finish_lost_agents(run.cfg, run.net.run_id)
    if lost:
        log(f"agents {lost} were lost for good; policy.npz holds their last checkpoint's theta")
    return finalize_run(run.dir, eval_episodes, cfg=run.cfg, merge=False, wall_time_s=wall_time_s,
                        startup_s=startup_s, spawned_epoch=spawned_epoch)


def write_placement(run_dir: Path) -> dict | None:
    """A swarm run (`momarl compose --swarm`): placement.json from the records its tasks' entrypoints left in
    .services/tasks/ - every task that started, restarts included, in start order, and the nodes they ran on;
    `restarts` counts the tasks of a service beyond its first. None (nothing written) for another run."""
    files = RunDir(run_dir)
    if not files.task_records.is_dir():
        return None
    tasks = []
    for p in files.task_records.glob("*.json"):
        try:
            tasks.append(json.loads(p.read_text()))
        except (OSError, ValueError):
            continue  # (a record being renamed into place is whole or absent; anything else is not ours)
    tasks.sort(key=lambda r: (r.get("started", ""), r.get("service", "")))
    nodes: dict[str, dict] = {}
    per_service: dict[str, int] = {}
    for r in tasks:
        node = nodes.setdefault(r.get("node_id", ""), {"node": r.get("node", ""), "node_id": r.get("node_id", ""),
                                                       "services": []})
        if r.get("service") not in node["services"]:
            node["services"].append(r.get("service"))
        per_service[r.get("service")] = per_service.get(r.get("service"), 0) + 1
    for node in nodes.values():
        node["services"].sort()
    out = {"tasks": tasks, "nodes": sorted(nodes.values(), key=lambda x: x["node"]),
           "restarts": {s: k - 1 for s, k in sorted(per_service.items()) if k > 1}}
    atomic_write_json(files.placement, out)
    return out


def finalize_run(run_dir: Path, eval_episodes: int = 500, *, cfg: RunConfig | None = None, merge: bool = True,
                 wall_time_s: float | None = None, startup_s: float | None = None,
                 spawned_epoch: float | None = None) -> dict:
    """The end of a multi-process run: policy.npz, summary.json (and, with merge, metrics.jsonl and
    net_metrics.jsonl) from what the processes left in run_dir (env_metrics.jsonl, agents/agent_<i>.jsonl,
    agents/theta_<i>.npy, the *.summary.json files). Used by `momarl launch` and by `momarl finalize RUN_DIR`
    (the last service of a `momarl compose` run). Timings not given are taken from the files (env server's
    wall time, ready.json). Raises LaunchError when the run is incomplete. Returns the summary."""
    run_dir = Path(run_dir)
    files = RunDir(run_dir)
    if cfg is None:
        cfg = read_run_config(files.run_config).cfg
    n, iterations = cfg.env.n_agents, cfg.params.iterations
    absent = [p.name for p in [files.env_metrics, files.env_summary]
              + [p for i in range(n) for p in (files.agent_report(i), files.agent_theta(i), files.agent_summary(i))]
              if not p.exists()]
    if absent:
        raise LaunchError(f"{run_dir} is not a finished run: {', '.join(absent[:6])}"
                          + (f" and {len(absent) - 6} more" if len(absent) > 6 else "") + " missing")
    if merge:
        _write_merged_metrics(run_dir, n, iterations)
    write_placement(run_dir)
    if not files.config.exists():
        atomic_write_json(files.config, json.loads(cfg.model_dump_json()))
    env = build_env(cfg.env)
    theta = np.stack([np.load(files.agent_theta(i)) for i in range(n)])
    t_hat_files = [files.agent_theta_t_hat(i) for i in range(n)]
    theta_t_hat, t_hat = None, None
    if all(p.exists() for p in t_hat_files):
        theta_t_hat = np.stack([np.load(p) for p in t_hat_files])
        t_hat = json.loads(files.agent_summary(0).read_text())["t_hat"]
    ready = json.loads(files.ready.read_text()) if files.ready.exists() else {}
    if wall_time_s is None:
        wall_time_s = float(json.loads(files.env_summary.read_text())["wall_time_s"])
    if startup_s is None:
        startup_s = ready.get("ready_after_s")
    if spawned_epoch is None and ready:
        spawned_epoch = ready["time"] - ready["ready_after_s"]  # when the env server started
    extra = {
        "runtime": "zenoh",
        "startup_s": startup_s,
        "startup_to_first_step_s": None if spawned_epoch is None else _first_step(run_dir) - spawned_epoch,
        "network": network_totals(run_dir, n),
    }
    return write_results(files, cfg, env, theta, theta_t_hat, t_hat, eval_episodes, wall_time_s, extra)


def _write_merged_metrics(run_dir: Path, n: int, iterations: int) -> None:
    """metrics.jsonl, net_metrics.jsonl (each replaced whole) and faults.jsonl from the processes' files."""
    files = RunDir(run_dir)
    merger = MetricsMerger(run_dir, n)
    _, records, nets = merger.poll()
    if merger.next_t != iterations + 1:
        raise LaunchError(f"{run_dir}: only {merger.next_t - 1} of {iterations} iterations were reported "
                          "by the env server and every agent")
    for path, lines, cls in ((files.metrics, [r.to_json() for r in records], MetricsWriter),
                             (files.net_metrics, nets, JsonlWriter)):
        tmp = path.with_name(path.name + ".tmp")
        tmp.unlink(missing_ok=True)  # the writer appends
        writer = cls(tmp)
        for line in lines:
            writer.write(line)
        writer.close()
        os.replace(tmp, path)
    write_fault_history(run_dir, n)  # faults.jsonl from agents/faults_<i>.jsonl, if the run had faults


def _first_step(run_dir: Path) -> float:
    with open(RunDir(run_dir).env_metrics) as f:
        return float(json.loads(f.readline())["first_step_epoch"])


# ----------------------------------------------------------------------------- command line
def add_launch_flags(p: argparse.ArgumentParser) -> None:
    add_train_flags(p)
    sec = p.add_argument_group("security (docs/PROTOCOL.md, \"Security\")")
    sec.add_argument("--tls", action="store_true",
                     help="mutual TLS: a run CA and one certificate per process in <run_dir>/tls, tls/ links only, "
                          "Zenoh access control per certificate (each process accepts only its neighbours' and the "
                          "env server's messages, on their own keys); usrpwd stays on")
    sec.add_argument("--insecure", action="store_true",
                     help="no authentication at all: any process that reaches an endpoint may read and send "
                          "everything (the default is usrpwd: only graph neighbours may connect)")
    sec.add_argument("--auth", action="store_true", help=argparse.SUPPRESS)  # the default now; kept for old scripts
    p.add_argument("--host", default="127.0.0.1", help="address every process listens on (default 127.0.0.1)")
    add_deadline_flags(p)
    p.add_argument("--dashboard", action="store_true",
                   help="serve this run's live page (momarl dashboard) on 127.0.0.1 and print its address; it stays "
                        "up after the run until Ctrl-C")
    p.add_argument("--dashboard-port", type=int, default=8765, metavar="P", help="its port (default 8765)")
    p.add_argument("--restarts", "--restart-agents", dest="restarts", type=int, default=0, metavar="K",
                   help="restart a crashed process, agent or env server (same command), up to K times each instead "
                        "of failing the run; after an env-server restart every agent redoes the interrupted "
                        "iteration, so theta is that of an uninterrupted run (--restart-agents: the old name)")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR",
                   help="continue RUN_DIR, whose processes were all killed, from its checkpoints (its own config; "
                        "no training, security or deadline flags with it)")


def options_from_args(args) -> LaunchOptions:
    if args.resume is not None:
        given = resume_conflicts(args)
        if given:
            raise UserError(f"--resume continues the run with its own config; drop {', '.join(given)}")
    cfg = load_run_config(args)
    eval_episodes = check_eval_episodes(args)
    if cfg.algorithm != "distributed":
        raise UserError("momarl launch runs algorithm = distributed only (use `momarl train` for centralized)")
    if args.restarts < 0:
        raise UserError("--restarts must be >= 0")
    if args.insecure and (args.tls or args.auth):
        raise UserError("--insecure turns authentication off; it cannot be combined with --tls or --auth")
    if args.insecure:
        print(INSECURE_WARNING.format(cmd="launch"), file=sys.stderr)
    return LaunchOptions(run=cfg, eval_episodes=eval_episodes, auth=not args.insecure, tls=args.tls, host=args.host,
                         deadlines=deadlines_from_args(args), restarts=args.restarts, resume=args.resume)


def _sigterm(signum, _frame):
    raise KeyboardInterrupt  # unwinds through launch()'s `finally`, which ends every process of the run


def main(opts: LaunchOptions, dashboard_port: int | None = None) -> int:
    """dashboard_port: start the live page first (a busy port fails before any file is written)."""
    if dashboard_port is not None:
        try:
            opts.dashboard = start_in_thread(DashboardConfig(run_dirs=[], port=dashboard_port))
        except DashboardError as e:
            raise UserError(str(e)) from None
    try:
        return _launch_and_report(opts)
    finally:
        if opts.dashboard is not None:
            opts.dashboard.close()


def _launch_and_report(opts: LaunchOptions) -> int:
    previous = signal.signal(signal.SIGTERM, _sigterm)
    try:
        summary = launch(opts)
    except LaunchError as e:
        print(f"momarl launch: error: {e}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)
    print("\n".join(final_j_lines(summary, opts.run.params)))
    print(f"wall time {summary['wall_time_s']:.1f} s; run directory {summary['run_dir']}")
    if opts.dashboard is not None:
        print(f"dashboard still at {opts.dashboard.url}; Ctrl-C to stop it", flush=True)
        try:
            signal.pause()  # until the user's Ctrl-C (or SIGTERM)
        except KeyboardInterrupt:
            pass
    return 0
