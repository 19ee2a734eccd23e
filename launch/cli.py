"""`momarl` command line: a thin layer that parses flags into configs and calls main(config)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import ConfigError, load_config


class UserError(Exception):
    """A mistake of the user's: printed as one line, exit status 2, no traceback."""


def _train_overrides(args) -> dict:
    o: dict = {"env": {}, "params": {}}
    if args.agents is not None:
        o["env"]["n_agents"] = args.agents
    if args.graph is not None:
        o["env"]["graph"] = args.graph
    if args.graph_radius is not None:
        o["env"]["graph_radius"] = args.graph_radius
    if args.edges_file is not None:
        o["env"]["edges_file"] = args.edges_file
    if args.kappa is not None:
        o["params"]["kappa"] = args.kappa
    if args.iterations is not None:
        o["params"]["iterations"] = args.iterations
    if args.consensus is not None:
        o["params"]["consensus"] = args.consensus
    if args.seed is not None:
        o["seed"] = args.seed
    if args.algorithm is not None:
        o["algorithm"] = args.algorithm
    if args.out is not None:
        o["out"] = args.out
    if args.run_name is not None:
        o["run_name"] = args.run_name
    if args.no_progress:
        o["progress"] = False
    faults: dict = {}
    if args.fault_schedule is not None:
        faults.update(_read_schedule(args.fault_schedule))
    links = dict(faults.get("links", {}))
    if args.drop is not None:
        links["drop"] = args.drop
    if args.delay is not None:
        links["delay_ms"] = _parse_ms(args.delay, "--delay")
    if args.jitter is not None:
        links["jitter_ms"] = _parse_ms(args.jitter, "--jitter")
    if links:
        faults["links"] = links
    if args.fault_seed is not None:
        faults["seed"] = args.fault_seed
    if faults:
        o["faults"] = faults
    return {k: v for k, v in o.items() if v != {}}


def _parse_ms(text: str, flag: str) -> float:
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


def _read_schedule(path: Path) -> dict:
    """A TOML fault schedule: [[partitions]], [[crashes]], [links], [per_link], seed, round_timeout_ms."""
    import tomllib

    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"fault schedule not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: invalid TOML: {e}") from None


def add_train_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="TOML file with [env] and [params] tables (flags override it)")
    p.add_argument("--agents", type=int, help="number of agents N (default 10)")
    p.add_argument("--graph", help="ring (default), line, grid, complete, random_geometric, edges")
    p.add_argument("--graph-radius", type=float, help="radius for --graph random_geometric")
    p.add_argument("--edges-file", type=Path, help="edge list file for --graph edges ('i j' per line)")
    p.add_argument("--kappa", type=int, help="neighbourhood radius kappa (default 1)")
    p.add_argument("--iterations", type=int, help="policy iterations T")
    p.add_argument("--consensus", help="algorithm2 (default) or gram")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--algorithm", help="distributed (default) or centralized")
    p.add_argument("--out", type=Path, help="parent folder of run directories (default runs/)")
    p.add_argument("--run-name", help="run directory name (default: derived from the config)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--drop", type=float, help="drop probability of every agent-to-agent message")
    p.add_argument("--delay", help="fixed delay of every agent-to-agent message (e.g. 20ms)")
    p.add_argument("--jitter", help="extra uniform delay in [0, JITTER] per message (e.g. 10ms)")
    p.add_argument("--fault-schedule", type=Path, help="TOML file with [[partitions]] / [[crashes]] (see docs)")
    p.add_argument("--fault-seed", type=int, help="seed of the fault decisions (default 0)")
    p.add_argument("--eval-episodes", type=int, default=500, help="Monte Carlo episodes for summary.json")


def cmd_train(args) -> int:
    from .run import train

    cfg = load_config(args.config, _train_overrides(args))
    if args.eval_episodes < 1:
        raise UserError("--eval-episodes must be >= 1")
    summary = train(cfg, eval_episodes=args.eval_episodes)
    j = summary["final_J"]
    se = summary["final_J_se"]
    parts = [f"J{m + 1} = {a:.4f} +/- {b:.4f}" for m, (a, b) in enumerate(zip(j, se, strict=True))]
    print("final J: " + ", ".join(parts))
    print(f"wall time {summary['wall_time_s']:.1f} s; run directory {summary['run_dir']}")
    return 0


def cmd_evaluate(args) -> int:
    from . import evaluate

    return evaluate.main(evaluate.EvaluateConfig(path=args.path, episodes=args.episodes, exact=args.exact,
                                                 json=args.json, seed=args.seed))


def cmd_plot(args) -> int:
    from . import plot

    return plot.main(plot.PlotConfig(run_dirs=args.run_dirs, out=args.out))


def cmd_launch(args) -> int:
    from . import launch

    return launch.main(launch.options_from_args(args))


def cmd_compose(args) -> int:
    from . import compose

    return compose.main(compose.options_from_args(args))


def cmd_finalize(args) -> int:
    from .launch import LaunchError, finalize_run

    if args.eval_episodes < 1:
        raise UserError("--eval-episodes must be >= 1")
    try:
        summary = finalize_run(args.run_dir, args.eval_episodes)
    except LaunchError as e:
        print(f"momarl finalize: error: {e}", file=sys.stderr)
        return 1
    parts = [f"J{m + 1} = {a:.4f} +/- {b:.4f}" for m, (a, b) in enumerate(zip(summary["final_J"],
                                                                               summary["final_J_se"], strict=True))]
    print("final J: " + ", ".join(parts))
    print(f"wall time {summary['wall_time_s']:.1f} s; run directory {summary['run_dir']}")
    return 0


