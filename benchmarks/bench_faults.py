"""Benchmark: the algorithm under injected link faults, Metropolis vs robust ratio consensus, on the study runner.

In-process engine (`momarl train`; the same seeded fault model as `momarl launch`), default setting (N = 10 ring,
kappa = 1, M = 3, T = 300, K_lambda = 10, L = 40; Algorithm 2), drop rates 0 / 10 / 30 / 50 % on every directed
agent-agent link, both consensus protocols, 3 seeds each (the fault realization follows the seed), and ratio
consensus with relay_repeats = 4 at 30 %: the study benchmarks/studies/faults.toml. A second block repeats drop 0
and 30 % with L = 150 rounds (faults-l150.toml). Delays do not change the in-process result as long as they are
below faults.round_timeout_ms (200 ms default): checked bit for bit for 20 and 100 ms at 30 % drop
(faults-delay.toml).

Every number is rendered from the study folders alone (`--from DIR` renders without running anything): final J^m
from each cell's summary.json (study.json; Monte Carlo, 1000 episodes of theta_T to absorption), its change
against the fault-free cells of the same protocol (relative to their mean, and paired by seed), lambda-hat
disagreement max_i ||lambda-hat_i - mean_j lambda-hat_j||_1 per iteration (metrics.jsonl lam_disagreement: median /
fraction above 1e-3 / max over the T iterations and seeds), the same for lambda_{i,T} of update (17) at the end
(the last checkpoint.msgpack), the consensus spread (metrics.jsonl consensus_disagreement), messages lost per agent
and iteration, and the in-process wall time per iteration (metrics.jsonl wall_time, median).

Launched runs (`momarl launch` over Zenoh) under the same faults: benchmarks/bench_rounds.py and studies/drops.toml.

    python -m benchmarks.bench_faults                     # the three studies (about 40 min on 2 shared cores)
    python -m benchmarks.bench_faults --quick             # T = 20, 1 seed, drops 0 / 30 % (smoke test)
    python -m benchmarks.bench_faults --from DIR          # render the tables from finished study folders

The study folders go to benchmarks/results/studies/<study>/ (--quick: benchmarks/results/quick/studies/), or
DIR/<study>/ with --out DIR; running again continues where it stopped. The block is printed and written to
benchmarks/results/bench_faults.md; docs/BENCHMARKS.md is not touched.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, command_line, machine_info, machine_line, md_table, mean_ci95
from benchmarks._study import (
    STUDY_OUT,
    cells,
    fail,
    final_lambda_disagreement,
    load_report,
    metrics,
    publish_study,
    read_study,
    run_dir,
    run_study,
    theta,
    with_overrides,
)

NAME = "bench_faults"
PROG = "bench_faults"
STUDIES = ("faults", "faults-l150", "faults-delay")
PROTOCOLS = ("metropolis", "ratio")
QUICK_DROPS = (0.0, 0.3)
DEFAULT_T = 300


def _drop_of(cond: str) -> float:
    return float(cond.rsplit("-", 1)[1])


def _only_drops(study: dict, drops) -> dict:
    """The study with each condition's list of drops cut to `drops` (conditions left without one dropped)."""
    out = []
    for c in study["condition"]:
        links = c.get("faults", {}).get("links", {})
        if isinstance(links.get("drop"), list):
            kept = [d for d in links["drop"] if d in drops]
            if not kept:
                continue
            c = {**c, "faults": {**c["faults"], "links": {**links, "drop": kept}}}
        out.append(c)
    return {**study, "condition": out}


# ----------------------------------------------------------------------------------------------- reading a folder
def cell_numbers(row: dict, root: Path) -> dict:
    """One cell's figures, from its study.json row and its run directory."""
    rd = run_dir(row, root)
    recs = metrics(rd)
    n = json.loads((rd / "config.json").read_text())["env"]["n_agents"]
    return {"seed": row["seed"], "run_dir": str(rd), "final_J": row["J"],
            "lam_hat_disagreement": [r["lam_disagreement"] for r in recs],
            "consensus_disagreement": [r.get("consensus_disagreement", 0.0) for r in recs],
            "lam_final_disagreement": final_lambda_disagreement(rd),
            "messages_lost_per_agent": float(np.mean([r["messages_lost"] for r in recs]) / n),
            "messages_per_agent": float(np.mean([r["messages_per_agent"] for r in recs])),
            "wall_per_it": float(np.median([r["wall_time"] for r in recs]))}


