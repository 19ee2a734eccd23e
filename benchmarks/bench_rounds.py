"""Benchmark: launched runs under link faults, the adaptive round schedule against lockstep, on the study runner.

Default setting (N = 10 ring, kappa = 1, Algorithm 2 with K_lambda = 10, L = 40: 402 neighbour rounds and 21 env
steps per iteration), `momarl launch` on this machine (one process per agent + the env server over Zenoh, loopback),
faults on every agent-agent link:

1. The study benchmarks/studies/rounds.toml: s/iteration (metrics.jsonl wall_time, the slowest agent's; median over
   iterations 2..T, the first includes the start-up) for drops 0 / 10 / 30 / 50 % and fixed delays 20 / 100 ms,
   with the adaptive round schedule, and for lockstep at drop 0, 30 % (slot = faults.round_timeout_ms = 200 ms,
   the default) and delay 20 ms; a jitter of U(0, 10 ms) per message, where the deadlines must not chase it. Also
   the lambda-hat disagreement and the values the agents had to do without. And a delay that appears in mid-run
   (0, then 20 ms from iteration SHIFT_AT on, set by `momarl fault --delay 20ms --at SHIFT_AT` while the run goes
   on; s/iteration = median over the iterations from the one it took effect in), where the deadlines must follow
   a growing delay: a live change, which a study file does not express, so this one run is launched directly
   (into the same --out folder, rounds-shift/).
2. --full SEEDS: the study rounds-full.toml, full T = 300 launched runs at 30 % drop (adaptive) for SEEDS seeds,
   against fault-free in-process runs of the same seeds (`momarl train`, which a fault-free lockstep launch equals
   bit for bit): final J^m (Monte Carlo of theta_T), its change per objective, and lambda_{i,T} disagreement.

Every number is rendered from the study folders (and rounds-shift/): the cells' run directories (metrics.jsonl,
net_metrics.jsonl, the agents' reports and summaries) and study.json. `--from DIR` renders without running.

    python -m benchmarks.bench_rounds                 # part 1 (about 10 min on 2 cores)
    python -m benchmarks.bench_rounds --full 3        # and part 2 (about 35 min more; a larger SEEDS later runs
                                                      #   only the new seeds' cells)
    python -m benchmarks.bench_rounds --quick         # smoke test: N = 4, short setting (--full: T = 3)
    python -m benchmarks.bench_rounds --from DIR      # render from finished study folders

The study folders go to benchmarks/results/studies/<study>/ (--quick: benchmarks/results/quick/studies/), or
DIR/<study>/ with --out DIR; running again continues where it stopped. The block is printed and written to
benchmarks/results/bench_rounds.md; docs/BENCHMARKS.md is not touched. `--render-only JSON` re-renders a results
file (also one of the earlier version of this benchmark).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks._common import (
    RESULTS,
    command_line,
    machine_info,
    machine_line,
    md_table,
    mean_ci95,
)
from benchmarks._study import (
    STUDY_OUT,
    cells,
    fail,
    final_lambda_disagreement,
    load_report,
    publish_study,
    read_study,
    run_dir,
    run_study,
    with_overrides,
)
from benchmarks.processes import LaunchedRun

NAME = "bench_rounds"
PROG = "bench_rounds"
SHIFT_AT = 4  # the mid-run delay applies from this iteration (set once the agents are ready; --quick: QUICK_SHIFT_AT)
QUICK_SHIFT_AT = 6  # its iterations take 0.1 s
QUICK_BASE = {"env": {"n_agents": 4}, "params": {"k_lambda": 2, "consensus_rounds": 10}}
SHIFT = "rounds-shift"
SHIFT_MS = 20.0  # the mid-run delay


def read_launched(rd: Path, shift_ms: float = 0.0) -> dict:
    """One launched run's part-1 figures from its run directory."""
    from momarl.agent_node.runtime.netmodels import Deadlines

    cfg = json.loads((rd / "config.json").read_text())
    T, n, links = cfg["params"]["iterations"], cfg["env"]["n_agents"], cfg["faults"]["links"]
    net = json.loads((rd / "run_config.json").read_text())["network"]  # the launcher's network settings
    schedule = net.get("deadlines", {}).get("round_schedule", Deadlines().round_schedule)
    metrics = [json.loads(x) for x in (rd / "metrics.jsonl").read_text().splitlines()]
    net_lines = [json.loads(x) for x in (rd / "net_metrics.jsonl").read_text().splitlines()]
    summary = json.loads((rd / "summary.json").read_text())
    totals = [json.loads((rd / "agents" / f"agent_{i}.summary.json").read_text())["counters"] for i in range(n)]
    walls = [m["wall_time"] for m in metrics]
    applied = None
    if shift_ms:  # the iteration the agents applied it from (faults.jsonl: one event per override)
        events = [json.loads(x) for x in (rd / "faults.jsonl").read_text().splitlines()]
        applied = min(e["t"] for e in events if e.get("event") == "fault_override")
    first = applied - 1 if shift_ms else 1  # the iterations measured: 2..T, or those from the change on
    steady = walls[first:] if len(walls) > first else walls
    kept = metrics[first:] if shift_ms else metrics
    return {"name": rd.name, "run_dir": str(rd), "schedule": schedule, "drop": float(links.get("drop", 0.0)),
            "delay_ms": 0.0 if shift_ms else float(links.get("delay_ms", 0.0)), "shift_ms": shift_ms,
            "jitter_ms": float(links.get("jitter_ms", 0.0)), "shift_applied_at": applied,
            "seed": cfg["seed"], "T": T, "wall_per_it": walls, "wall_per_it_median": float(np.median(steady)),
            "lam_hat_disagreement": [m["lam_disagreement"] for m in kept],
            "values_missing_per_it": float(np.mean([m["values_missing"] for m in kept])),
            "round_deadline_misses_per_it": float(np.mean([x["round_deadline_misses"] for x in net_lines])),
            # over the whole run, all agents: late messages kept, and those whose one-way delay moved a deadline
            "late_received": sum(c.get("late_received", 0) for c in totals),
            "deadline_shifts": sum(c.get("deadline_shifts", 0) for c in totals),
            "final_J": summary["final_J"], "final_J_se": summary["final_J_se"],
            "lam_i_disagreement_end": final_lambda_disagreement(rd), "code": None}


