"""Benchmark a: paper reproduction (Section 5, Fig. 1(b,c)) — distributed Algorithm 3 vs the centralized
MOAC baseline on the default setting (RunConfig defaults: N = 10 ring, kappa = 1, M = 3, T = 300).

The grid (three settings x both algorithms, and the centralized baseline alone over its eta_theta, 10 seeds) is
the study benchmarks/studies/paper.toml, run by the study runner (`momarl study`, 2 cells at a time) into a
study folder (default benchmarks/results/paper/runs/study/, git-ignored; running again continues it); then,
from its cells' run directories alone (`--from DIR` renders without running):
  * per-iteration J^m estimate (metrics.jsonl j_mean, B actor episodes of pi_theta_t): mean over seeds with
    a 95% Student-t band -> J_curves.png; ||g_t|| -> grad_norm.png;
  * final J^m of the final theta_T by Monte Carlo (summary.json: train's final evaluation, --eval-episodes
    episodes, to absorption) with a 95% CI across seeds, and for the distributed runs also the uniformly drawn
    iterate theta_T-hat of Algorithm 3 line 17 (policy.npz, evaluated here);
  * wall time per iteration (IterationRecord.wall_time), samples per iteration (checked equal).
The block is printed and written to benchmarks/results/bench_paper.md; docs/BENCHMARKS.md is not touched.

    python -m benchmarks.bench_paper            # 10 seeds, T = 300, 2000 evaluation episodes
    python -m benchmarks.bench_paper --quick    # 2 seeds, T = 15, 200 episodes (smoke test)
    python -m benchmarks.bench_paper --from DIR # the block of a finished study folder of paper.toml

eta_theta grid mode (issue 11, item 4; its own block bench_paper_eta and result files): both algorithms over
the same eta_theta grid on selection seeds, each one's best (mean over objectives of final J) reported on
other seeds beside the same-eta rows, with the J^m and ||g_t|| curves of both at their best; the grid runs as
the cells of a study (launch.study, the runner of `momarl study`; 2 cells at a time, runs/eta_grid/<phase>/):

    python -m benchmarks.bench_paper --eta-grid 0.5,2,5,20,50 --select-seeds 100,101,102 --report-seeds 0,1,2,3,4
    python -m benchmarks.bench_paper --eta-grid 2,20 --quick --iterations 5 --select-seeds 100 --report-seeds 0
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from benchmarks._common import (
    RESULTS,
    ROOT,
    command_line,
    fmt,
    fmt_ci,
    machine_info,
    machine_line,
    md_table,
    mean_ci95,
    t_quantile_975,
    welch_ci95,
)
from benchmarks._study import fail, load_report, publish_study, read_study, run_study, with_overrides
from momarl.agent_node.runtime.config import RunConfig
from momarl.coordinator_free.params import AlgorithmParams
from momarl.env_server.factory import build_env
from momarl.env_server.rollout import monte_carlo_returns
from momarl.launch.run import train

NAME = "bench_paper"
ALGORITHMS = ("distributed", "centralized")
COLOURS = {"distributed": "tab:blue", "centralized": "tab:orange"}
DETERMINISTIC_SE = 1e-4  # Monte Carlo SE below this in every objective: the final policy is (near-)deterministic


def n_deterministic(ses) -> int:
    return int(sum(all(x < DETERMINISTIC_SE for x in se) for se in ses))


def finished_run(run_dir: Path, cfg: RunConfig, eval_episodes: int) -> dict | None:
    """The summary of a complete earlier run in run_dir with exactly this config and evaluation, else None."""
    try:
        config = json.loads((run_dir / "config.json").read_text())
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    want = json.loads(cfg.model_dump_json())
    same = all(config.get(k) == v for k, v in want.items() if k not in ("out", "progress"))
    n_lines = sum(1 for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip())
    if same and n_lines == cfg.params.iterations and summary["final_eval"].get("episodes") == eval_episodes:
        return summary
    return None


def run_one(algorithm: str, seed: int, params: AlgorithmParams, runs_dir: Path, eval_episodes: int,
            reuse: bool = False, name: str | None = None) -> dict:
    """Train one run (or, with reuse, read a complete earlier run of the same config: its CPU time is then
    unknown, NaN) and collect its curves and final J. name: the run directory's name (default <algorithm>-s<seed>)."""
    name = name or f"{algorithm}-s{seed}"
    run_dir = runs_dir / name
    cfg = RunConfig(algorithm=algorithm, seed=seed, out=runs_dir, run_name=name, progress=False, params=params)
    summary = finished_run(run_dir, cfg, eval_episodes) if reuse else None
    reused = summary is not None
    if reused:  # its training time: summary.json's; its CPU time was not measured here
        total = float(summary.get("wall_time_s", float("nan")))
        cpu_time = np.full(params.iterations, np.nan)
    else:
        if run_dir.exists():
            shutil.rmtree(run_dir)  # results are regenerated from scratch
        cpu_marks = [time.process_time()]  # process CPU time at the start and after every iteration

        def on_iteration(_rec) -> None:
            cpu_marks.append(time.process_time())

        start = time.perf_counter()
        summary = train(cfg, on_iteration=on_iteration, eval_episodes=eval_episodes, log=lambda *a, **k: None)
        total = time.perf_counter() - start
        # CPU time between consecutive iteration callbacks (iteration + writing its metrics line); unlike wall
        # time it hardly depends on the other jobs sharing the cores.
        cpu_time = np.diff(np.array(cpu_marks))
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    out = {
        "algorithm": algorithm,
        "seed": seed,
        "run_dir": _rel(run_dir),
        "summary": summary,
        "train_call_s": total,
        "j_mean": np.array([r["j_mean"] for r in records]),
        "g_norm": np.array([r["g_norm"] for r in records]),
        "wall_time": np.array([r["wall_time"] for r in records]),
        "cpu_time": cpu_time,
        "reused": reused,
        "samples": np.array([r["samples"] for r in records]),
        "bytes_per_agent": np.array([r["bytes_per_agent"] for r in records]),
        "messages_per_agent": np.array([r["messages_per_agent"] for r in records]),
    }
    pol = np.load(run_dir / "policy.npz")
    if "theta_t_hat" in pol.files:
        env = build_env(cfg.env)
        res = monte_carlo_returns(env, pol["theta_t_hat"], episodes=eval_episodes, horizon=None,
                                  seed=seed + 2_000_003)
        out["t_hat"] = int(pol["t_hat"])
        out["t_hat_J"] = res["mean"].tolist()
        out["t_hat_J_se"] = res["stderr"].tolist()
    return out


