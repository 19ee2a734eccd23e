"""Benchmark: launched runs under link faults, the adaptive round schedule against lockstep (issue 10).

Default setting (N = 10 ring, kappa = 1, Algorithm 2 with K_lambda = 10, L = 40: 402 neighbour rounds and 21 env
steps per iteration), `momarl launch` on this machine (one process per agent + the env server over Zenoh, loopback),
faults on every agent-agent link. Measured side by side in one run:

1. s/iteration (metrics.jsonl wall_time, the slowest agent's; median over iterations 2..T, the first includes the
   start-up) for drops 0 / 10 / 30 / 50 % and fixed delays 20 / 100 ms, with --round-schedule adaptive, and for
   lockstep at drop 0, 30 % (slot = faults.round_timeout_ms = 200 ms, the default) and delay 20 ms; a delay that
   appears in mid-run (0, then 20 ms from iteration SHIFT_AT on, set by `momarl fault --delay 20ms --at SHIFT_AT`
   while the run goes on; s/iteration = median over the iterations from the one it took effect in), where the
   deadlines must follow a growing delay; and a jitter of U(0, 10 ms) per message, where they must not chase it.
   Also the lambda-hat disagreement and the values the agents had to do without. With --before REF, every case
   also runs the code of commit REF (a temporary git worktree), the two taking turns.
2. --full SEEDS: full T = 300 launched runs at 30 % drop (adaptive) for SEEDS seeds, against fault-free in-process
   runs of the same seeds (`momarl train`, which a fault-free lockstep launch equals bit for bit): final J^m
   (Monte Carlo of theta_T), its change per objective, and lambda_{i,T} disagreement.

    python -m benchmarks.bench_rounds                 # part 1 (about 10 min on 2 cores)
    python -m benchmarks.bench_rounds --full 3        # and part 2 (about 35 min more)
    python -m benchmarks.bench_rounds --quick         # smoke test: N = 4, short setting
    python -m benchmarks.bench_rounds --before REF    # part 1, side by side with the code of commit REF

--part1-from / --part2-from JSON take that part from an earlier results file (its command and machine are shown).
--full N --full-first-seed K --part2-add JSON: part 2 for seeds K .. K + N - 1, shown together with the (other) seeds
of an earlier results file's part 2; each seed's launched and train runs come from the same run, whose command and
machine are shown with its seeds.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import (
    ROOT,
    command_line,
    machine_info,
    machine_line,
    md_table,
    mean_ci95,
    publish,
    worktree_of,
)
from benchmarks.processes import LaunchedRun

NAME = "bench_rounds"
SHIFT_AT = 4  # the mid-run delay applies from this iteration (set once the agents are ready; --quick: QUICK_SHIFT_AT)
QUICK_SHIFT_AT = 6  # its iterations take 0.1 s


def launched(tmp: Path, name: str, schedule: str, T: int, drop: float = 0.0, delay_ms: float = 0.0, seed: int = 0,
             extra: list[str] | None = None, shift_ms: float = 0.0, shift_at: int = SHIFT_AT,
             tree: Path | None = None, jitter_ms: float = 0.0) -> dict:
    """One `momarl launch` run (from `tree`'s code if given); shift_ms: a delay set by `momarl fault` from iteration
    shift_at (the iteration it took effect in is read from the run's fault history)."""
    out = tmp / "runs"
    args = ["--iterations", str(T), "--seed", str(seed), "--out", str(out), "--run-name", name, "--no-progress",
            "--eval-episodes", "1000", "--round-schedule", schedule, *(extra or [])]
    if drop:
        args += ["--drop", str(drop)]
    if delay_ms:
        args += ["--delay", f"{delay_ms}ms"]
    if jitter_ms:
        args += ["--jitter", f"{jitter_ms}ms"]
    if shift_ms:  # `momarl fault` in this process, warmed up: a new one starts too slowly beside 11 busy ones
        from momarl.agent_node.config import load_config
        from momarl.launch.cli import build_parser
        from momarl.launch.cli import main as momarl

        build_parser()
        load_config(None, {})
    t0 = time.perf_counter()
    with LaunchedRun(args, out / name, cwd=tree) as run:
        if shift_ms:
            run.wait_ready(timeout=600)
            if momarl(["fault", str(out / name), "--delay", f"{shift_ms}ms", "--at", str(shift_at)]) != 0:
                raise RuntimeError(f"momarl fault {out / name} failed")
        rc = run.wait(timeout=7200)
        if rc != 0:
            raise RuntimeError(f"launch {name} failed:\n{run.output()[-3000:]}")
    run_dir = out / name
    metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    net = [json.loads(x) for x in (run_dir / "net_metrics.jsonl").read_text().splitlines()]
    summary = json.loads((run_dir / "summary.json").read_text())
    n = json.loads((run_dir / "config.json").read_text())["env"]["n_agents"]
    reports = [json.loads(x) for i in range(n) for x in (run_dir / "agents" / f"agent_{i}.jsonl").read_text()
               .splitlines()]
    last = [r for r in reports if r.get("t") == T and not r.get("skipped")]
    totals = [json.loads((run_dir / "agents" / f"agent_{i}.summary.json").read_text())["counters"] for i in range(n)]
    lam = np.array([r["lam"] for r in last]) if last else np.zeros((1, 3))
    walls = [m["wall_time"] for m in metrics]
    applied = None
    if shift_ms:  # the iteration the agents applied it from (faults.jsonl: one event per override)
        events = [json.loads(x) for x in (run_dir / "faults.jsonl").read_text().splitlines()]
        applied = min(e["t"] for e in events if e.get("event") == "fault_override")
    first = applied - 1 if shift_ms else 1  # the iterations measured: 2..T, or those from the change on
    steady = walls[first:] if len(walls) > first else walls
    kept = metrics[first:] if shift_ms else metrics
    return {"name": name, "schedule": schedule, "drop": drop, "delay_ms": delay_ms, "shift_ms": shift_ms,
            "jitter_ms": jitter_ms,
            "shift_applied_at": applied,
            "seed": seed, "T": T, "wall_per_it": walls, "wall_per_it_median": float(np.median(steady)),
            "lam_hat_disagreement": [m["lam_disagreement"] for m in kept],
            "values_missing_per_it": float(np.mean([m["values_missing"] for m in kept])),
            "round_deadline_misses_per_it": float(np.mean([n["round_deadline_misses"] for n in net])),
            # over the whole run, all agents: late messages kept, and those whose one-way delay moved a deadline
            "late_received": sum(c.get("late_received", 0) for c in totals),
            "deadline_shifts": sum(c.get("deadline_shifts", 0) for c in totals),
            "final_J": summary["final_J"], "final_J_se": summary["final_J_se"],
            "lam_i_disagreement_end": float(np.abs(lam - lam.mean(axis=0)).sum(axis=1).max()),
            "launch_total_s": time.perf_counter() - t0}


def trained(tmp: Path, seed: int, T: int, extra: dict | None = None) -> dict:
    from momarl.agent_node.config import load_config
    from momarl.launch.run import train

    cfg = load_config(None, {"seed": seed, "out": tmp / "train", "run_name": f"train-s{seed}", "progress": False,
                             "params": {"iterations": T, **(extra or {})}})
    s = train(cfg, eval_episodes=1000, log=lambda *a: None)
    return {"seed": seed, "final_J": s["final_J"], "final_J_se": s["final_J_se"]}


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--full", type=int, default=0, metavar="SEEDS", help="also full T = 300 runs at 30 %% drop")
    ap.add_argument("--full-first-seed", type=int, default=0, metavar="K", help="part 2's seeds: K .. K + SEEDS - 1")
    ap.add_argument("--T", type=int, default=4, help="iterations per part-1 run (default 4)")
    ap.add_argument("--before", metavar="REF", help="part 1 also with the code of commit REF, side by side")
    ap.add_argument("--cases", metavar="LIST",
                    help="part 1 only for these cases, SCHEDULE:DROP:DELAY_MS comma-separated "
                         "(e.g. adaptive:0:0,lockstep:0:0,adaptive:0.3:0); default: the whole table")
    ap.add_argument("--render-only", type=Path, metavar="JSON")
    ap.add_argument("--part1-from", type=Path, metavar="JSON",
                    help="take part 1 from an earlier results file (measured then) and run part 2 only")
    ap.add_argument("--part2-add", type=Path, metavar="JSON",
                    help="part 2: this run's seeds and those of an earlier results file (other seeds), together")
    ap.add_argument("--part2-from", type=Path, metavar="JSON",
                    help="take part 2 (the full runs) from an earlier results file (measured then) and run part 1")
    args = ap.parse_args()
    if args.render_only:
        data = json.loads(args.render_only.read_text())
        publish(NAME, data["quick"], data, render(data))
        return 0
    start = time.perf_counter()
    quick, T = args.quick, (2 if args.quick else args.T)
    extra = ["--agents", "4", "--k-lambda", "2", "--consensus-rounds", "10"] if quick else []
    rounds = 2 + (2 * 10 if quick else 10 * 40)
    with tempfile.TemporaryDirectory(prefix="bench_rounds-") as d:
        tmp = Path(d)
        # (schedule, drop, fixed delay ms, mid-run delay ms, jitter ms)
        cases = [("adaptive", 0.0, 0, 0, 0), ("lockstep", 0.0, 0, 0, 0), ("adaptive", 0.1, 0, 0, 0),
                 ("adaptive", 0.3, 0, 0, 0), ("adaptive", 0.5, 0, 0, 0), ("adaptive", 0.0, 20, 0, 0),
                 ("adaptive", 0.0, 100, 0, 0), ("adaptive", 0.0, 0, 20, 0), ("adaptive", 0.0, 0, 0, 10),
                 ("lockstep", 0.0, 20, 0, 0), ("lockstep", 0.3, 0, 0, 0)]
        if quick:
            cases = [("adaptive", 0.0, 0, 0, 0), ("lockstep", 0.0, 0, 0, 0), ("adaptive", 0.3, 0, 0, 0),
                     ("adaptive", 0.0, 0, 20, 0), ("adaptive", 0.0, 0, 0, 10)]
        if args.cases:
            try:
                cases = [(sc, float(dr), float(dl), 0, 0)
                         for sc, dr, dl in (c.split(":") for c in args.cases.split(","))]
            except ValueError:
                raise SystemExit(f"bench_rounds: --cases {args.cases!r}: expected SCHEDULE:DROP:DELAY_MS,...") from None
        part1 = []
        if args.part1_from:
            earlier = json.loads(args.part1_from.read_text())
            part1, T = earlier["part1"], earlier["T1"]
            cases = []
        trees: list[tuple[str | None, Path | None]] = [(None, None)]
        before = earlier.get("before") if args.part1_from else None
        with contextlib.ExitStack() as stack:
            if args.before and cases:
                before = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.before], check=True,
                                        capture_output=True, text=True).stdout.strip()
                trees = [("before", stack.enter_context(worktree_of(args.before, tmp / "before"))), ("after", None)]
            for k, (schedule, drop, delay, shift, jitter) in enumerate(cases):
                t_run = 2 if (schedule == "lockstep" and drop) or delay >= 100 else T  # the slow ones: fewer
                shift_at = QUICK_SHIFT_AT if quick else SHIFT_AT
                if shift:
                    t_run = shift_at + 3
                for code, tree in (trees if k % 2 == 0 else trees[::-1]):
                    r = launched(tmp, f"{code or 'run'}-{schedule}-d{drop}-l{delay}-s{shift}-j{jitter}", schedule,
                                 t_run, drop, delay, extra=extra, shift_ms=shift, shift_at=shift_at, tree=tree,
                                 jitter_ms=jitter)
                    r["code"] = code
                    print(f"{code or '':6s} {schedule:9s} drop {drop:.0%} delay {delay} ms shift {shift} ms jitter "
                          f"{jitter} ms: {r['wall_per_it_median']:.2f} s/it", flush=True)
                    part1.append(r)
        part2 = None
        if args.part2_from:
            later = json.loads(args.part2_from.read_text())
            part2 = later["part2"]
        elif args.full:
            seeds = list(range(args.full_first_seed, args.full_first_seed + args.full))
            part2 = {"launched": [launched(tmp, f"full-s{s}", "adaptive", 300, 0.3, seed=s) for s in seeds],
                     "train": [trained(tmp, s, 300) for s in seeds]}
    machine = machine_info()
    sources = None  # part 2 from more than one run: which seeds each measured, with its command and machine
    if part2 is not None and args.part2_add:
        added = json.loads(args.part2_add.read_text())
        old = added["part2"]
        if {r["seed"] for r in old["launched"]} & {r["seed"] for r in part2["launched"]}:
            raise SystemExit("bench_rounds: --part2-add holds some of this run's seeds")
        sources = added.get("part2_sources") or [{
            "seeds": [r["seed"] for r in old["launched"]],
            **(added.get("part2_from") or {"command": added["command"], "machine": added["machine"]})}]
        sources = [*sources, {"seeds": [r["seed"] for r in part2["launched"]], "command": command_line(),
                              "machine": machine}]
        part2 = {k: old[k] + part2[k] for k in ("launched", "train")}
    data = {"quick": quick, "command": command_line(), "machine": machine, "T1": T,
            "part1_from": None if not args.part1_from else {"command": earlier["command"],
                                                            "machine": earlier["machine"]},
            # where part 2 was measured: the file's own run, or where that file had it from
            "part2_from": None if not args.part2_from else (
                later.get("part2_from") or {"command": later["command"], "machine": later["machine"]}),
            "setting": ("N = 4 ring, K_lambda = 2, L = 10" if quick else
                        "defaults: N = 10 ring, kappa = 1, Algorithm 2, K_lambda = 10, L = 40"),
            "rounds_per_iteration": rounds, "part1": part1, "part2": part2, "part2_sources": sources,
            "shift_at": QUICK_SHIFT_AT if quick else SHIFT_AT, "before": before,
            "total_min": (time.perf_counter() - start) / 60}
    publish(NAME, quick, data, render(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
