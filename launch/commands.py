"""The commands of `momarl` other than the processes of a run: each parses its flags into a config and calls its
module's main(config). launch.cli assembles the parser (and starts `agent`/`env-server` without importing this).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from momarl.agent_node.runtime.config import RunConfig, UserError, load_config
from momarl.agent_node.runtime.faults import changed_faults, write_override
from momarl.agent_node.runtime.rundir import RunDir

from . import compose, dashboard, evaluate, front, launch, plot, study, study_report
from .flags import add_train_flags, check_eval_episodes, fault_flags, load_run_config, resume_conflicts
from .procs import LaunchError
from .run import final_j_lines, train


def _print_final(summary: dict, params, host_path: str | None = None) -> None:
    """host_path: the run directory as the host sees it (a compose run's finalize container knows it as
    /home/momarl/runs/<name>; relative: to the compose file's folder)."""
    print("\n".join(final_j_lines(summary, params)))
    where = summary["run_dir"]
    if host_path:
        rel = "" if Path(host_path).is_absolute() else ", relative to the folder of the compose file"
        where = f"{host_path} (on the host{rel}; {summary['run_dir']} in the containers)"
    print(f"wall time {summary['wall_time_s']:.1f} s; run directory {where}")


def cmd_train(args) -> int:
    if args.resume is not None:
        given = resume_conflicts(args)
        if given:
            raise UserError(f"--resume continues the run with its own config; drop {', '.join(given)}")
        summary = train(None, eval_episodes=check_eval_episodes(args), resume=args.resume)
        cfg = load_config(None, json.loads(RunDir(args.resume).config.read_text()))
    else:
        cfg = load_run_config(args)
        summary = train(cfg, eval_episodes=check_eval_episodes(args))
    _print_final(summary, cfg.params)
    return 0


def cmd_evaluate(args) -> int:
    return evaluate.main(evaluate.EvaluateConfig(path=args.path, episodes=args.episodes, exact=args.exact,
                                                 json=args.json, seed=args.seed))


def cmd_plot(args) -> int:
    return plot.main(plot.PlotConfig(run_dirs=args.run_dirs, out=args.out, labels=args.label, group_by=args.group_by))


def cmd_launch(args) -> int:
    return launch.main(launch.options_from_args(args), args.dashboard_port if args.dashboard else None)


def cmd_dashboard(args) -> int:
    return dashboard.main(dashboard.config_from_args(args))


def cmd_front(args) -> int:
    return front.main(front.config_from_args(args))


def cmd_study(args) -> int:
    return study_report.main(args)


def cmd_compose(args) -> int:
    return compose.main(compose.options_from_args(args))


def cmd_finalize(args) -> int:
    try:
        summary = launch.finalize_run(args.run_dir, check_eval_episodes(args))
    except LaunchError as e:
        print(f"momarl finalize: error: {e}", file=sys.stderr)
        return 1
    params = RunConfig.model_validate_json(RunDir(args.run_dir).config.read_text()).params  # finalize wrote it
    _print_final(summary, params, args.host_path)
    return 0


def cmd_fault(args) -> int:
    """Change the faults of a running (or about to run) training: <run_dir>/faults_override.json."""
    files = RunDir(args.run_dir)
    config = files.config if files.config.exists() else files.run_config  # (a compose or swarm run has the latter)
    if not config.exists():
        raise UserError(f"{files.root} is not a run directory (no {files.config.name} or {files.run_config.name})")
    base = load_config(None, {k: v for k, v in json.loads(config.read_text()).items() if k == "faults"}).faults
    flags = {}
    for f in fault_flags():
        v = getattr(args, f.dest)
        flags[f.path[-1]] = f.convert(v, f.names[0]) if v is not None and f.convert is not None else v
    halves = tuple(args.partition_halves) if args.partition_halves else None
    if not args.clear and halves is None and all(v is None for v in flags.values()):
        raise UserError("nothing to change: give " + ", ".join(f.names[0] for f in fault_flags())
                        + ", --partition-halves or --clear")
    at = args.at if args.at is not None else files.progress() + 3
    try:
        ov = write_override(files.faults_override,
                            lambda cur: changed_faults(cur, partition_halves=halves, clear=args.clear, **flags),
                            base, from_iteration=max(1, at))
    except ValueError as e:  # pydantic: a value out of range
        raise UserError(str(e).splitlines()[0] if "validation error" not in str(e) else
                        "; ".join(ln.strip() for ln in str(e).splitlines()[1:3])) from None
    print(f"fault override version {ov.version} written to {files.faults_override}; it applies from "
          f"iteration {ov.from_iteration} (or the next iteration boundary, if that has passed)")
    print(ov.faults.model_dump_json())
    return 0


def _add_fault_change_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="the run directory")
    for f in fault_flags():  # generated from the fault config's documented fields (launch.flags)
        p.add_argument(*f.names, dest=f.dest, default=None, **f.kwargs)
    p.add_argument("--partition-halves", type=int, nargs=2, metavar=("START", "END"),
                   help="cut the graph into halves for iterations START <= t < END")
    p.add_argument("--clear", action="store_true", help="first remove every link fault and partition")
    p.add_argument("--at", type=int, metavar="T", help="apply from iteration T (default: the run's progress + 3, "
                   "so that every agent switches at the same iteration)")