def study_run(algorithm: str, seed: int, params: AlgorithmParams, folder: Path, eval_episodes: int,
              name: str) -> dict:
    """run_one of a study cell's run directory, which must hold the finished run of exactly this config (never
    trained here)."""
    cfg = RunConfig(algorithm=algorithm, seed=seed, out=folder / "runs", run_name=name, progress=False, params=params)
    if finished_run(folder / "runs" / name, cfg, eval_episodes) is None:
        raise SystemExit(f"bench_paper: {folder / 'runs' / name} does not hold the finished run of {algorithm}, "
                         f"seed {seed}, {eval_episodes} evaluation episodes with these parameters")
    return run_one(algorithm, seed, params, folder / "runs", eval_episodes, reuse=True, name=name)


def _rel(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over seeds (axis 0) and the 95% Student-t half-width."""
    n = curves.shape[0]
    mean = curves.mean(axis=0)
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, t_quantile_975(n - 1) * curves.std(axis=0, ddof=1) / np.sqrt(n)


def plot(runs: dict[str, list[dict]], out_dir: Path, iterations: int, setting: str, title: str,
         legend: dict[str, str] | None = None) -> list[Path]:
    """J^m curves and ||g_t|| per iteration, mean over seeds with 95% bands; legend: the name of each algorithm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(1, iterations + 1)
    n_obj = runs[ALGORITHMS[0]][0]["j_mean"].shape[1]
    fig, axes = plt.subplots(1, n_obj, figsize=(4.8 * n_obj, 4.0), squeeze=False, sharey=True)
    for m, ax in enumerate(axes[0]):
        for alg in ALGORITHMS:
            curves = np.stack([r["j_mean"][:, m] for r in runs[alg]])
            mean, half = band(curves)
            c = COLOURS[alg]
            ax.fill_between(t, mean - half, mean + half, color=c, alpha=0.25, linewidth=0)
            name = (legend or {}).get(alg, alg)
            ax.plot(t, mean, color=c, linewidth=1.4, label=f"{name} (mean of {len(runs[alg])} seeds, 95% CI)")
            finals = np.array([r["summary"]["final_J"][m] for r in runs[alg]])
            fm, fh = mean_ci95(finals)
            ax.errorbar([iterations + 4], [fm], yerr=[fh] if np.isfinite(fh) else None, fmt="o", color=c,
                        capsize=3, markersize=4)
        ax.set_title(rf"$J^{{{m + 1}}}(\theta_t)$, objective {m + 1}")
        ax.set_xlabel("iteration $t$ (dot at the right: final $J^m$ by Monte Carlo)")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel(r"per-iteration estimate of $J^m(\theta_t)$")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    paths = [out_dir / f"J_curves_{setting}.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for alg in ALGORITHMS:
        curves = np.stack([r["g_norm"] for r in runs[alg]])
        mean, half = band(curves)
        c = COLOURS[alg]
        floor = 1e-8  # a zero norm (a saturated softmax) is drawn at this floor of the log axis
        ax.fill_between(t, np.maximum(mean - half, floor), np.maximum(mean + half, floor), color=c, alpha=0.25,
                        linewidth=0)
        name = (legend or {}).get(alg, alg)
        ax.plot(t, np.maximum(mean, floor), color=c, linewidth=1.4, label=f"{name} (mean, 95% CI)")
    ax.set_yscale("log")
    ax.set_xlabel("iteration $t$")
    ax.set_ylabel(r"$\|g_t\|_2$")
    ax.set_title(r"$\|g_t\|_2$ (0 drawn at 1e-8), " + title, fontsize="small")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    paths.append(out_dir / f"grad_norm_{setting}.png")
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths


SETTINGS = {
    "default": ({}, "AlgorithmParams defaults (eta_theta = 20, critic eta_w_schedule = visit_harmonic)"),
    "constant_eta_w": ({"eta_w_schedule": "constant"},
                       "defaults but eta_w_schedule = constant (the paper's constant TD rate), both algorithms"),
    "eta_theta_2": ({"eta_theta": 2.0}, "defaults but eta_theta = 2, both algorithms"),
}
# Centralized baseline alone over its policy step size (cheap: a few s per run), compared with the
# distributed runs of the "default" setting: does the comparison hinge on eta_theta?
# The conditions of benchmarks/studies/paper.toml: "<setting>-<algorithm>" for SETTINGS, and these for the sweep.
SWEEP_CONDITIONS = {"central-sweep-5": {"eta_theta": 5.0}, "central-sweep-2": {"eta_theta": 2.0},
                    "central-sweep-0.5": {"eta_theta": 0.5},
                    "central-sweep-constant_eta_w-eta_theta2": {"eta_w_schedule": "constant", "eta_theta": 2.0}}
CENTRAL_SWEEP = list(SWEEP_CONDITIONS.values())


def central_sweep(seeds: list[int], iterations: int, eval_episodes: int, folder: Path,
                  reference: dict | None) -> dict:
    out = {"configs": []}
    for cond, overrides in SWEEP_CONDITIONS.items():
        params = AlgorithmParams(**{"iterations": iterations, **overrides})
        finals, ses = [], []
        for seed in seeds:
            r = study_run("centralized", seed, params, folder, eval_episodes, f"{cond}-s{seed}")
            finals.append(r["summary"]["final_J"])
            ses.append(r["summary"]["final_J_se"])
        finals = np.array(finals)
        entry = {"overrides": overrides, "final_J_per_seed": finals.tolist(), "final_J_mc_se_per_seed": ses,
                 "final_J_mean_ci95": [mean_ci95(finals[:, m]) for m in range(finals.shape[1])],
                 "deterministic_final_policy_seeds": n_deterministic(ses)}
        if reference is not None:
            fd = np.array(reference["per_algorithm"]["distributed"]["final_J_per_seed"])
            entry["difference_distributed_default_minus_this"] = [
                dict(zip(("diff", "ci95_half", "welch_p"), welch_ci95(fd[:, m], finals[:, m]), strict=True))
                for m in range(finals.shape[1])]
        print(f"[central sweep] {overrides}: {np.round(finals.mean(axis=0), 3).tolist()}", flush=True)
        out["configs"].append(entry)
    return out


def sweep_markdown(sweep: dict, reference: dict | None, n_seeds: int) -> str:
    rows = []
    if reference is not None:
        d = reference["per_algorithm"]["distributed"]
        rows.append(["distributed, `default` setting (eta_theta = 20, visit_harmonic)"] +
                    [fmt_ci(*x) for x in d["final_J_mean_ci95"]] + ["—", "—"])
    for e in sweep["configs"]:
        o = e["overrides"]
        diff = e.get("difference_distributed_default_minus_this")
        rows.append(["centralized, " + ", ".join(f"{k} = {v}" for k, v in o.items()) + " (else default)"] +
                     [fmt_ci(*x) for x in e["final_J_mean_ci95"]] +
                     [f"{e['deterministic_final_policy_seeds']}/{n_seeds}",
                      ", ".join(f"{x['diff']:+.3f} ± {x['ci95_half']:.3f}" for x in diff) if diff else "—"])
    return "\n".join([
        "#### Centralized baseline alone, over its policy step size eta_theta",
        "",
        f"{n_seeds} seeds each; final J^m by Monte Carlo as above; the last column is distributed (`default`) "
        "minus this row, per objective, with its Welch 95% CI.",
        "",
        md_table(["", "J^1", "J^2", "J^3",
                  f"seeds with a (near-)deterministic final policy (MC SE < {DETERMINISTIC_SE:g})",
                  "distributed − this (J^1, J^2, J^3)"], rows),
    ])


def run_setting(setting: str, overrides: dict, seeds: list[int], iterations: int, eval_episodes: int,
                folder: Path) -> tuple[dict, dict[str, list[dict]]]:
    """One setting's statistics from its cells <setting>-<algorithm>-s<seed> of the study folder."""
    params = AlgorithmParams(**{"iterations": iterations, **overrides})
    runs: dict[str, list[dict]] = {a: [] for a in ALGORITHMS}
    for seed in seeds:
        for alg in ALGORITHMS:
            r = study_run(alg, seed, params, folder, eval_episodes, f"{setting}-{alg}-s{seed}")
            runs[alg].append(r)
            j = r["summary"]["final_J"]
            print(f"[{setting}] {alg:12s} seed {seed}: final J = {np.round(j, 3).tolist()}, "
                  f"{r['wall_time'].mean():.4f} s/it, training {r['train_call_s']:.1f} s", flush=True)

    samples = {a: sorted({int(s) for r in runs[a] for s in r["samples"]}) for a in ALGORITHMS}
    equal_samples = all(len(v) == 1 for v in samples.values()) and len({v[0] for v in samples.values()}) == 1
    n_obj = runs["distributed"][0]["j_mean"].shape[1]
    stats: dict = {"params": params.__dict__, "samples_per_iteration": samples, "equal_samples": equal_samples,
                   "per_algorithm": {}, "difference_distributed_minus_centralized": []}
    for alg in ALGORITHMS:
        finals = np.array([r["summary"]["final_J"] for r in runs[alg]])  # (S, M)
        last20 = np.array([r["j_mean"][-20:].mean(axis=0) for r in runs[alg]])
        wall = np.array([r["wall_time"].mean() for r in runs[alg]])
        cpu = np.array([r["cpu_time"].mean() for r in runs[alg]])
        d = {
            "final_J_per_seed": finals.tolist(),
            "final_J_mc_se_per_seed": [r["summary"]["final_J_se"] for r in runs[alg]],
            "final_J_mean_ci95": [mean_ci95(finals[:, m]) for m in range(n_obj)],
            "last20_estimate_mean_ci95": [mean_ci95(last20[:, m]) for m in range(n_obj)],
            "first_iteration_estimate_mean_ci95": [mean_ci95([r["j_mean"][0, m] for r in runs[alg]])
                                                   for m in range(n_obj)],
            "wall_time_per_iteration_s_mean_ci95": mean_ci95(wall),
            "wall_time_per_iteration_s_median_over_seeds": float(np.median(wall)),
            "cpu_time_per_iteration_s_mean_ci95": mean_ci95(cpu),
            "train_call_s_per_seed": [r["train_call_s"] for r in runs[alg]],
            "g_norm_first_iteration_mean": float(np.mean([r["g_norm"][0] for r in runs[alg]])),
            "g_norm_last20_mean_ci95": mean_ci95([r["g_norm"][-20:].mean() for r in runs[alg]]),
            "samples_per_iteration": samples[alg],
            "messages_per_agent_per_iteration": float(np.mean([r["messages_per_agent"].mean() for r in runs[alg]])),
            "bytes_per_agent_per_iteration": float(np.mean([r["bytes_per_agent"].mean() for r in runs[alg]])),
            "run_dirs": [r["run_dir"] for r in runs[alg]],
            "seeds": [r["seed"] for r in runs[alg]],
        }
        if alg == "distributed" and "t_hat_J" in runs[alg][0]:
            th = np.array([r["t_hat_J"] for r in runs[alg]])
            d["t_hat_per_seed"] = [r["t_hat"] for r in runs[alg]]
            d["t_hat_J_per_seed"] = th.tolist()
            d["t_hat_J_mean_ci95"] = [mean_ci95(th[:, m]) for m in range(n_obj)]
        stats["per_algorithm"][alg] = d
    fd = np.array(stats["per_algorithm"]["distributed"]["final_J_per_seed"])
    fc = np.array(stats["per_algorithm"]["centralized"]["final_J_per_seed"])
    for m in range(n_obj):
        diff, half, p = welch_ci95(fd[:, m], fc[:, m])
        stats["difference_distributed_minus_centralized"].append(
            {"objective": m + 1, "diff": diff, "ci95_half": half, "welch_p": p})
    stats["distributed_higher_in_every_objective_95ci"] = all(
        x["diff"] - x["ci95_half"] > 0 for x in stats["difference_distributed_minus_centralized"])
    return stats, runs


def setting_markdown(setting: str, title: str, stats: dict, pngs: list[Path], n_seeds: int) -> str:
    n_obj = len(stats["difference_distributed_minus_centralized"])
    pa = stats["per_algorithm"]
    rows = []
    for alg in ALGORITHMS:
        rows.append([f"{alg}, J estimate at t = 1"] + [fmt_ci(*pa[alg]["first_iteration_estimate_mean_ci95"][m])
                                                      for m in range(n_obj)])
    for alg in ALGORITHMS:
        rows.append([f"**{alg}, final θ_T (Monte Carlo)**"] + [fmt_ci(*pa[alg]["final_J_mean_ci95"][m])
                                                              for m in range(n_obj)])
    if "t_hat_J_mean_ci95" in pa["distributed"]:
        rows.append(["distributed, uniform iterate θ_T̂ (Monte Carlo)"] +
                    [fmt_ci(*pa["distributed"]["t_hat_J_mean_ci95"][m]) for m in range(n_obj)])
    rows.append(["difference distributed − centralized, final θ_T (Welch 95% CI, p)"] +
                [f"{x['diff']:+.3f} ± {x['ci95_half']:.3f} (p = {x['welch_p']:.2g})"
                 for x in stats["difference_distributed_minus_centralized"]])
    table_j = md_table(["", *[f"J^{m + 1}" for m in range(n_obj)]], rows)
    rows2 = []
    for alg in ALGORITHMS:
        d = pa[alg]
        rows2.append([alg, ", ".join(str(s) for s in d["samples_per_iteration"]),
                      fmt_ci(*d["wall_time_per_iteration_s_mean_ci95"], digits=4),
                      fmt(d["wall_time_per_iteration_s_median_over_seeds"], 4),
                      fmt(float(np.mean(d["train_call_s_per_seed"])), 1),
                      f"{d['g_norm_first_iteration_mean']:.3g}",
                      f"{d['g_norm_last20_mean_ci95'][0]:.3g} ± {d['g_norm_last20_mean_ci95'][1]:.2g}",
                      fmt(d["messages_per_agent_per_iteration"], 0), fmt(d["bytes_per_agent_per_iteration"], 0)])
    table_cost = md_table(["algorithm", "joint env steps / it.", "wall time / it. [s] (95% CI)",
                           "wall time / it. [s], median over seeds",
                           "training wall time [s] (summary.json)", "‖g_1‖", "‖g_t‖, mean of last 20 it.",
                           "messages / agent / it.", "bytes / agent / it."], rows2)
    rows3 = []
    for alg in ALGORITHMS:
        for s, (fj, se) in enumerate(zip(pa[alg]["final_J_per_seed"], pa[alg]["final_J_mc_se_per_seed"],
                                         strict=True)):
            rows3.append([alg, pa[alg]["seeds"][s]] + [f"{fj[m]:.3f} ± {1.96 * se[m]:.3f}" for m in range(n_obj)])
    table_seeds = md_table(["algorithm", "seed", *[f"J^{m + 1} (MC ± 1.96 SE)" for m in range(n_obj)]], rows3)
    rel = ["../" + p.relative_to(ROOT).as_posix() for p in pngs]  # docs/BENCHMARKS.md -> the PNGs
    return "\n".join([
        f"#### Setting `{setting}`: {title}",
        "",
        f"{n_seeds} seeds per algorithm; samples per iteration equal for both algorithms: "
        f"**{stats['equal_samples']}** ({stats['samples_per_iteration']}).",
        "",
        table_j,
        "",
        f"Distributed higher than centralized in every objective (95% CI of the difference above 0): "
        f"**{stats['distributed_higher_in_every_objective_95ci']}**. Seeds whose final policy is (near-)"
        f"deterministic (Monte Carlo SE < {DETERMINISTIC_SE:g} in every objective): "
        + ", ".join(f"{alg} {n_deterministic(pa[alg]['final_J_mc_se_per_seed'])}/{n_seeds}"
                    for alg in ALGORITHMS) + ".",
        "",
        table_cost,
        "",
        f"![J curves, {setting}]({rel[0]})",
        "",
        f"![grad norm, {setting}]({rel[1]})",
        "",
        "<details><summary>final J^m per seed</summary>",
        "",
        table_seeds,
        "",
        "</details>",
    ])


# --- eta_theta grid (issue 11, item 4): each algorithm at its own best policy step size -----------------------
# Both algorithms over the same eta_theta grid; each one's eta_theta is chosen on selection seeds by the mean
# over objectives of final J (Monte Carlo of theta_T), then both are reported at their own choice on other seeds,
# beside the same-eta comparison at each chosen value. Written to its own block / result files (ETA_NAME).
ETA_NAME = "bench_paper_eta"
ETA_GRID = (0.5, 2.0, 5.0, 20.0, 50.0)
SELECT_SEEDS = (100, 101, 102)
REPORT_SEEDS = (0, 1, 2, 3, 4)


def run_grid_jobs(keys: list[tuple[str, float, int]], iterations: int, eval_episodes: int, out_dir: Path,
                  workers: int, phase: str, reuse: bool) -> dict[tuple[str, float, int], dict]:
    """Train every (algorithm, eta_theta, seed) of keys (a product) as the cells of one study (launch.study: the
    project's one runner), `workers` cells at a time, into out_dir/runs/eta_grid/<phase>/; then read each run
    back. reuse: keep the cells an earlier invocation finished there (the study's resume) and mark them reused;
    otherwise the folder is regenerated from scratch. Cells finished now have no CPU time per iteration (a cell
    runs in its own process): NaN, as for reused runs."""
    from momarl.launch.study import Runner, RunnerOptions, StudyDir, parse_study

    pairs = sorted({(a, e) for a, e, _ in keys}, key=lambda k: (k[0] != "distributed", k[1]))  # longest first
    seeds = sorted({s for _, _, s in keys})
    if len(keys) != len(pairs) * len(seeds):
        raise ValueError("run_grid_jobs needs the product of (algorithm, eta_theta) pairs and seeds")

    def cond(alg: str, eta: float) -> str:
        return f"{alg}-eta{eta:g}"

    study = parse_study({"name": f"eta-grid-{phase}", "seeds": seeds, "eval_episodes": eval_episodes,
                         "base": {"params": {"iterations": iterations}},
                         "condition": [{"name": cond(a, e), "algorithm": a, "params": {"eta_theta": e}}
                                       for a, e in pairs]}, f"bench_paper eta grid ({phase})")
    folder = out_dir / "runs" / "eta_grid" / phase
    if not reuse and folder.exists():
        shutil.rmtree(folder)  # results are regenerated from scratch
    d = StudyDir(folder)
    earlier = {k for k in keys if (d.run_dir(f"{cond(k[0], k[1])}-s{k[2]}") / "summary.json").exists()}
    counts = Runner(study, RunnerOptions(out=folder, workers=workers, progress=False,
                                         log=lambda line: print(f"[eta grid, {phase}] {line}", flush=True))).run()
    if counts["failed"]:
        raise SystemExit(f"{counts['failed']} cells of the eta grid failed; see {d.state}")
    out: dict[tuple[str, float, int], dict] = {}
    for alg, eta, seed in keys:
        name = f"{cond(alg, eta)}-s{seed}"
        params = AlgorithmParams(iterations=iterations, eta_theta=eta)
        cfg = RunConfig(algorithm=alg, seed=seed, out=d.runs, run_name=name, progress=False, params=params)
        if finished_run(d.run_dir(name), cfg, eval_episodes) is None:  # never train again here
            raise SystemExit(f"{d.run_dir(name)} does not hold the run of {alg}, eta_theta = {eta:g}, seed {seed}")
        r = run_one(alg, seed, params, d.runs, eval_episodes, reuse=True, name=name)
        r["eta_theta"], r["reused"] = eta, (alg, eta, seed) in earlier
        out[(alg, eta, seed)] = r
    return out


def grid_cell(runs: list[dict]) -> dict:
    """Statistics of one (algorithm, eta_theta) over its seeds."""
    finals = np.array([r["summary"]["final_J"] for r in runs])  # (S, M)
    ses = [r["summary"]["final_J_se"] for r in runs]
    d = {
        "seeds": [r["seed"] for r in runs],
        "final_J_per_seed": finals.tolist(),
        "final_J_mc_se_per_seed": ses,
        "final_J_mean_ci95": [mean_ci95(finals[:, m]) for m in range(finals.shape[1])],
        "mean_over_objectives_per_seed": finals.mean(axis=1).tolist(),
        "mean_over_objectives_ci95": mean_ci95(finals.mean(axis=1)),
        "deterministic_final_policy_seeds": n_deterministic(ses),
        "g_norm_first_iteration_mean": float(np.mean([r["g_norm"][0] for r in runs])),
        "g_norm_last20_mean": float(np.mean([r["g_norm"][-20:].mean() for r in runs])),
        "cpu_time_per_iteration_s_mean_ci95": mean_ci95([r["cpu_time"].mean() for r in runs]),
        "samples_per_iteration": sorted({int(s) for r in runs for s in r["samples"]}),
        "run_dirs": [r["run_dir"] for r in runs],
        "reused_runs": int(sum(r["reused"] for r in runs)),
    }
    if "t_hat_J" in runs[0]:
        th = np.array([r["t_hat_J"] for r in runs])
        d["t_hat_J_per_seed"] = th.tolist()
        d["t_hat_J_mean_ci95"] = [mean_ci95(th[:, m]) for m in range(th.shape[1])]
        d["t_hat_mean_over_objectives_ci95"] = mean_ci95(th.mean(axis=1))
    return d


def welch_rows(a: dict, b: dict) -> dict:
    """a - b per objective and in the mean over objectives (Welch 95% CI, p), from two grid_cell dicts."""
    fa, fb = np.array(a["final_J_per_seed"]), np.array(b["final_J_per_seed"])
    keys = ("diff", "ci95_half", "welch_p")
    return {"per_objective": [dict(zip(keys, welch_ci95(fa[:, m], fb[:, m]), strict=True))
                              for m in range(fa.shape[1])],
            "mean_over_objectives": dict(zip(keys, welch_ci95(fa.mean(axis=1), fb.mean(axis=1)), strict=True))}


def eta_grid(grid: list[float], select_seeds: list[int], report_seeds: list[int], iterations: int,
             eval_episodes: int, out_dir: Path, workers: int, reuse: bool) -> tuple[dict, str]:
    # 1. selection: every algorithm x eta_theta on the selection seeds
    sel = run_grid_jobs([(a, e, s) for a in ALGORITHMS for e in grid for s in select_seeds], iterations,
                        eval_episodes, out_dir, workers, "selection", reuse)
    selection = {a: {f"{e:g}": grid_cell([sel[(a, e, s)] for s in select_seeds]) for e in grid} for a in ALGORITHMS}
    best = {a: max(grid, key=lambda e, a=a: selection[a][f"{e:g}"]["mean_over_objectives_ci95"][0])
            for a in ALGORITHMS}
    # 2. report: both algorithms at both chosen values (own best and the same-eta comparison) on other seeds
    report_etas = sorted(set(best.values()))
    rep = run_grid_jobs([(a, e, s) for a in ALGORITHMS for e in report_etas for s in report_seeds], iterations,
                        eval_episodes, out_dir, workers, "report", reuse)
    report = {a: {f"{e:g}": grid_cell([rep[(a, e, s)] for s in report_seeds]) for e in report_etas}
              for a in ALGORITHMS}
    same = best["distributed"] == best["centralized"]
    comparisons = [{"name": "each at its own best eta_theta" + (" (the same value)" if same else ""),
                    "distributed_eta": best["distributed"], "centralized_eta": best["centralized"]}]
    if not same:
        comparisons += [{"name": f"same eta_theta = {e:g}", "distributed_eta": e, "centralized_eta": e}
                        for e in report_etas]
    for c in comparisons:
        c.update(welch_rows(report["distributed"][f"{c['distributed_eta']:g}"],
                            report["centralized"][f"{c['centralized_eta']:g}"]))
    best_runs = {a: [rep[(a, best[a], s)] for s in report_seeds] for a in ALGORITHMS}
    labels = {a: f"{a}, eta_theta = {best[a]:g}" for a in ALGORITHMS}
    pngs = plot(best_runs, out_dir, iterations, "eta_grid_best",
                f"each algorithm at its own best eta_theta, seeds {list(report_seeds)}", legend=labels)
    data = {"grid": list(grid), "select_seeds": list(select_seeds), "report_seeds": list(report_seeds),
            "selection_score": "mean over seeds of the mean over objectives of final J (Monte Carlo of theta_T)",
            "selection": selection, "best_eta_theta": best, "report": report, "comparisons": comparisons,
            "plots": [str(p.relative_to(ROOT)) for p in pngs]}
    return data, eta_grid_markdown(data, pngs)


def eta_grid_markdown(data: dict, pngs: list[Path]) -> str:
    best, n_obj = data["best_eta_theta"], len(data["comparisons"][0]["per_objective"])
    js = [f"J^{m + 1}" for m in range(n_obj)]

    def cell_row(alg: str, eta: float, d: dict, mark: str = "") -> list:
        return ([f"{alg}{mark}", f"{eta:g}"] + [fmt_ci(*x) for x in d["final_J_mean_ci95"]] +
                [fmt_ci(*d["mean_over_objectives_ci95"]), f"{d['deterministic_final_policy_seeds']}/{len(d['seeds'])}",
                 f"{d['g_norm_first_iteration_mean']:.3g}", f"{d['g_norm_last20_mean']:.3g}"])

    head = ["algorithm", "eta_theta", *js, "mean over objectives",
            f"seeds with a (near-)deterministic final policy (MC SE < {DETERMINISTIC_SE:g})", "‖g_1‖",
            "‖g_t‖, mean of last 20 it."]
    rows_sel = [cell_row(a, e, data["selection"][a][f"{e:g}"], " **(chosen)**" if e == best[a] else "")
                for a in ALGORITHMS for e in data["grid"]]
    rows_rep = []
    for a in ALGORITHMS:
        for key, d in data["report"][a].items():
            e = float(key)
            rows_rep.append(cell_row(f"**{a}**" if e == best[a] else a, e, d, " (own best)" if e == best[a] else ""))
            if "t_hat_J_mean_ci95" in d:
                rows_rep.append([f"{a}, uniform iterate θ_T̂", f"{e:g}"] +
                                [fmt_ci(*x) for x in d["t_hat_J_mean_ci95"]] +
                                [fmt_ci(*d["t_hat_mean_over_objectives_ci95"]), "", "", ""])
    rows_cmp = []
    for c in data["comparisons"]:
        cells = [f"{x['diff']:+.3f} ± {x['ci95_half']:.3f} (p = {x['welch_p']:.2g})"
                 for x in [*c["per_objective"], c["mean_over_objectives"]]]
        rows_cmp.append([f"{c['name']}: distributed ({c['distributed_eta']:g}) − centralized "
                         f"({c['centralized_eta']:g})", *cells])
    rows_seed = []
    for a in ALGORITHMS:
        for key, d in data["report"][a].items():
            for s, fj, se in zip(d["seeds"], d["final_J_per_seed"], d["final_J_mc_se_per_seed"], strict=True):
                rows_seed.append([a, key, s] + [f"{fj[m]:.3f} ± {1.96 * se[m]:.3f}" for m in range(n_obj)])
    rel = ["../" + p.relative_to(ROOT).as_posix() for p in pngs]
    n_rep = len(data["report_seeds"])
    return "\n".join([
        f"#### eta_theta grid, selection on seeds {data['select_seeds']}",
        "",
        f"Both algorithms over eta_theta in {data['grid']}, else AlgorithmParams defaults (the distributed one "
        f"with its trust region max_policy_kl = {AlgorithmParams().max_policy_kl}, the centralized one with its "
        f"plain update). Selection score: {data['selection_score']}; ± is the 95% Student-t CI across the "
        f"{len(data['select_seeds'])} selection seeds.",
        "",
        md_table(head, rows_sel),
        "",
        f"#### Reported on seeds {data['report_seeds']}: each at its own best, and the same-eta rows",
        "",
        f"Chosen: distributed eta_theta = **{best['distributed']:g}**, centralized eta_theta = "
        f"**{best['centralized']:g}**. Both algorithms were rerun at each chosen value on the {n_rep} report seeds "
        f"(none of them a selection seed). Samples per iteration: "
        + ", ".join(f"{a} {sorted({x for d in data['report'][a].values() for x in d['samples_per_iteration']})}"
                    for a in ALGORITHMS) + ".",
        "",
        md_table(head, rows_rep),
        "",
        md_table(["difference (Welch 95% CI, p)", *js, "mean over objectives"], rows_cmp),
        "",
        f"![J curves, each at its own best eta_theta]({rel[0]})",
        "",
        f"![grad norm, each at its own best eta_theta]({rel[1]})",
        "",
        "<details><summary>final J^m per report seed</summary>",
        "",
        md_table(["algorithm", "eta_theta", "seed", *[f"{j} (MC ± 1.96 SE)" for j in js]], rows_seed),
        "",
        "</details>",
    ])


def parse_floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def parse_ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main_eta_grid(args, quick: bool) -> int:
    grid = parse_floats(args.eta_grid)
    select_seeds = parse_ints(args.select_seeds)
    report_seeds = parse_ints(args.report_seeds)
    if set(select_seeds) & set(report_seeds):
        raise SystemExit("--select-seeds and --report-seeds must not overlap")
    eval_episodes = args.eval_episodes or (200 if quick else 2000)
    iterations = args.iterations or (15 if quick else AlgorithmParams().iterations)
    out_dir = (RESULTS / "quick" / "paper") if quick else (RESULTS / "paper")
    out_dir.mkdir(parents=True, exist_ok=True)
    info, cmd = machine_info(), command_line()
    start = time.perf_counter()
    data, section = eta_grid(grid, select_seeds, report_seeds, iterations, eval_episodes, out_dir, args.workers,
                             args.reuse)
    data.update({"benchmark": ETA_NAME, "command": cmd, "machine": info, "quick": quick, "iterations": iterations,
                 "eval_episodes": eval_episodes, "workers": args.workers,
                 "total_wall_s": time.perf_counter() - start})
    cells = [d for part in ("selection", "report") for a in ALGORITHMS for d in data[part][a].values()]
    n_reused, n_runs = sum(d["reused_runs"] for d in cells), sum(len(d["seeds"]) for d in cells)
    md = "\n".join([
        f"Command: `{cmd}` (total {data['total_wall_s'] / 60:.1f} min, {args.workers} worker processes)",
        "",
        machine_line(info),
        "",
        f"Setting: RunConfig defaults (N = 10 ring, kappa = 1, M = 3), T = {iterations}, both algorithms with the "
        f"same AlgorithmParams but eta_theta and the same sample budget. Final J^m: Monte Carlo with "
        f"{eval_episodes} episodes of the final policy theta_T, run to absorption (train()'s evaluation); θ_T̂: "
        f"the same for Algorithm 3's uniformly drawn iterate. The curves: the per-iteration estimate "
        f"(metrics.jsonl j_mean, B actor episodes of pi_theta_t) and ‖g_t‖, mean over the report seeds with a 95% "
        f"Student-t band."
        + (f" {n_reused} of the {n_runs} runs were read from the run directories of an earlier invocation with the "
           f"same config (--reuse; see the command lines next to the table)." if n_reused else ""),
        "",
        section,
    ])
    publish_study(ETA_NAME, quick, data, md)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, T = 15, 200 evaluation episodes")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (0..n-1); default 10 (quick: 2)")
    ap.add_argument("--eval-episodes", type=int, default=None, help="Monte Carlo episodes (default 2000)")
    ap.add_argument("--settings", default=",".join(SETTINGS), help=f"comma list of {', '.join(SETTINGS)}")
    ap.add_argument("--no-sweep", action="store_true", help="skip the centralized eta_theta sweep")
    ap.add_argument("--eta-grid", default=None, metavar="E1,E2,...",
                    help="eta_theta grid mode (e.g. " + ",".join(f"{e:g}" for e in ETA_GRID) + "): both algorithms "
                    "over the grid, each chosen on --select-seeds, reported on --report-seeds (block "
                    f"{ETA_NAME}); the other options but --quick, --eval-episodes, --iterations are ignored")
    ap.add_argument("--select-seeds", default=",".join(map(str, SELECT_SEEDS)), help="grid mode: selection seeds")
    ap.add_argument("--report-seeds", default=",".join(map(str, REPORT_SEEDS)), help="grid mode: report seeds")
    ap.add_argument("--iterations", type=int, default=None, help="T (default 300; quick: 15)")
    ap.add_argument("--workers", type=int, default=2, help="cells at once (default 2)")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="the main grid's study folder (default benchmarks/results/paper/runs/study, --quick "
                         "benchmarks/results/quick/paper/runs/study); running again continues it")
    ap.add_argument("--from", dest="from_", type=Path, default=None, metavar="DIR",
                    help="render the main grid's block from a finished study folder; run nothing")
    ap.add_argument("--reuse", action="store_true",
                    help="grid mode: read a complete earlier run of the same config and evaluation from its run "
                    "directory instead of training it again (e.g. after widening the grid)")
    args = ap.parse_args()
    quick = args.quick
    if args.eta_grid:
        return main_eta_grid(args, quick)
    settings = [s for s in args.settings.split(",") if s]
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        fail(NAME, f"unknown setting(s) {unknown}; choose from {list(SETTINGS)}")
    out_dir = (RESULTS / "quick" / "paper") if quick else (RESULTS / "paper")  # the plots and result files
    out_dir.mkdir(parents=True, exist_ok=True)
    folder = args.from_ or args.out or (out_dir / "runs" / "study")
    start = time.perf_counter()
    if args.from_ is None:
        wanted = {f"{st}-{a}" for st in settings for a in ALGORITHMS} | (set() if args.no_sweep else
                                                                         set(SWEEP_CONDITIONS))
        study = with_overrides(read_study("paper"), seeds=range(args.seeds or 2) if quick or args.seeds else None,
                               iterations=args.iterations or (15 if quick else None),
                               eval_episodes=args.eval_episodes or (200 if quick else None),
                               keep=lambda c: _expanded(c) <= wanted)
        if not any(c["name"] == study["baseline"] for c in study["condition"]):
            study["baseline"] = study["condition"][0]["name"]
        run_study(NAME, study, folder, args.workers)
    report = load_report(NAME, folder)
    seeds = report["seeds"]
    ran = {r["condition"] for r in report["cell_rows"]}
    first = next(r for r in report["cell_rows"])
    run_cfg = json.loads((folder / "runs" / f"{first['condition']}-s{first['seed']}" / "config.json").read_text())
    iterations = run_cfg["params"]["iterations"]
    eval_episodes = json.loads((folder / "cells" / f"{first['condition']}-s{first['seed']}.json").read_text())[
        "eval_episodes"]
    settings = [st for st in settings if {f"{st}-{a}" for a in ALGORITHMS} <= ran]
    quick = quick or iterations != AlgorithmParams().iterations  # a short grid's block goes to results/quick/
    out_dir = (RESULTS / "quick" / "paper") if quick else (RESULTS / "paper")
    out_dir.mkdir(parents=True, exist_ok=True)
    info = machine_info()
    cmd = command_line()
    n_seeds = len(seeds)
    data: dict = {"benchmark": NAME, "command": cmd, "machine": info, "quick": quick, "seeds": seeds,
                  "iterations": iterations, "eval_episodes": eval_episodes, "study": _rel(folder), "settings": {}}
    sections = []
    for setting in settings:
        overrides, title = SETTINGS[setting]
        stats, runs = run_setting(setting, overrides, seeds, iterations, eval_episodes, folder)
        pngs = plot(runs, out_dir, iterations, setting, title)
        stats["plots"] = [_rel(p) for p in pngs]
        data["settings"][setting] = stats
        sections.append(setting_markdown(setting, title, stats, pngs, n_seeds))
    if set(SWEEP_CONDITIONS) <= ran:
        reference = data["settings"].get("default")
        data["central_sweep"] = central_sweep(seeds, iterations, eval_episodes, folder, reference)
        sections.append(sweep_markdown(data["central_sweep"], reference, n_seeds))
    data["total_wall_s"] = time.perf_counter() - start
    md = "\n".join([
        f"Command: `{cmd}` (total {data['total_wall_s'] / 60:.1f} min); the cells are the study folder "
        f"`{data['study']}` (benchmarks/studies/paper.toml; `--from` renders this block from it)",
        "",
        machine_line(info),
        "",
        f"Setting: RunConfig defaults (N = 10 ring, kappa = 1, M = 3, starts b1..b5, b1..b5), T = {iterations}, "
        f"seeds {list(range(n_seeds))}, both algorithms with the same AlgorithmParams and the same sample budget. "
        f"J at t = 1 and the curves: the per-iteration estimate (metrics.jsonl j_mean, B actor episodes). Final "
        f"J^m: Monte Carlo with {eval_episodes} episodes of the final policy, run to absorption (train()'s "
        f"evaluation). ± is the 95% Student-t CI across seeds; wall time is IterationRecord.wall_time (it depends "
        f"on the other jobs on the shared cores; the cells ran {args.workers or 'CPU count'} at a time).",
        "",
        *[s + "\n" for s in sections],
    ])
    publish_study(NAME, quick, data, md)
    return 0


def _expanded(cond: dict) -> set[str]:
    """The names a condition table of paper.toml expands into."""
    from momarl.launch.study import expand

    return {name for name, _ in expand(cond)}


if __name__ == "__main__":
    raise SystemExit(main())