def read_folders(base: Path) -> dict:
    """{study: {"report": path, "T": .., "seeds": [..], "conditions": {cond: [cell numbers]}}} of the folders."""
    out = {}
    for name in STUDIES:
        root = base / name
        rep = load_report(PROG, root)
        conds = {c: [cell_numbers(r, root) for r in rows] for c, rows in cells(rep).items()}
        T = json.loads((Path(conds[next(iter(conds))][0]["run_dir"]) / "config.json").read_text())["params"][
            "iterations"]
        out[name] = {"folder": str(root), "seeds": rep["seeds"], "T": T, "conditions": conds}
    return out


# ----------------------------------------------------------------------------------------------- the tables
def summarize(study: dict, groups: list[tuple[str, str, str]]) -> tuple[list[list], dict]:
    """groups: (label, condition prefix, fault-free condition). Every drop of the prefix's conditions, against the
    fault-free condition (relative to its mean over seeds, and paired by seed for the mean over objectives)."""
    conds = study["conditions"]
    rows, data = [], {}
    for label, prefix, ref in groups:
        base_cells = {c["seed"]: np.asarray(c["final_J"]) for c in conds[ref]}
        base = np.mean(list(base_cells.values()), axis=0)
        names = [ref] if prefix == ref.rsplit("-", 1)[0] else []
        names += sorted((c for c in conds if c.rsplit("-", 1)[0] == prefix and c != ref), key=_drop_of)
        for cond in names:
            rs = conds[cond]
            drop = _drop_of(cond)
            js = np.array([r["final_J"] for r in rs])
            jm = [mean_ci95(js[:, m]) for m in range(js.shape[1])]
            rel = (js.mean(axis=0) - base) / np.abs(base)
            jbar = js.mean(axis=1)  # mean over the M objectives, per seed (a scalar across Pareto points)
            jbar_m, jbar_h = mean_ci95(jbar)
            paired = [jb - base_cells[r["seed"]].mean() for jb, r in zip(jbar, rs, strict=True)
                      if r["seed"] in base_cells]
            pd_m, pd_h = mean_ci95(paired) if paired else (float("nan"), float("nan"))
            dis = np.array([r["lam_hat_disagreement"] for r in rs])
            cdis = np.array([r["consensus_disagreement"] for r in rs])
            d = {
                "condition": cond, "reference": ref,
                "final_J_mean": js.mean(axis=0).tolist(), "final_J_ci95": [h for _, h in jm],
                "rel_change_vs_fault_free": rel.tolist(),
                "mean_J": jbar_m, "mean_J_ci95": jbar_h,
                "mean_J_rel_change_vs_fault_free": (jbar_m - base.mean()) / abs(base.mean()),
                "mean_J_paired_diff": pd_m, "mean_J_paired_diff_ci95": pd_h,
                "lam_hat_dis_median": float(np.median(dis)), "lam_hat_dis_frac_above_1e-3": float((dis > 1e-3).mean()),
                "lam_hat_dis_max": float(dis.max()), "lam_hat_dis_last50_max": float(dis[:, -50:].max()),
                "consensus_dis_median": float(np.median(cdis)),
                "lam_final_dis_max": float(max(r["lam_final_disagreement"] for r in rs)),
                "messages_lost_per_agent": float(np.mean([r["messages_lost_per_agent"] for r in rs])),
                "messages_per_agent": float(np.mean([r["messages_per_agent"] for r in rs])),
                "wall_per_it": float(np.median([r["wall_per_it"] for r in rs])), "seeds": len(rs),
            }
            data[f"{label}/drop{drop}"] = d

            def pm(m, h, fmt):
                return f"{m:{fmt}} ± {h:{fmt.lstrip('+')}}" if np.isfinite(h) else f"{m:{fmt}}"

            paired_cell = (pm(100 * pd_m / abs(base.mean()), 100 * pd_h / abs(base.mean()), "+.1f") + " %"
                           if cond != ref else "")
            rows.append([label, f"{drop:.0%}", " / ".join(pm(m, h, ".3f") for m, h in jm),
                         " / ".join(f"{x:+.1%}" for x in rel), pm(jbar_m, jbar_h, ".3f"),
                         f"{d['mean_J_rel_change_vs_fault_free']:+.1%}", paired_cell,
                         f"{d['lam_hat_dis_median']:.1e}", f"{d['lam_hat_dis_frac_above_1e-3']:.1%}",
                         f"{d['lam_hat_dis_max']:.2f}", f"{d['lam_final_dis_max']:.1e}",
                         f"{d['consensus_dis_median']:.1e}", f"{d['messages_lost_per_agent']:.0f}",
                         f"{d['wall_per_it']:.3f}"])
    return rows, data