def cmd_fault(args) -> int:
    """Change the faults of a running (or about to run) training: <run_dir>/faults_override.json."""
    import json

    from agent_node.faults import changed_faults, write_override

    run_dir = Path(args.run_dir)
    cfg_file = run_dir / "config.json"
    if not cfg_file.exists():
        raise UserError(f"{run_dir} is not a run directory (no config.json)")
    base = load_config(None, {k: v for k, v in json.loads(cfg_file.read_text()).items() if k == "faults"}).faults
    flags = {"drop": args.drop, "delay_ms": None if args.delay is None else _parse_ms(args.delay, "--delay"),
             "jitter_ms": None if args.jitter is None else _parse_ms(args.jitter, "--jitter"),
             "duplicate": args.duplicate, "round_timeout_ms": None if args.round_timeout is None
             else _parse_ms(args.round_timeout, "--round-timeout"), "seed": args.fault_seed}
    halves = tuple(args.partition_halves) if args.partition_halves else None
    if not args.clear and halves is None and all(v is None for v in flags.values()):
        raise UserError("nothing to change: give --drop, --delay, --jitter, --duplicate, --partition-halves, "
                        "--round-timeout, --fault-seed or --clear")
    at = args.at if args.at is not None else _progress(run_dir) + 3
    try:
        ov = write_override(run_dir, lambda cur: changed_faults(cur, partition_halves=halves, clear=args.clear,
                                                                **flags), base, from_iteration=max(1, at))
    except ValueError as e:  # pydantic: a value out of range
        raise UserError(str(e).splitlines()[0] if "validation error" not in str(e) else
                        "; ".join(ln.strip() for ln in str(e).splitlines()[1:3])) from None
    print(f"fault override version {ov.version} written to {run_dir / 'faults_override.json'}; it applies from "
          f"iteration {ov.from_iteration} (or the next iteration boundary, if that has passed)")
    print(ov.faults.model_dump_json())
    return 0


def _progress(run_dir: Path) -> int:
    """Iterations a run has finished: env_metrics.jsonl (momarl launch) or metrics.jsonl (momarl train)."""
    for name in ("env_metrics.jsonl", "metrics.jsonl"):
        try:
            return (run_dir / name).read_bytes().count(b"\n")
        except FileNotFoundError:
            continue
    return 0


def cmd_agent(args) -> int:
    from agent_node.process import run_agent

    return run_agent(args.run_config, args.agent, args.run_dir)


def cmd_env_server(args) -> int:
    from env_server.process import run_env_server

    return run_env_server(args.run_config, args.run_dir)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="momarl", description="Distributed multi-objective multi-agent RL")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("train", help="train in one process (deterministic in-memory transport)")
    add_train_flags(p)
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
    p.set_defaults(func=cmd_plot)
    from agent_node.process import add_agent_flags
    from env_server.process import add_env_server_flags

    from .launch import add_launch_flags

    p = sub.add_parser("launch", help="train with one OS process per agent and an env server, over Zenoh")
    add_launch_flags(p)
    p.set_defaults(func=cmd_launch)
    from .compose import add_compose_flags

    p = sub.add_parser("compose", help="write a docker-compose file that runs `launch`'s processes as containers")
    add_compose_flags(p)
    p.set_defaults(func=cmd_compose)
    p = sub.add_parser("finalize", help="metrics.jsonl, policy.npz, summary.json of a finished multi-process run")
    p.add_argument("run_dir", type=Path, help="run directory (holds run_config.json and the processes' outputs)")
    p.add_argument("--eval-episodes", type=int, default=500, help="Monte Carlo episodes for summary.json")
    p.set_defaults(func=cmd_finalize)
    p = sub.add_parser("fault", help="change the injected faults of a running train/launch run (next iteration)")
    p.add_argument("run_dir", type=Path, help="the run directory")
    p.add_argument("--drop", type=float, help="drop probability of every agent-to-agent message")
    p.add_argument("--delay", help="fixed delay of every agent-to-agent message (e.g. 20ms)")
    p.add_argument("--jitter", help="extra uniform delay in [0, JITTER] (e.g. 10ms)")
    p.add_argument("--duplicate", type=float, help="probability that a delivered message is delivered twice")
    p.add_argument("--partition-halves", type=int, nargs=2, metavar=("START", "END"),
                   help="cut the graph into halves for iterations START <= t < END")
    p.add_argument("--round-timeout", help="round deadline (e.g. 200ms): a copy delayed beyond it misses its round")
    p.add_argument("--fault-seed", type=int, help="seed of the fault decisions")
    p.add_argument("--clear", action="store_true", help="first remove every link fault and partition")
    p.add_argument("--at", type=int, metavar="T", help="apply from iteration T (default: the run's progress + 3, "
                   "so that every agent switches at the same iteration)")
    p.set_defaults(func=cmd_fault)
    p = sub.add_parser("agent", help="one agent process of a `launch` run (reads its run_config.json)")
    add_agent_flags(p)
    p.set_defaults(func=cmd_agent)
    p = sub.add_parser("env-server", help="the env-server process of a `launch` run")
    add_env_server_flags(p)
    p.set_defaults(func=cmd_env_server)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, UserError, FileExistsError) as e:
        print(f"momarl: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("momarl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
