"""The baseline on equal terms: each algorithm at its own best eta_theta, with the trust region on both and off on
both (N = 10 ring, RunConfig defaults otherwise; bench_paper's training and Monte Carlo evaluation).

For every (algorithm, trust region) pair: eta_theta over the grid on the selection seeds, the best (mean over
objectives of final J) rerun on the report seeds. Runs go to benchmarks/results/paper/runs/fair/ (git-ignored) and
are reused with --reuse. Results: benchmarks/results/bench_fair.{json,md} (no docs/ block is written).

    nice -n 10 python -m benchmarks.bench_fair --algorithms centralized --eta-grid 0.5,1,2,5 --reuse
    nice -n 10 python -m benchmarks.bench_fair --algorithms distributed,centralized --eta-grid 5,20 --reuse
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import stats

from benchmarks._common import (
    RESULTS,
    command_line,
    fmt_ci,
    machine_info,
    machine_line,
    md_table,
    mean_ci95,
    write_results,
)
from benchmarks.bench_paper import grid_cell, parse_floats, parse_ints, run_one
from momarl.coordinator_free.params import AlgorithmParams

NAME = "bench_fair"


def run_cell(alg: str, kl: str, eta: float, seeds: list[int], iterations: int, episodes: int, reuse: bool) -> dict:
    max_kl = "off" if kl == "off" else 0.2
    params = AlgorithmParams(iterations=iterations, eta_theta=eta, max_policy_kl=max_kl)
    runs_dir = RESULTS / "paper" / "runs" / "fair" / f"tr_{kl}" / f"eta_{eta:g}"
    runs_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    for s in seeds:
        r = run_one(alg, s, params, runs_dir, episodes, reuse=reuse)
        took = "reused" if r["reused"] else f"{r['train_call_s']:.0f} s"
        print(f"[{alg}, trust region {kl}, eta {eta:g}] seed {s}: final J "
              f"{[round(x, 3) for x in r['summary']['final_J']]} ({took})", flush=True)
        runs.append(r)
    return grid_cell(runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--algorithms", default="centralized", help="comma list of distributed, centralized")
    ap.add_argument("--trust-region", default="on,off", help="comma list of on, off")
    ap.add_argument("--eta-grid", default="0.5,1,2,5,20")
    ap.add_argument("--select-seeds", default="100,101,102")
    ap.add_argument("--report-seeds", default="0,1,2,3,4")
    ap.add_argument("--iterations", type=int, default=AlgorithmParams().iterations)
    ap.add_argument("--eval-episodes", type=int, default=2000)
    ap.add_argument("--reuse", action="store_true", help="read complete earlier runs of the same config")
    args = ap.parse_args()
    algs = [a for a in args.algorithms.split(",") if a]
    krs = [k for k in args.trust_region.split(",") if k]
    grid, sel, rep = parse_floats(args.eta_grid), parse_ints(args.select_seeds), parse_ints(args.report_seeds)
    start = time.perf_counter()
    data: dict = {"command": command_line(), "machine": machine_info(), "grid": grid, "select_seeds": sel,
                  "report_seeds": rep, "cells": {}}
    rows, best_rows = [], []
    for alg in algs:
        for kl in krs:
            cells = {eta: run_cell(alg, kl, eta, sel, args.iterations, args.eval_episodes, args.reuse) for eta in grid}
            best = max(grid, key=lambda e: cells[e]["mean_over_objectives_ci95"][0])
            report = run_cell(alg, kl, best, rep, args.iterations, args.eval_episodes, args.reuse)
            data["cells"][f"{alg}/{kl}"] = {"selection": {f"{e:g}": c for e, c in cells.items()}, "best": best,
                                           "report": report}
            for e, c in cells.items():
                rows.append([alg, kl, f"{e:g}" + (" **(chosen)**" if e == best else ""),
                             *[fmt_ci(*x) for x in c["final_J_mean_ci95"]], fmt_ci(*c["mean_over_objectives_ci95"]),
                             f"{c['deterministic_final_policy_seeds']}/{len(c['seeds'])}"])
            best_rows.append([alg, kl, f"{best:g}", *[fmt_ci(*x) for x in report["final_J_mean_ci95"]],
                              fmt_ci(*report["mean_over_objectives_ci95"]),
                              f"{report['deterministic_final_policy_seeds']}/{len(report['seeds'])}"])
    js = ["J^1", "J^2", "J^3"]
    paired_rows = []
    for kl in krs:  # distributed - centralized, each at its own best, paired by report seed
        d, c = data["cells"].get(f"distributed/{kl}"), data["cells"].get(f"centralized/{kl}")
        if d and c and d["report"]["seeds"] == c["report"]["seeds"]:
            diff = np.array(d["report"]["final_J_per_seed"]) - np.array(c["report"]["final_J_per_seed"])
            diff = np.c_[diff, diff.mean(axis=1)]
            cols = [mean_ci95(diff[:, k]) + (float(stats.ttest_1samp(diff[:, k], 0.0).pvalue),)
                    for k in range(diff.shape[1])]
            data["cells"][f"paired/{kl}"] = {"diff_mean_ci95_p": cols}
            paired_rows.append([kl, f"{d['best']:g} − {c['best']:g}",
                                *[f"{m:+.3f} ± {h:.3f} (p = {pv:.2g})" for m, h, pv in cols]])
    md = "\n".join([
        f"Command: `{data['command']}` ({(time.perf_counter() - start) / 60:.1f} min)", "",
        machine_line(data["machine"]), "",
        f"N = 10 ring, RunConfig defaults, T = {args.iterations}; trust region on = max_policy_kl 0.2 (each agent's "
        f"block, both algorithms), off = the plain update (18). Final J: Monte Carlo of theta_T, {args.eval_episodes} "
        f"episodes; ± = 95% Student-t CI over seeds.", "",
        f"Selection on seeds {sel}:", "",
        md_table(["algorithm", "trust region", "eta_theta", *js, "mean over objectives", "deterministic final policy"],
                 rows), "",
        f"Each at its own best, seeds {rep}:", "",
        md_table(["algorithm", "trust region", "eta_theta", *js, "mean over objectives", "deterministic final policy"],
                 best_rows),
        *(["", f"Distributed − centralized, each at its own best, paired by seed ({rep}; paired t, 95% CI):", "",
           md_table(["trust region", "eta_theta", *js, "mean over objectives"], paired_rows)] if paired_rows else []),
    ])
    print(md)
    write_results(NAME, False, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