def delay_check(study: dict) -> dict[int, bool]:
    """theta of each delayed cell identical to the undelayed one of its seed."""
    conds = study["conditions"]
    base = {c["seed"]: theta(Path(c["run_dir"])) for c in conds["delay-0"]}
    return {int(_drop_of(name)): all(np.array_equal(theta(Path(c["run_dir"])), base[c["seed"]]) for c in rs)
            for name, rs in conds.items() if name != "delay-0"}


def render(data: dict) -> str:
    main, l150, delay = (data["studies"][n] for n in STUDIES)
    groups = [(p, p, f"{p}-0") for p in PROTOCOLS]
    if any(c.startswith("ratio-relay4-") for c in main["conditions"]):
        groups.append(("ratio, relay_repeats = 4", "ratio-relay4", "ratio-0"))
    rows40, data40 = summarize(main, groups)
    rows150, data150 = summarize(l150, [(p, p, f"{p}-0") for p in PROTOCOLS])
    data["summary_L40"], data["summary_L150"] = data40, data150
    checks = delay_check(delay)
    headers = ["protocol", "drop", "final J^1 / J^2 / J^3 (MC, ± 95% CI over seeds)", "vs fault-free (J^1/J^2/J^3)",
               "mean_m J^m", "vs fault-free", "vs fault-free, paired by seed (± 95% CI)",
               "λ̂ disagr. median", "iterations with λ̂ disagr. > 1e-3", "λ̂ disagr. max", "λ_{i,T} disagr. (17)",
               "consensus rel. spread median", "messages lost / agent / it", "wall s / it (in-process)"]
    r30 = data40.get("ratio/drop0.3", {})
    r30_150 = data150.get("ratio/drop0.3", {})
    folders = ", ".join(f"`{s['folder']}`" for s in data["studies"].values())
    md = "\n".join([
        f"Command: `{data['command']}` (total {data['total_s'] / 60:.1f} min); the cells are the study folders "
        f"{folders} (benchmarks/studies/{{faults,faults-l150,faults-delay}}.toml; `--from` renders this block "
        "from them)",
        "",
        machine_line(data["machine"]),
        "",
        f"**In-process engine**, default setting (N = 10 ring, kappa = 1, Algorithm 2 with K_lambda = 10, "
        f"T = {main['T']}), drop probability on every directed agent-agent link, seeds {main['seeds']} (fault seed "
        "= run seed), final J^m from each cell's summary.json (Monte Carlo episodes of θ_T). λ̂ disagreement = "
        "max_i ‖λ̂_i − mean_j λ̂_j‖₁ (metrics.jsonl lam_disagreement) over all T iterations and seeds; λ_{i,T} = "
        "the agents' λ of update (17) at the end (the cell's last checkpoint); consensus rel. spread = "
        "metrics.jsonl consensus_disagreement (relative spread between agents of the averaged y of the last "
        "Frank-Wolfe step); mean_m J^m = the average of the three objectives (per seed; the runs end at different "
        "Pareto trade-offs between J^2 and J^3, so a single objective varies much more across seeds); paired by "
        "seed: the mean over seeds of mean_m J^m minus the fault-free cell of the same seed, in % of the "
        "fault-free mean.",
        "",
        "L = 40 consensus rounds (the default):",
        "",
        md_table(headers, rows40),
        "",
        f"L = 150 consensus rounds (seeds {l150['seeds']}, T = {l150['T']}):",
        "",
        md_table(headers, rows150),
        "",
        f"Target check (ratio consensus, 30 % drop): λ̂ disagreement median {r30.get('lam_hat_dis_median', 0):.1e}, "
        f"max {r30.get('lam_hat_dis_max', 0):.2f}, λ_{{i,T}} disagreement {r30.get('lam_final_dis_max', 0):.1e}; "
        f"J change vs fault-free {', '.join(f'{x:+.1%}' for x in r30.get('rel_change_vs_fault_free', []))} "
        f"(mean over objectives {r30.get('mean_J_rel_change_vs_fault_free', 0):+.1%}). "
        f"With L = 150: λ̂ max {r30_150.get('lam_hat_dis_max', 0):.2e}, λ_{{i,T}} "
        f"{r30_150.get('lam_final_dis_max', 0):.1e}, J change "
        f"{', '.join(f'{x:+.1%}' for x in r30_150.get('rel_change_vs_fault_free', []))}.",
        "",
        f"Delays in the in-process engine: with 30 % drop, ratio consensus, {delay['T']} iterations, θ with every "
        "message delayed by "
        + "; by ".join(f"{d} ms identical to no delay: **{ok}**" for d, ok in sorted(checks.items()))
        + " (below round_timeout_ms = 200; a copy later than that would be missing).",
    ])
    return md