def launched_shift(out: Path, T: int, shift_ms: float, shift_at: int, extra: list[str]) -> Path:
    """The mid-run delay: `momarl launch`, then `momarl fault --delay --at` while it runs (a live change). Skipped
    when out/rounds-shift already holds a finished run."""
    from momarl.agent_node.runtime.config import load_config
    from momarl.launch.cli import build_parser
    from momarl.launch.cli import main as momarl

    rd = out / SHIFT
    if (rd / "summary.json").exists():
        return rd
    if rd.exists():
        fail(PROG, f"{rd} holds an unfinished run; move it away and run again")
    args = ["--iterations", str(T), "--seed", "0", "--out", str(out), "--run-name", SHIFT, "--no-progress",
            "--eval-episodes", "1000", "--round-schedule", "adaptive", *extra]
    build_parser()  # `momarl fault` in this process, warmed up: a new one starts too slowly beside 11 busy ones
    load_config(None, {})
    print(f"momarl launch {' '.join(args)}  (then momarl fault --delay {shift_ms:g}ms --at {shift_at})", flush=True)
    with LaunchedRun(args, rd) as run:
        run.wait_ready(timeout=600)
        if momarl(["fault", str(rd), "--delay", f"{shift_ms}ms", "--at", str(shift_at)]) != 0:
            raise RuntimeError(f"momarl fault {rd} failed")
        rc = run.wait(timeout=7200)
        if rc != 0:
            raise RuntimeError(f"launch {rd} failed:\n{run.output()[-3000:]}")
    return rd


def read_folders(base: Path, full: bool) -> dict:
    """part 1 (the rounds study and the mid-run delay run), part 2 (rounds-full) if asked."""
    rep = load_report(PROG, base / "rounds")
    part1 = [read_launched(run_dir(r, base / "rounds")) for rows in cells(rep).values() for r in rows]
    shift = base / SHIFT
    if (shift / "summary.json").exists():
        part1.append(read_launched(shift, shift_ms=SHIFT_MS))
    part2 = None
    if full:
        rep2 = load_report(PROG, base / "rounds-full")
        by = cells(rep2)
        part2 = {"launched": [read_launched(run_dir(r, base / "rounds-full")) for r in by["launched-drop-0.3"]],
                 "train": [{"seed": r["seed"], "final_J": r["J"], "final_J_se": r["J_se"], "run_dir": r["run_dir"]}
                           for r in by["train"]],
                 "study": str(base / "rounds-full")}
    return {"part1": part1, "part2": part2, "study": str(base / "rounds")}


