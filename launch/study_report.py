"""The report of a study (launch.study): DIR/study.json, study.csv, summary.md, curves.png and comparison.png.

Per cell (study.csv, one row each): J1..JM = its summary.json final_J (Monte Carlo of the final policy), J1_se..
their standard errors, J1_exact.. the exact J^m where N <= 4 (coordinator_free.exact through
launch.evaluate.exact_evaluation, cached in cells/<cell>.exact.json), the mean over objectives and the worst
objective of final_J, the agents' disagreement on lambda at the end (the last metrics.jsonl line's lam_spread: max_i
||lambda_{i,T} - mean_j lambda_{j,T}||_1 of the weights of update (17)) and on lambda-hat (its lam_disagreement: the
agents' Frank-Wolfe vertices of that iteration), s/iteration (summary.json
wall_time_per_iteration_s), messages lost and values missing (metrics.jsonl messages_lost and values_missing
summed over iterations: messages the fault model dropped, partitioned or made late; neighbour values an agent had
to do without at a round deadline).

Per condition, over its seeds with a finished cell: the mean and the 95 % interval half-width (Student t, n - 1
degrees of freedom) of each J^m, of the mean over objectives and of the worst objective; the hypervolume of its
end points (launch.pareto.hypervolume, reference point each objective's stay-forever value as `momarl front`).
Against the baseline, paired by seed (the seeds both have finished): the mean difference condition - baseline and
its 95 % interval half-width; in % of the baseline's mean; whether the interval excludes 0 (resolved); and how
many paired seeds a difference of 5 % of the baseline would need at the measured spread of the differences
(two-sided test at 5 %, power 80 %: n = ((z_0.975 + z_0.8) sd / (0.05 |baseline|))^2). Every number is
recomputable from the cells' summary.json (the exact J^m and the metrics.jsonl columns aside, from their files).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime.config import UserError, load_config
from momarl.agent_node.runtime.rundir import RunDir, atomic_write, atomic_write_json, read_jsonl

from .study import Runner, RunnerOptions, Study, StudyDir, cells_of, conditions_baseline_first, load_study

EXACT_MAX_AGENTS = 4
RESOLVE_PCT = 5.0
REFRESH_S = 60.0  # the report is rewritten at most this often while a study runs
POWER_Z = 1.959963984540054 + 0.8416212335729143  # z_0.975 + z_0.8


# ----------------------------------------------------------------------------------------------- statistics
def t975(df: int) -> float:
    from scipy.stats import t

    return float(t.ppf(0.975, df))


def mean_ci(x) -> dict:
    """{"mean", "ci95" (half-width; None for fewer than 2 values), "n", "sd"}."""
    x = np.asarray(x, dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci95": None, "n": 0, "sd": None}
    sd = float(x.std(ddof=1)) if n > 1 else None
    ci = t975(n - 1) * sd / math.sqrt(n) if n > 1 else None
    return {"mean": float(x.mean()), "ci95": ci, "n": n, "sd": sd}


def seeds_needed(sd: float | None, base_mean: float | None, pct: float = RESOLVE_PCT) -> int | None:
    """Paired seeds for a pct % difference at spread sd (two-sided 5 %, power 80 %); None if not computable."""
    if sd is None or base_mean is None or base_mean == 0:
        return None
    delta = pct / 100.0 * abs(base_mean)
    return max(2, math.ceil((POWER_Z * sd / delta) ** 2))


def paired(cond: dict[int, float], base: dict[int, float]) -> dict:
    """cond - base over the seeds both have: mean, ci95, pct (of the baseline's mean on those seeds), resolved,
    seeds_for_5pct."""
    seeds = sorted(set(cond) & set(base))
    d = [cond[s] - base[s] for s in seeds]
    st = mean_ci(d)
    b = float(np.mean([base[s] for s in seeds])) if seeds else None
    pct = None if st["mean"] is None or not b else 100.0 * st["mean"] / abs(b)
    resolved = None if st["ci95"] is None else bool(abs(st["mean"]) > st["ci95"])
    return {"seeds": seeds, "diff": st["mean"], "ci95": st["ci95"], "pct": pct, "resolved": resolved,
            "seeds_for_5pct": seeds_needed(st["sd"], b)}


# ----------------------------------------------------------------------------------------------- cells
def _exact_j(d: StudyDir, name: str, env, run_dir: Path) -> list[float] | None:
    cache = d.spec(name).with_suffix(".exact.json")
    policy = RunDir(run_dir).policy
    try:
        cached = json.loads(cache.read_text())
        if cached.get("policy_mtime_ns") == policy.stat().st_mtime_ns:
            return cached["J"]
    except (OSError, ValueError, KeyError):
        pass
    from .evaluate import exact_evaluation

    with np.load(policy, allow_pickle=False) as z:
        theta = np.asarray(z["theta"], dtype=np.float64)
    j = [float(x) for x in exact_evaluation(env, theta)["J"]]
    atomic_write_json(cache, {"J": j, "policy_mtime_ns": policy.stat().st_mtime_ns})
    return j


def collect(study: Study, root: Path, exact: bool = True) -> list[dict]:
    """One row per cell of the study (its state from state.json; the numbers of a finished one)."""
    from momarl.env_server.factory import build_env

    d = StudyDir(Path(root))
    try:
        states = json.loads(d.state.read_text()).get("cells", {})
    except (OSError, ValueError, AttributeError):
        states = {}
    rows = []
    rank = {c.name: i for i, c in enumerate(conditions_baseline_first(study))}
    for cell in sorted(cells_of(study, d.root), key=lambda c: rank[c.condition]):  # the tables: condition by condition
        run_dir = d.run_dir(cell.name)
        files = RunDir(run_dir)
        st = states.get(cell.name, {})
        row = {"condition": cell.condition, "seed": cell.seed, "engine": cell.engine,
               "status": "done" if files.summary.exists() else st.get("state", "pending"),
               "run_dir": str(run_dir), "n_agents": cell.config.env.n_agents}
        if st.get("log_tail") and row["status"] == "failed":
            row["log_tail"] = st["log_tail"]
        if row["status"] == "done":
            s = json.loads(files.summary.read_text())
            j = [float(x) for x in s["final_J"]]
            row.update({"J": j, "J_se": [float(x) for x in s["final_J_se"]], "mean_objective": float(np.mean(j)),
                        "worst_objective": float(np.min(j)), "s_per_iteration": float(s["wall_time_per_iteration_s"]),
                        "wall_time_s": float(s["wall_time_s"])})
            recs = read_jsonl(files.metrics)
            row["lam_disagreement"] = float(recs[-1]["lam_disagreement"]) if recs else None
            row["lam_spread"] = float(recs[-1]["lam_spread"]) if recs and "lam_spread" in recs[-1] else None
            row["messages_lost"] = int(sum(r.get("messages_lost", 0) for r in recs))
            row["values_missing"] = int(sum(r.get("values_missing", 0) for r in recs))
            row["J_exact"] = (_exact_j(d, cell.name, build_env(cell.config.env), run_dir)
                              if exact and cell.config.env.n_agents <= EXACT_MAX_AGENTS else None)
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------------- aggregation
def _hypervolume(points: list[list[float]], env_cfg) -> tuple[float | None, list[float] | None]:
    from momarl.agent_node.runtime.envs import stay_action
    from momarl.env_server.factory import build_env

    from .pareto import ReferencePointError, hypervolume, stay_forever_value

    if not points:
        return None, None
    try:
        ref = stay_forever_value(build_env(env_cfg), stay_action(env_cfg))
    except ValueError:
        return None, None
    try:
        return hypervolume(points, ref), [float(x) for x in ref]
    except ReferencePointError:
        return 0.0, [float(x) for x in ref]


def aggregate(study: Study, rows: list[dict]) -> dict:
    """study.json's content from the rows of collect()."""
    done = [r for r in rows if r["status"] == "done"]
    by_cond: dict[str, dict[int, dict]] = {c.name: {} for c in study.conditions}
    for r in done:
        by_cond[r["condition"]][r["seed"]] = r
    base = by_cond[study.baseline]

    def per_seed(cond: dict[int, dict], key: str, m: int | None = None) -> dict[int, float]:
        return {s: (r[key][m] if m is not None else r[key]) for s, r in cond.items() if r.get(key) is not None}

    conditions = {}
    for c in study.conditions:
        cond = by_cond[c.name]
        seeds = sorted(cond)
        m = len(next(iter(cond.values()))["J"]) if cond else 0
        js = [mean_ci([cond[s]["J"][k] for s in seeds]) for k in range(m)]
        out = {"engine": c.engine, "seeds": seeds, "cells": len(study.seeds),
               "J_mean": [x["mean"] for x in js], "J_ci95": [x["ci95"] for x in js],
               "mean_objective": mean_ci([cond[s]["mean_objective"] for s in seeds]),
               "worst_objective": mean_ci([cond[s]["worst_objective"] for s in seeds]),
               "lam_disagreement": mean_ci([cond[s]["lam_disagreement"] for s in seeds
                                            if cond[s]["lam_disagreement"] is not None]),
               "lam_spread": mean_ci([cond[s]["lam_spread"] for s in seeds if cond[s].get("lam_spread") is not None]),
               "s_per_iteration": mean_ci([cond[s]["s_per_iteration"] for s in seeds]),
               "messages_lost": mean_ci([cond[s]["messages_lost"] for s in seeds]),
               "values_missing": mean_ci([cond[s]["values_missing"] for s in seeds])}
        exact = [cond[s]["J_exact"] for s in seeds if cond[s].get("J_exact") is not None]
        if exact and len(exact) == len(seeds):
            ex = [mean_ci([e[k] for e in exact]) for k in range(m)]
            out["J_exact_mean"], out["J_exact_ci95"] = [x["mean"] for x in ex], [x["ci95"] for x in ex]
        hv, ref = _hypervolume([cond[s]["J"] for s in seeds], load_config(None, c.config).env)
        out["hypervolume"], out["reference_point"] = hv, ref
        conditions[c.name] = out
    for c in study.conditions:
        cond, out = by_cond[c.name], conditions[c.name]
        m = len(out["J_mean"])
        if c.name != study.baseline:
            jd = [paired(per_seed(cond, "J", k), per_seed(base, "J", k)) for k in range(m)]
            mo = paired(per_seed(cond, "mean_objective"), per_seed(base, "mean_objective"))
            wo = paired(per_seed(cond, "worst_objective"), per_seed(base, "worst_objective"))
            hv, bhv = out["hypervolume"], conditions[study.baseline]["hypervolume"]
            out["vs_baseline"] = {
                "paired_seeds": mo["seeds"],
                "J_diff": [x["diff"] for x in jd], "J_diff_ci95": [x["ci95"] for x in jd],
                "J_diff_pct": [x["pct"] for x in jd], "J_resolved": [x["resolved"] for x in jd],
                "J_seeds_for_5pct": [x["seeds_for_5pct"] for x in jd],
                "mean_objective_diff": mo["diff"], "mean_objective_diff_ci95": mo["ci95"],
                "mean_objective_diff_pct": mo["pct"], "mean_objective_resolved": mo["resolved"],
                "mean_objective_seeds_for_5pct": mo["seeds_for_5pct"],
                "worst_objective_diff": wo["diff"], "worst_objective_diff_ci95": wo["ci95"],
                "worst_objective_diff_pct": wo["pct"], "worst_objective_resolved": wo["resolved"],
                "worst_objective_seeds_for_5pct": wo["seeds_for_5pct"],
                "hypervolume_diff": None if hv is None or bhv is None else hv - bhv,
            }
    return {"name": study.name, "baseline": study.baseline, "seeds": list(study.seeds),
            "cells": {s: sum(r["status"] == s for r in rows) for s in ("done", "failed", "running", "pending",
                                                                        "interrupted")},
            "statistics": ("mean and 95 % interval half-width (Student t) over seeds; vs_baseline paired by seed; "
                           "seeds_for_5pct: paired seeds for a 5 % difference at the measured spread (two-sided "
                           "5 %, power 80 %)"),
            "conditions": conditions,
            "cell_rows": [{k: v for k, v in r.items() if k != "log_tail"} | (
                {"log_tail": r["log_tail"]} if "log_tail" in r else {}) for r in rows]}


# ----------------------------------------------------------------------------------------------- files
def csv_text(rows: list[dict]) -> str:
    m = max((len(r["J"]) for r in rows if "J" in r), default=3)
    any_exact = any(r.get("J_exact") is not None for r in rows)
    cols = (["condition", "seed", "status", "run_dir"] + [f"J{k + 1}" for k in range(m)]
            + [f"J{k + 1}_se" for k in range(m)] + ([f"J{k + 1}_exact" for k in range(m)] if any_exact else [])
            + ["mean_objective", "worst_objective", "lam_spread", "lam_disagreement", "s_per_iteration",
               "messages_lost", "values_missing"])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        vals = [r["condition"], r["seed"], r["status"], r["run_dir"]]
        j, se, ex = r.get("J"), r.get("J_se"), r.get("J_exact")
        vals += [repr(j[k]) if j else "" for k in range(m)] + [repr(se[k]) if se else "" for k in range(m)]
        if any_exact:
            vals += [repr(ex[k]) if ex else "" for k in range(m)]
        for key in cols[len(vals):]:
            v = r.get(key)
            vals.append("" if v is None else repr(v) if isinstance(v, float) else v)
        w.writerow(vals)
    return buf.getvalue()


def _pm(mean, ci, digits: int = 4) -> str:
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" + (f" ± {ci:.{digits}f}" if ci is not None else "")


def _sci(mean) -> str:
    return "—" if mean is None else f"{mean:.2g}"


def _diff(mean, ci, pct, resolved) -> str:
    if mean is None:
        return "—"
    s = f"{mean:+.4f}" + (f" ± {ci:.4f}" if ci is not None else "")
    if pct is not None:
        s += f" ({pct:+.1f} %)"
    return s + (" *" if resolved else "")


def summary_md(report: dict, study: Study) -> str:
    conds = report["conditions"]
    m = max((len(c["J_mean"]) for c in conds.values()), default=3)
    lines = [f"# Study {report['name']}", ""]
    if study.description:
        lines += [study.description, ""]
    cells = report["cells"]
    lines += [f"{cells['done']} of {sum(cells.values())} cells done"
              + (f", {cells['failed']} failed" if cells["failed"] else "") + f"; seeds {report['seeds']}; "
              f"baseline `{report['baseline']}`.", "",
              "Final J^m is the Monte Carlo J of each run's final policy (summary.json); ± is the 95 % interval "
              "half-width over seeds (Student t).", "",
              "| condition | engine | seeds | " + " | ".join(f"J{k + 1}" for k in range(m))
              + " | mean over objectives | worst objective | hypervolume | λ_{i,T} disagreement | "
                "λ-hat disagreement (last iteration) | s/iteration | messages lost | values missing |",
              "|" + "---|" * (m + 11)]
    for name, c in conds.items():
        lines.append(f"| {name} | {c['engine']} | {len(c['seeds'])}/{c['cells']} | "
                     + " | ".join([_pm(a, b) for a, b in zip(c["J_mean"], c["J_ci95"], strict=True)]
                                  + ["—"] * (m - len(c["J_mean"])))  # a condition with no cell done yet: none
                     + f" | {_pm(c['mean_objective']['mean'], c['mean_objective']['ci95'])}"
                     f" | {_pm(c['worst_objective']['mean'], c['worst_objective']['ci95'])}"
                     f" | {'—' if c['hypervolume'] is None else format(c['hypervolume'], '.4g')}"
                     f" | {_sci(c['lam_spread']['mean'])}"
                     f" | {_pm(c['lam_disagreement']['mean'], c['lam_disagreement']['ci95'], 3)}"
                     f" | {_pm(c['s_per_iteration']['mean'], c['s_per_iteration']['ci95'], 3)}"
                     f" | {_pm(c['messages_lost']['mean'], None, 0)} | {_pm(c['values_missing']['mean'], None, 0)} |")
    others = [(n, c) for n, c in conds.items() if "vs_baseline" in c]
    if others:
        lines += ["", f"## Against `{report['baseline']}`, paired by seed", "",
                  "Difference condition − baseline, ± its 95 % interval; * = the interval excludes 0 (resolved). "
                  "The seeds column: paired seeds a 5 % difference would need at the measured spread "
                  "(two-sided 5 %, power 80 %).", "",
                  "| condition | paired seeds | " + " | ".join(f"ΔJ{k + 1}" for k in range(m))
                  + " | Δ mean over objectives | Δ worst objective | Δ hypervolume | seeds for 5 % (J1..JM; mean) |",
                  "|" + "---|" * (m + 6)]
        for name, c in others:
            v = c["vs_baseline"]
            need = ", ".join("—" if x is None else str(x) for x in v["J_seeds_for_5pct"]) or "—"
            mo_need = v["mean_objective_seeds_for_5pct"]
            lines.append(f"| {name} | {len(v['paired_seeds'])} | "
                         + " | ".join([_diff(*t) for t in zip(v["J_diff"], v["J_diff_ci95"], v["J_diff_pct"],
                                                              v["J_resolved"], strict=True)]
                                      + ["—"] * (m - len(v["J_diff"])))
                         + f" | {_diff(v['mean_objective_diff'], v['mean_objective_diff_ci95'], v['mean_objective_diff_pct'], v['mean_objective_resolved'])}"  # noqa: E501
                         f" | {_diff(v['worst_objective_diff'], v['worst_objective_diff_ci95'], v['worst_objective_diff_pct'], v['worst_objective_resolved'])}"  # noqa: E501
                         f" | {'—' if v['hypervolume_diff'] is None else format(v['hypervolume_diff'], '+.4g')}"
                         f" | {need}; {'—' if mo_need is None else mo_need} |")
        lines += ["", "What this study can resolve:"]
        for name, c in others:
            v = c["vs_baseline"]
            n = len(v["paired_seeds"])
            items = [(f"J{k + 1}", v["J_resolved"][k], v["J_seeds_for_5pct"][k]) for k in range(len(v["J_diff"]))]
            items.append(("the mean over objectives", v["mean_objective_resolved"], v["mean_objective_seeds_for_5pct"]))
            res = [w for w, r, _ in items if r]
            unres = [f"{w} (5 % would need {k} paired seeds)" if k is not None else w
                     for w, r, k in items if not r]
            lines.append(f"- `{name}` ({n} paired seeds): "
                         + (f"differs from the baseline in {', '.join(res)}" if res else "no difference resolved")
                         + (f"; not resolved: {', '.join(unres)}" if unres else "") + ".")
    failed = [r for r in report["cell_rows"] if r["status"] == "failed"]
    if failed:
        lines += ["", "## Failed cells", ""]
        for r in failed:
            lines += [f"- `{r['condition']}-s{r['seed']}`: {r['run_dir']}", "", "```", r.get("log_tail", ""), "```"]
    lines += ["", "![curves](curves.png)", "", "![comparison](comparison.png)", ""]
    return "\n".join(lines)


def plot_report(report: dict, study: Study, root: Path) -> list[Path]:
    """curves.png: J^m and ||g_t|| over t per condition (mean over seeds, 95 % band); comparison.png: final J^m,
    the mean over objectives, lambda_{i,T} and lambda-hat disagreement and s/iteration per condition (mean, 95 %
    interval)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = StudyDir(root)
    conds = report["conditions"]
    names = [n for n in conds if conds[n]["seeds"]]
    if not names:
        return []
    m = max(len(conds[n]["J_mean"]) for n in names)
    colours = plt.get_cmap("tab10")
    written = []
    fig, axes = plt.subplots(1, m + 1, figsize=(4.2 * (m + 1), 3.8), squeeze=False)
    for ci, name in enumerate(names):
        curves = []
        for s in conds[name]["seeds"]:
            recs = read_jsonl(RunDir(d.run_dir(f"{name}-s{s}")).metrics)
            curves.append(recs)
        t_len = min(len(c) for c in curves)
        if t_len == 0:
            continue
        t = np.arange(1, t_len + 1)
        for k in range(m + 1):
            if k < m:
                y = np.array([[r["j_mean"][k] for r in c[:t_len]] for c in curves])
            else:
                y = np.array([[r["g_norm"] for r in c[:t_len]] for c in curves])
            mean = y.mean(axis=0)
            ax = axes[0][k]
            ax.plot(t, mean, color=colours(ci % 10), linewidth=1.4, label=name)
            if y.shape[0] > 1:
                half = t975(y.shape[0] - 1) * y.std(axis=0, ddof=1) / math.sqrt(y.shape[0])
                ax.fill_between(t, mean - half, mean + half, color=colours(ci % 10), alpha=0.18, linewidth=0)
    for k in range(m + 1):
        ax = axes[0][k]
        ax.set_title(rf"$J^{{{k + 1}}}(\theta_t)$ estimate" if k < m else r"$\|g_t\|_2$")
        ax.set_xlabel("iteration $t$")
        ax.grid(True, alpha=0.3)
        if k == m:
            ax.set_yscale("log")
    axes[0][0].legend(fontsize="small")
    fig.suptitle(f"study {report['name']}: mean over seeds, 95 % band")
    fig.tight_layout()
    path = root / "curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    panels = [(f"final $J^{{{k + 1}}}$", lambda c, k=k: (c["J_mean"][k], c["J_ci95"][k])) for k in range(m)]
    panels += [("mean over objectives", lambda c: (c["mean_objective"]["mean"], c["mean_objective"]["ci95"])),
               (r"$\lambda_{i,T}$ disagreement", lambda c: (c["lam_spread"]["mean"], c["lam_spread"]["ci95"])),
               (r"$\hat\lambda$ disagreement (last iteration)", lambda c: (c["lam_disagreement"]["mean"],
                                                                          c["lam_disagreement"]["ci95"])),
               ("s / iteration", lambda c: (c["s_per_iteration"]["mean"], c["s_per_iteration"]["ci95"]))]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.3 * len(panels), 3.6), squeeze=False)
    x = np.arange(len(names))
    for ax, (title, get) in zip(axes[0], panels, strict=True):
        vals = [get(conds[n]) for n in names]
        y = [np.nan if v[0] is None else v[0] for v in vals]
        e = [0.0 if v[1] is None else v[1] for v in vals]
        ax.errorbar(x, y, yerr=e, fmt="o", capsize=4, color="tab:blue")
        base = names.index(report["baseline"]) if report["baseline"] in names else None
        if base is not None and not np.isnan(y[base]):
            ax.axhline(y[base], color="grey", linewidth=0.8, linestyle="--")
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize="small")
        ax.set_title(title, fontsize="medium")
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle(f"study {report['name']}: per condition, mean and 95 % interval over seeds "
                 f"(dashed: baseline {report['baseline']})", fontsize="medium")
    fig.tight_layout()
    path = root / "comparison.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


# ----------------------------------------------------------------------------------------------- the command
def main(args) -> int:
    """`momarl study` (flags: launch.study.add_flags): run the cells not done, then write the report."""
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    study = load_study(args.study)
    d = StudyDir(args.out)
    if d.root.exists() and not d.root.is_dir():
        raise UserError(f"--out {d.root} exists and is not a directory")
    last = [time.monotonic()]

    def refresh() -> None:  # the report (and the dashboard's plots) while the study runs, at most once a minute
        if time.monotonic() - last[0] >= REFRESH_S:
            write_report(study, d.root)
            last[0] = time.monotonic()

    runner = Runner(study, RunnerOptions(out=args.out, workers=args.workers, fail_fast=args.fail_fast,
                                         progress=args.progress, on_cell_done=refresh), str(args.study))
    counts = None
    if args.report_only and not d.state.exists():
        raise UserError(f"--report-only: {d.root} holds no study yet (no {d.state.name}); run the study first")
    if not args.report_only:
        try:
            counts = runner.run()
        except KeyboardInterrupt:
            print(f"momarl study: interrupted; every cell ended; the same command continues ({d.state})",
                  file=sys.stderr)
            return 130
    report = write_report(study, d.root)
    print(f"report: {d.root / 'summary.md'}, {d.root / 'study.json'}, {d.root / 'study.csv'}"
          + (", plots" if report.get("plots") else ""))
    if counts is not None and counts["failed"]:
        print(f"momarl study: {counts['failed']} cell(s) failed (state.json holds their log tails); the same "
              "command runs them again", file=sys.stderr)
        return 1
    return 0



def write_report(study: Study, root: Path, plots: bool = True) -> dict:
    root = Path(root)
    rows = collect(study, root)
    report = aggregate(study, rows)
    report["plots"] = [p.name for p in plot_report(report, study, root)] if plots else []
    atomic_write_json(root / "study.json", report)
    atomic_write(root / "study.csv", csv_text(rows).encode())
    atomic_write(root / "summary.md", summary_md(report, study).encode())
    return report