# ----------------------------------------------------------------------------------------------- command line
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="T = 20, 1 seed, drops 0 / 30 %%")
    ap.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 of the L = 40 block (default: the "
                                                            "study file's, 3)")
    ap.add_argument("--seeds-l150", type=int, default=None, help="seeds of the L = 150 block (default: the study "
                                                                 "file's, 3)")
    ap.add_argument("--iterations", type=int, default=None, metavar="T",
                    help="T of the L = 40 and L = 150 cells (default 300, --quick 20)")
    ap.add_argument("--workers", type=int, default=2, help="cores' worth of cells at once (default 2)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="the study folders DIR/faults, DIR/faults-l150, DIR/faults-delay (default "
                         "benchmarks/results/studies, --quick benchmarks/results/quick/studies)")
    ap.add_argument("--from", dest="from_", type=Path, default=None, metavar="DIR",
                    help="render from the finished study folders under DIR; run nothing")
    ap.add_argument("--render-only", type=Path, metavar="JSON",
                    help="re-render the tables from a results file of this benchmark (no measurement)")
    args = ap.parse_args()
    if args.render_only:
        data = json.loads(args.render_only.read_text())
        if "studies" not in data:
            fail(PROG, f"{args.render_only} is a results file of the in-process loop this benchmark no longer has; "
                       "rerun the study: python -m benchmarks.bench_faults (or --from DIR of finished study folders)")
        publish_study(NAME, data["quick"], data, render(data))
        return 0
    quick = args.quick
    start = time.perf_counter()
    if args.from_ is not None:
        base = args.from_
    else:
        base = args.out or (RESULTS / "quick" / "studies" if quick else STUDY_OUT)
        T = args.iterations or (20 if quick else None)
        n40 = 1 if quick and args.seeds is None else args.seeds
        n150 = 1 if quick and args.seeds_l150 is None else args.seeds_l150
        for name, n in (("faults", n40), ("faults-l150", n150), ("faults-delay", None)):
            study = read_study(name)
            if quick:
                study = _only_drops(study, QUICK_DROPS)
            study = with_overrides(study, seeds=None if n is None else range(n),
                                   iterations=None if name == "faults-delay" else T)
            run_study(PROG, study, base / name, args.workers)
    studies = read_folders(base)
    quick = quick or studies["faults"]["T"] != DEFAULT_T  # a short grid's block goes to results/quick/
    data = {"machine": machine_info(), "command": command_line(), "quick": quick,
            "studies": studies, "total_s": time.perf_counter() - start}
    publish_study(NAME, quick, data, render(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
