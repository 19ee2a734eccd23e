"""Benchmark: the study runner (`momarl study`, launch.study) on an in-process study.

One study of K in-process cells (the default setting N = 10 ring, kappa = 1, M = 3, T iterations each, K seeds)
runs with --workers 1 and --workers 2, taking turns ROUNDS times, each into a fresh temporary folder. Reported:
the study's wall time (cells and report), cells per hour, the ratio workers 2 / workers 1; and the runner's own
cost per cell: the --workers 1 study's wall time minus the same K trainings run by `launch.run.train` in this
process (one after the other, the same configs, the same final evaluation), over K. That cost (a Python start and
the imports of each cell's process, state.json, the report; the report alone is timed by --report-only) is then
set against a default cell (T = 300),
whose duration is T_default x the measured s/iteration of the cells + their final evaluation.

Writes nothing outside its temporary folders (no docs/ block); prints a markdown block.

    python -m benchmarks.bench_study                  # K = 4 cells of T = 10, 2 rounds
    python -m benchmarks.bench_study --cells 2 --iterations 3 --rounds 1   # smoke test
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import command_line, machine_info, machine_line, md_table

DEFAULT_T = 300


def study_text(cells: int, iterations: int, eval_episodes: int) -> str:
    return (f'name = "bench"\nseeds = {list(range(cells))}\neval_episodes = {eval_episodes}\n'
            f'[base.params]\niterations = {iterations}\n[[condition]]\nname = "c"\n')


def run_study(path: Path, workers: int) -> tuple[float, Path]:
    from momarl.launch.cli import main

    out = Path(tempfile.mkdtemp(prefix="h30-bench-study-"))
    t0 = time.perf_counter()
    rc = main(["study", str(path), "--out", str(out / "s"), "--workers", str(workers), "--no-progress"])
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"study failed (exit {rc}); see {out}")
    return wall, out / "s"


def in_process(path: Path) -> tuple[float, float]:
    """The same cells through launch.run.train in this process: (total wall, mean training s/iteration)."""
    from momarl.launch.run import train
    from momarl.launch.study import cells_of, load_study

    study = load_study(path)
    tmp = Path(tempfile.mkdtemp(prefix="h30-bench-train-"))
    t0 = time.perf_counter()
    per_it = []
    for cell in cells_of(study, tmp):
        s = train(cell.config, eval_episodes=cell.eval_episodes, log=lambda *a, **k: None)
        per_it.append(s["wall_time_per_iteration_s"])
    return time.perf_counter() - t0, sum(per_it) / len(per_it)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", type=int, default=4, help="K: cells (seeds) of the study (default 4)")
    ap.add_argument("--iterations", type=int, default=10, help="T of each cell (default 10)")
    ap.add_argument("--eval-episodes", type=int, default=500, help="final evaluation episodes (default 500)")
    ap.add_argument("--rounds", type=int, default=2, help="workers 1 / 2 / in-process turns (default 2)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="h30-bench-"))
    path = tmp / "bench.toml"
    path.write_text(study_text(args.cells, args.iterations, args.eval_episodes))
    w1, w2, inproc, per_it, eval_s, report = [], [], [], [], [], []
    from momarl.launch.cli import main as momarl

    for r in range(args.rounds):
        a, folder = run_study(path, 1)
        t0 = time.perf_counter()
        momarl(["study", str(path), "--out", str(folder), "--report-only"])
        report.append(time.perf_counter() - t0)
        b, _ = run_study(path, 2)
        c, s_it = in_process(path)
        w1.append(a)
        w2.append(b)
        inproc.append(c)
        per_it.append(s_it)
        eval_s.append(c / args.cells - s_it * args.iterations)  # a cell's time outside its training loop
        print(f"round {r + 1}: workers 1 {a:.1f} s, workers 2 {b:.1f} s, in-process {c:.1f} s", flush=True)
    k = args.cells
    rows = []
    for r in range(args.rounds):
        overhead = (w1[r] - inproc[r]) / k
        per_cell = (w1[r] - inproc[r] - report[r]) / k
        default_cell = per_it[r] * DEFAULT_T + eval_s[r]
        rows.append([r + 1, f"{w1[r]:.1f}", f"{w2[r]:.1f}", f"{3600 * k / w1[r]:.0f}", f"{3600 * k / w2[r]:.0f}",
                     f"{w1[r] / w2[r]:.2f}x", f"{inproc[r]:.1f}", f"{report[r]:.1f}", f"{overhead:.2f}",
                     f"{per_cell:.2f}", f"{default_cell:.0f}", f"{100 * overhead / default_cell:.1f} %"])
    info = machine_info()
    md = "\n".join([
        "### The study runner: workers 2 vs 1, and its own cost per cell (`benchmarks/bench_study.py`)", "",
        f"`{command_line()}`", "", machine_line(info), "",
        f"An in-process study of K = {k} cells (default setting N = 10, T = {args.iterations}, "
        f"{args.eval_episodes} evaluation episodes); each round runs it with --workers 1, with --workers 2 and the "
        "same K trainings by `momarl.launch.run.train` in the benchmark's process, one after the other.", "",
        md_table(["round", "workers 1 (s)", "workers 2 (s)", "cells/h w1", "cells/h w2", "w2 / w1",
                  "in-process K trainings (s)", "report alone (s)", "runner cost per cell (s)",
                  "of it: the cell's process (s)", f"default cell T = {DEFAULT_T} (s)", "cost / default cell"], rows),
        "", "Runner cost per cell = (workers 1 wall - in-process wall) / K, the report included; the cell's process: "
            "the same without the report (which a study writes once, whatever K)."])
    print(md)
    print(json.dumps({"w1": w1, "w2": w2, "inproc": inproc, "report": report, "per_it": per_it, "eval_s": eval_s}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