def add_commands(sub) -> None:
    """The subcommands train ... fault on `sub` (argparse subparsers)."""
    p = sub.add_parser("train", help="train in one process (deterministic in-memory transport)")
    add_train_flags(p)
    p.add_argument("--resume", type=Path, metavar="RUN_DIR",
                   help="continue RUN_DIR (killed mid-run) from its checkpoint.msgpack to the theta of an "
                        "uninterrupted run (its own config; no training flags with it)")
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("evaluate", help="Monte Carlo (and exact, small N) J^m of a saved policy")
    p.add_argument("path", type=Path, help="policy.npz or a run directory")
    p.add_argument("--episodes", type=int, default=2000, help="Monte Carlo episodes (default 2000)")
    p.add_argument("--exact", action="store_true", help="also exact J^m and Pareto-stationarity (N <= 4)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte Carlo rollouts")
    p.set_defaults(func=cmd_evaluate)
    p = sub.add_parser("plot", help="PNGs of J^m(theta_t) and ||g_t|| over t, runs overlaid")
    p.add_argument("run_dirs", type=Path, nargs="+", help="run directories")
    p.add_argument("--out", type=Path, help="output folder (default: the first run directory)")
    p.add_argument("--label", action="append", metavar="TEXT",
                   help="the label of each run directory, in order (once per run; runs with one label are averaged); "
                        "default: the config fields that differ between the runs")
    p.add_argument("--group-by", metavar="FIELD",
                   help="average runs by this dotted config field (e.g. algorithm, faults.links.drop, engine) "
                        "instead of by every differing field")
    p.set_defaults(func=cmd_plot)
    p = sub.add_parser("launch", help="train with one OS process per agent and an env server, over Zenoh")
    launch.add_launch_flags(p)
    p.set_defaults(func=cmd_launch)
    p = sub.add_parser("compose", help="write a docker-compose file that runs `launch`'s processes as containers")
    compose.add_compose_flags(p)
    p.set_defaults(func=cmd_compose)
    p = sub.add_parser("front", help="K trainings in parallel -> a measured Pareto front (front.json, front.png)")
    front.add_flags(p)
    p.set_defaults(func=cmd_front)
    p = sub.add_parser("study", help="conditions x seeds as runs, in parallel and resumable -> a paired comparison "
                       "against a baseline (study.json, study.csv, summary.md, plots)")
    study.add_flags(p)
    p.set_defaults(func=cmd_study)
    p = sub.add_parser("dashboard", help="a live web page of one or more runs (127.0.0.1)")
    dashboard.add_flags(p)
    p.set_defaults(func=cmd_dashboard)
    p = sub.add_parser("finalize", help="metrics.jsonl, policy.npz, summary.json of a finished multi-process run")
    p.add_argument("run_dir", type=Path, help="run directory (holds run_config.json and the processes' outputs)")
    p.add_argument("--eval-episodes", type=int, default=500, help="Monte Carlo episodes for summary.json")
    p.add_argument("--host-path", metavar="PATH", help="the run directory as the host names it, printed at the end "
                   "(a compose run's finalize service passes ./runs/<name>, relative to the compose file's folder)")
    p.set_defaults(func=cmd_finalize)
    p = sub.add_parser("fault", help="change the injected faults of a running train/launch run (next iteration)")
    _add_fault_change_flags(p)
    p.set_defaults(func=cmd_fault)