def render(data: dict) -> str:
    out = [f"Command: `{data['command']}` (total {data['total_min']:.1f} min)", "",
           machine_line(data["machine"]), ""]
    if data.get("part1_from"):
        src = data["part1_from"]
        out += [f"Part 1 (the first table) was measured by `{src['command']}`: " + machine_line(src["machine"]), ""]
    if data.get("part2_sources"):
        for src in data["part2_sources"]:
            out += [f"Part 2 (the full runs), seeds {src['seeds']}, was measured by `{src['command']}`: "
                    + machine_line(src["machine"]), ""]
    elif data.get("part2_from"):
        src = data["part2_from"]
        out += [f"Part 2 (the full runs) was measured by `{src['command']}`: " + machine_line(src["machine"]), ""]
    p1 = data["part1"]
    side = data.get("before") is not None
    ff = {(r.get("code"), r["schedule"]): r["wall_per_it_median"] for r in p1
          if r["drop"] == 0 and r["delay_ms"] == 0 and not r.get("shift_ms") and not r.get("jitter_ms")}
    def case(r):
        return r["schedule"], r["drop"], r["delay_ms"], r.get("shift_ms", 0.0), r.get("jitter_ms", 0.0)

    same = {(r.get("code"), *case(r)): r["wall_per_it_median"] for r in p1}
    out += [f"Setting: {data['setting']}; T = {data['T1']} iterations per run, s/iteration = median of "
            "iterations 2..T (wall_time of the slowest agent)"
            + (f"; a mid-run delay: 0 ms, then from iteration {data.get('shift_at', SHIFT_AT)} on (`momarl fault "
               "--at`, set once the agents were ready; applied from iteration "
               + "/".join(str(r["shift_applied_at"]) for r in p1 if r.get("shift_ms"))
               + " in the runs below), the median of those iterations" if any(r.get("shift_ms") for r in p1) else "")
            + (f". Code: `before` = commit {data['before']}, `after` = "
               f"{(data.get('part1_from') or data)['machine'].get('git_commit', 'this tree')}"  # part 1's own run
               ", taking turns" if side else "") + ".", ""]
    rows = []
    for r in p1:
        code = r.get("code")
        base = ff.get((code, r["schedule"]))
        ratio = r["wall_per_it_median"] / base if base else float("nan")
        bound = ""
        d = r["delay_ms"] or r.get("shift_ms", 0.0)
        if d:
            limit = 1.2 * (data["rounds_per_iteration"] * d / 1000.0 + ff[(code, "adaptive")])
            bound = f"{limit:.2f} ({'met' if r['wall_per_it_median'] <= limit else 'missed'})"
        delay = f"0 -> {r['shift_ms']:g}" if r.get("shift_ms") else f"{r['delay_ms']:g}"
        if r.get("jitter_ms"):
            delay += f" + U(0, {r['jitter_ms']:g})"
        row = [r["schedule"], f"{r['drop']:.0%}", delay, f"{r['wall_per_it_median']:.2f}", f"{ratio:.2f}", bound,
               f"{np.median(r['lam_hat_disagreement']):.1e}", f"{max(r['lam_hat_disagreement']):.1e}",
               f"{r['values_missing_per_it']:.0f}",
               f"{r['late_received']}, {r['deadline_shifts']}" if "late_received" in r else ""]
        if side:
            other = same.get(("before", *case(r)))
            change = (f"{r['wall_per_it_median'] / other - 1:+.0%}" if code == "after" and other else "")
            row = [code, *row, change]
        rows.append(row)
    head = ["schedule", "drop", "delay [ms]", "s / iteration", "x fault-free (same schedule)",
            "delay bound 1.2 (rounds d + fault-free) [s]", "lambda-hat disagreement, median", "max",
            "values missing / iteration",
            "late messages kept, deadlines moved by a one-way delay (whole run, all agents; 0 in code without it)"]
    out.append(md_table(["code", *head, "s / iteration, after against before"] if side else head, rows))
    full = data.get("part2")
    if full:
        out += ["", f"Full runs: T = 300, 30 % drop, adaptive (launched) vs fault-free `momarl train` (in-process),"
                f" seeds {[r['seed'] for r in full['launched']]}; final J^m = Monte Carlo of theta_T "
                "(1000 episodes); ± = 95 % CI over seeds.", ""]
        la = np.array([r["final_J"] for r in full["launched"]])
        tr = np.array([r["final_J"] for r in full["train"]])
        rows = []
        for m in range(la.shape[1]):
            a, ca = mean_ci95(la[:, m])
            b, cb = mean_ci95(tr[:, m])
            # the same seed in both (same theta_0 and the same first iterations): the per-seed difference's mean and
            # 95 % CI, in % of |fault-free mean|: whether 5 % can be told apart from 0 with these seeds
            d, cd = mean_ci95(la[:, m] - tr[:, m])
            rows.append([f"J^{m + 1}", f"{a:.3f} ± {ca:.3f}", f"{b:.3f} ± {cb:.3f}", f"{(a - b) / abs(b):+.1%}",
                         f"{d / abs(b):+.1%} ± {cd / abs(b):.1%}", f"{tr[:, m].min():.3f} .. {tr[:, m].max():.3f}"])
        # the runs end at different trade-offs between J^2 and J^3 (section Faults): the mean is the steadier figure
        a, ca = mean_ci95(la.mean(axis=1))
        b, cb = mean_ci95(tr.mean(axis=1))
        d, cd = mean_ci95(la.mean(axis=1) - tr.mean(axis=1))
        rows.append(["mean_m J^m", f"{a:.3f} ± {ca:.3f}", f"{b:.3f} ± {cb:.3f}", f"{(a - b) / abs(b):+.1%}",
                     f"{d / abs(b):+.1%} ± {cd / abs(b):.1%}",
                     f"{tr.mean(axis=1).min():.3f} .. {tr.mean(axis=1).max():.3f}"])
        out.append(md_table(["objective", "launched, 30 % drop, adaptive", "train, fault-free", "change",
                             "change, paired by seed (95 % CI)", "fault-free seed range"], rows))
        dis = [r["lam_i_disagreement_end"] for r in full["launched"]]
        out += ["", "lambda_{i,T} disagreement at the end (max_i ||lambda_i - mean||_1), per seed: "
                + ", ".join(f"{x:.1e}" for x in dis)
                + "; s/iteration per seed: " + ", ".join(f"{r['wall_per_it_median']:.2f}" for r in full["launched"])]
    return "\n".join(out)


def _keep_cases(study: dict, cases: str) -> dict:
    """--cases SCHEDULE:DROP:DELAY_MS,...: the conditions of the rounds study that are one of these cases."""
    try:
        want = {(sc, float(dr), float(dl)) for sc, dr, dl in (c.split(":") for c in cases.split(","))}
    except ValueError:
        fail(PROG, f"--cases {cases!r}: expected SCHEDULE:DROP:DELAY_MS,...")
    out = []
    for c in study["condition"]:
        links = c.get("faults", {}).get("links", {})
        sched = c.get("launch", {}).get("round_schedule", "adaptive")
        drops = links.get("drop", 0.0)
        drops = drops if isinstance(drops, list) else [drops]
        kept = [d for d in drops if (sched, float(d), float(links.get("delay_ms", 0.0))) in want
                and not links.get("jitter_ms")]
        if kept:
            if isinstance(links.get("drop"), list):
                c = {**c, "faults": {**c["faults"], "links": {**links, "drop": kept}}}
            out.append(c)
    if not out:
        fail(PROG, f"--cases {cases!r}: no case of benchmarks/studies/rounds.toml")
    return {**study, "condition": out}


def _merged(base: dict, over: dict) -> dict:
    """base's tables with over's fields set."""
    return {**base, **{k: {**base.get(k, {}), **v} for k, v in over.items()}}


GONE = {"before": "--before REF: the study runner runs this tree's code; run the study in a worktree of REF "
                  "(git worktree add DIR REF; momarl study benchmarks/studies/rounds.toml --out OUT) and render "
                  "each folder with --from",
        "part1_from": "--part1-from: the study folder keeps part 1; run again with the same --out (done cells are "
                      "skipped) or render it with --from DIR",
        "part2_from": "--part2-from: the study folder keeps part 2; --from DIR --full N renders it",
        "part2_add": "--part2-add: a larger --full N with the same --out runs only the new seeds' cells"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--full", type=int, default=0, metavar="SEEDS", help="also full T = 300 runs at 30 %% drop")
    ap.add_argument("--full-first-seed", type=int, default=0, metavar="K", help="part 2's seeds: K .. K + SEEDS - 1")
    ap.add_argument("--T", type=int, default=4, help="iterations per part-1 run (default 4; the slowest cases 2)")
    ap.add_argument("--cases", metavar="LIST",
                    help="part 1 only for these cases, SCHEDULE:DROP:DELAY_MS comma-separated "
                         "(e.g. adaptive:0:0,lockstep:0:0,adaptive:0.3:0); default: the whole table")
    ap.add_argument("--no-shift", action="store_true", help="part 1 without the mid-run delay run")
    ap.add_argument("--workers", type=int, default=None,
                    help="cores' worth of cells at once (default: the CPU count; a launched cell counts N + 1)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="the study folders DIR/rounds, DIR/rounds-full and DIR/rounds-shift (default "
                         "benchmarks/results/studies, --quick benchmarks/results/quick/studies)")
    ap.add_argument("--from", dest="from_", type=Path, default=None, metavar="DIR",
                    help="render from the finished study folders under DIR (with --full: part 2 too); run nothing")
    ap.add_argument("--render-only", type=Path, metavar="JSON")
    for flag in GONE:
        ap.add_argument(f"--{flag.replace('_', '-')}", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    for flag, why in GONE.items():
        if getattr(args, flag) is not None:
            fail(PROG, why)
    if args.render_only:
        data = json.loads(args.render_only.read_text())
        publish_study(NAME, data["quick"], data, render(data))
        return 0
    start = time.perf_counter()
    quick, T = args.quick, (2 if args.quick else args.T)
    base = args.from_ or args.out or (RESULTS / "quick" / "studies" if quick else STUDY_OUT)
    shift_at = QUICK_SHIFT_AT if quick else SHIFT_AT
    if args.from_ is None:
        study = with_overrides(read_study("rounds"), iterations=T)
        if quick:  # N = 4, short: adaptive and lockstep fault-free, adaptive at 30 % drop
            study = _keep_cases({**study, "base": _merged(study.get("base", {}), QUICK_BASE)},
                                "adaptive:0:0,lockstep:0:0,adaptive:0.3:0")
        if args.cases:
            study = _keep_cases(study, args.cases)
        run_study(PROG, study, base / "rounds", args.workers)
        if not args.no_shift and not args.cases:
            extra = ["--agents", "4", "--k-lambda", "2", "--consensus-rounds", "10"] if quick else []
            launched_shift(base, shift_at + 3, SHIFT_MS, shift_at, extra)
        if args.full:
            seeds = range(args.full_first_seed, args.full_first_seed + args.full)
            full = with_overrides(read_study("rounds-full"), seeds=seeds, iterations=3 if quick else None)
            if quick:  # the short setting of part 1
                full["base"] = _merged(full.get("base", {}), QUICK_BASE)
            run_study(PROG, full, base / "rounds-full", args.workers)
    got = read_folders(base, bool(args.full))
    T1 = max((r["T"] for r in got["part1"] if not r.get("shift_ms")), default=T)
    cfg = json.loads((Path(got["part1"][0]["run_dir"]) / "config.json").read_text())
    n = cfg["env"]["n_agents"]
    rounds = 2 + cfg["params"]["k_lambda"] * cfg["params"]["consensus_rounds"]  # neighbour rounds per iteration
    quick = quick or n != 10  # a short setting's block goes to results/quick/
    data = {"quick": quick, "command": command_line(), "machine": machine_info(), "T1": T1,
            "studies": {"rounds": got["study"], "rounds-full": (got["part2"] or {}).get("study")},
            "setting": ("N = 4 ring, K_lambda = 2, L = 10" if n == 4 else
                        "defaults: N = 10 ring, kappa = 1, Algorithm 2, K_lambda = 10, L = 40"),
            "rounds_per_iteration": rounds, "part1": got["part1"], "part2": got["part2"],
            "shift_at": shift_at, "before": None, "total_min": (time.perf_counter() - start) / 60}
    publish_study(NAME, quick, data, render(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
