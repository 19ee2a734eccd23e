"""Why an N = 3 run can end below its start, measured against the exact gradient (coordinator_free.exact).

For every seed and parameter set, the in-process engine runs T iterations; before and after every iteration the
joint MDP gives the exact quantities at theta_t:

  J_t                  exact J^m(theta_t) (M,)
  cos_est              cos(g_t, grad J_lambda(theta_t)): g_t = the run's direction (step / (c eta_theta), c the
                       trust region's factor), grad J_lambda = sum_m lambda_t^m grad J^m, lambda_t the agents' mean
  cos_critic           cos(E[g_t | critic], grad J_lambda): the estimate's expectation over the actor episodes
                       with this iteration's critic (the exact gradient formula with Q-hat = the critic;
                       what the critic's error alone does to the direction)
  cos_sampling         cos(g_t, E[g_t | critic]) (what the B actor episodes' sampling alone does)
  q_err, adv_err       the critic against the exact Q-hat (7): RMS over (s, a_i) weighted by the discounted
                       visitation mu(s) pi_i(a_i|s_i) of Q and of the advantage Q - sum_a pi Q, relative to
                       the RMS of the exact Q (q_err) and of the exact advantage (adv_err); mean over agents
                       and objectives
  cons_err             max_i ||lambda-hat_i - mean_j lambda-hat_j||_1 (Algorithm 2's disagreement)
  dJ_lin               the first-order prediction grad J^m . (theta_{t+1} - theta_t) of the step's change of J^m

A run "ends below its start" if J^m(theta_T) < J^m(theta_0) for some m. Runs are cached one JSON per
(set, seed) under benchmarks/results/collapse_runs/; `--render-only` rebuilds table and figure from the cache.

    nice -n 10 python -m benchmarks.bench_collapse --sets default --seeds 0-99
    python -m benchmarks.bench_collapse --sets default,baseline --seeds 0-99 --render-only --figure docs/collapse.png
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, command_line, machine_info, machine_line, md_table, mean_ci95
from benchmarks.bench_small_n import exact_ascent, gap_closed
from momarl.agent_node.runtime.envs import PathNetworkConfig
from momarl.coordinator_free.exact import JointMDP, evaluate, pareto_stationarity
from momarl.coordinator_free.params import PRESETS, AlgorithmParams
from momarl.env_server.factory import build_env
from momarl.launch.engine import DistributedEngine

N_AGENTS = 3
CACHE = RESULTS / "collapse_runs"

SETS: dict[str, tuple[dict, str]] = {
    "default": ({}, "AlgorithmParams defaults"),
    "no_baseline": (dict(actor_baseline="none"), "the defaults with the actor estimate (14) as printed "
                    "(actor_baseline = none)"),
    "baseline": (dict(actor_baseline="critic_value"), "the defaults with the critic's own value "
                 "sum_a pi(a|s) Q-hat(s, a) subtracted in (14) (actor_baseline = critic_value)"),
    "paper": (dict(PRESETS["paper"]), "the paper preset"),
}


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    return out


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float((a * b).sum() / (na * nb)) if na > 0 and nb > 0 else float("nan")


def critic_table(agent, mdp: JointMDP) -> np.ndarray:
    """The agent's critic Q-hat over every reachable joint state and own action: (M, n_states, A)."""
    members = np.asarray(agent.members)
    n_a = mdp.n_local_actions
    ms = mdp.states[:, members]  # (n, |N_i|)
    keys = agent.features.keys(ms[:, None, :].repeat(n_a, axis=1), np.broadcast_to(np.arange(n_a), (len(ms), n_a)))
    return agent.critic.values(keys[..., None])


def run_seed(env, mdp: JointMDP, overrides: dict, seed: int, iterations: int | None) -> dict:
    params = AlgorithmParams(**({**overrides, "iterations": iterations} if iterations else overrides))
    eng = DistributedEngine(env, params, seed)
    n, m = env.n_agents, env.n_objectives
    s0 = env.initial_states()
    rows = []
    theta = eng.theta()
    start = time.perf_counter()
    for t in range(1, params.iterations + 1):
        probs = mdp.resolve_probs(theta)
        ev = evaluate(mdp, theta)
        ctx = mdp.context(probs)
        rec = eng.run_iteration(t)
        new = eng.theta()
        lam = np.mean([a.lam for a in eng.agents], axis=0)
        scales = np.array([a.last_report.step_scale for a in eng.agents])
        g = (new - theta) / (params.eta_theta * scales[:, None, None])
        exact = np.tensordot(lam, ev.grad, axes=1)  # (N, S, A)
        pi_s = ctx.pi_s
        w = ctx.mu.T  # (M, n)
        g_crit = np.empty_like(exact)
        q_err, adv_err = [], []
        for i, agent in enumerate(eng.agents):
            qc = critic_table(agent, mdp)  # (M, n, A)
            qe = ctx.q_action_averaged(i, agent.members).transpose(2, 0, 1)
            g_crit[i] = np.tensordot(lam, ctx.grad_from_q(i, qc.transpose(1, 2, 0)), axes=1)
            wt = w[:, :, None] * pi_s[None, :, i, :]  # (M, n, A)
            vc = (pi_s[None, :, i, :] * qc).sum(-1, keepdims=True)
            ve = (pi_s[None, :, i, :] * qe).sum(-1, keepdims=True)
            for k in range(m):
                q_err.append(np.sqrt((wt[k] * (qc[k] - qe[k]) ** 2).sum() / (wt[k] * qe[k] ** 2).sum()))
                ae = qe[k] - ve[k]
                adv_err.append(np.sqrt((wt[k] * (qc[k] - vc[k] - ae) ** 2).sum() / max((wt[k] * ae**2).sum(), 1e-300)))
        lam_hats = np.array([a.last_report.lambda_hat for a in eng.agents])
        rows.append({
            "t": t, "J": ev.J.tolist(), "cos_est": _cos(g, exact), "cos_critic": _cos(g_crit, exact),
            "cos_sampling": _cos(g, g_crit), "grad_norm": float(np.linalg.norm(exact)),
            "est_norm": float(np.linalg.norm(g)), "q_err": float(np.mean(q_err)), "adv_err": float(np.mean(adv_err)),
            "cons_err": float(np.abs(lam_hats - lam_hats.mean(0)).sum(1).max()),
            "lam_disagreement": rec.lam_disagreement, "lam": lam.tolist(),
            "dJ_lin": [float((ev.grad[k] * (new - theta)).sum()) for k in range(m)],
            "step_scale_min": float(scales.min()),
            "max_start_prob": float(np.max(probs[np.arange(n), s0])),
        })
        theta = new
    wall = time.perf_counter() - start
    ev_t = evaluate(mdp, theta)
    ps_t, _ = pareto_stationarity(ev_t.grad)
    ref = reference(mdp, seed, DistributedEngine(env, params, seed).theta(), params)
    return {"seed": seed, "overrides": overrides, "iterations": params.iterations, "wall_s": wall,
            "J0": rows[0]["J"], "J_final": ev_t.J.tolist(), "ps_final": float(ps_t), "rows": rows,
            "ref_J": ref["J"], "ref_lam": ref["lam"],
            "gap_closed": gap_closed(np.asarray(ref["lam"]), rows[0]["J"], ev_t.J, ref["J"])}


def reference(mdp: JointMDP, seed: int, theta0: np.ndarray, params: AlgorithmParams) -> dict:
    """bench_small_n's exact reference from theta_0 ("schedule", PS <= 1e-7), cached per seed and start."""
    f = CACHE / "reference" / f"{seed}.json"
    if f.exists():
        ref = json.loads(f.read_text())
        if np.array_equal(np.asarray(ref["theta0"]), theta0) and ref["eta_theta"] == params.eta_theta:
            return ref
    r = exact_ascent(mdp, theta0, params, "schedule", 20_000, 1e-7)
    ref = {"theta0": theta0.tolist(), "eta_theta": params.eta_theta, "J": r["J"].tolist(), "lam": r["lam"].tolist(),
           "ps": r["ps"], "steps": r["steps"]}
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(json.dumps(ref))
    return ref


def below_start(r: dict) -> bool:
    return bool(np.any(np.asarray(r["J_final"]) < np.asarray(r["J0"])))


def load(pset: str, seed: int) -> dict | None:
    f = CACHE / pset / f"{seed}.json"
    return json.loads(f.read_text()) if f.exists() else None


def series(r: dict, key: str) -> np.ndarray:
    return np.array([row[key] for row in r["rows"]], dtype=float)


def smooth(x: np.ndarray, k: int = 10) -> np.ndarray:
    if len(x) < k:
        return x
    c = np.convolve(np.nan_to_num(x), np.ones(k) / k, mode="valid")
    return np.concatenate([np.full(k - 1, np.nan), c])


def plot(groups: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("J", "exact mean_m J^m(θ_t)"), ("cos_est", "cos(g_t, ∇J_λ) (10-it. mean)"),
              ("cos_critic", "cos(E[g_t | critic], ∇J_λ) (10-it. mean)"),
              ("adv_err", "critic's advantage error (rel. RMS)"), ("est_norm", "‖g_t‖ / ‖∇J_λ‖"),
              ("max_start_prob", "largest π(a | s_0) over agents")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    colours = {0: "tab:red", 1: "tab:blue", 2: "tab:green", 3: "tab:purple"}
    for gi, (label, runs) in enumerate(groups.items()):
        for k, r in enumerate(runs):
            t = series(r, "t")
            for ax, (key, title) in zip(axes.flat, panels, strict=True):
                if key == "J":
                    y = np.array([np.mean(row["J"]) for row in r["rows"]])
                elif key == "est_norm":
                    y = series(r, "est_norm") / series(r, "grad_norm")
                else:
                    y = series(r, key)
                if key.startswith("cos"):
                    y = smooth(y)
                ax.plot(t, y, color=colours[gi % 4], alpha=0.6, lw=0.9, label=label if k == 0 else None)
                ax.set_title(title, fontsize="small")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("iteration t")
    axes[1, 0].set_yscale("log")
    axes[1, 1].set_yscale("log")
    axes[0, 0].legend(fontsize="small")
    fig.suptitle("N = 3 ring: runs that end below their start against runs that do not (exact evaluation)",
                 fontsize="small")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summarize(pset: str, runs: list[dict]) -> list:
    bad = [r for r in runs if below_start(r)]
    both = sum(r["ps_final"] <= 1e-3 and r["gap_closed"] >= 0.9 for r in runs)
    return [pset, len(runs), f"{len(bad)}", " ".join(str(r["seed"]) for r in bad) or "-",
            f"{sum(r['ps_final'] <= 1e-3 for r in runs)}/{len(runs)}",
            f"{sum(r['gap_closed'] >= 0.9 for r in runs)}/{len(runs)}", f"{both}/{len(runs)}",
            "{:.3f} ± {:.3f}".format(*mean_ci95([r["gap_closed"] for r in runs])),
            f"{min(r['gap_closed'] for r in runs):.3f}",
            "{:.3f} ± {:.3f}".format(*mean_ci95([np.mean(r["J_final"]) for r in runs])),
            f"{float(np.mean([r['wall_s'] for r in runs])):.0f}"]


def phase_table(groups: dict[str, list[dict]]) -> str:
    """Per group: the diagnostics' mean over runs in iteration windows."""
    windows = [(1, 10), (11, 40), (41, 100), (101, 300)]
    rows = []
    for label, runs in groups.items():
        if not runs:
            continue
        for lo, hi in windows:
            sel = [[row for row in r["rows"] if lo <= row["t"] <= hi] for r in runs]
            sel = [s for s in sel if s]
            if not sel:
                continue

            def avg(key, sel=sel):
                return float(np.nanmean([np.nanmean([row[key] for row in s]) for s in sel]))

            drop = float(np.mean([sum(min(0.0, float(np.mean(b["J"]) - np.mean(a["J"])))
                                      for a, b in zip(s[:-1], s[1:], strict=True)) for s in sel]))
            rows.append([label, len(runs), f"{lo}..{hi}", f"{avg('cos_est'):.3f}", f"{avg('cos_critic'):.3f}",
                         f"{avg('cos_sampling'):.3f}",
                         f"{ratio(sel):.1f}",
                         f"{avg('q_err'):.2f}", f"{avg('adv_err'):.2f}", f"{avg('cons_err'):.1e}", f"{drop:+.3f}",
                         f"{avg('step_scale_min'):.2f}"])
    return md_table(["runs", "n", "iterations", "cos(g_t, ∇J_λ)", "cos(E[g|critic], ∇J_λ)", "cos(g_t, E[g|critic])",
                     "‖g_t‖/‖∇J_λ‖", "critic Q error (rel.)", "critic advantage error (rel.)",
                     "consensus error of λ̂", "sum of falls of mean J in the window", "smallest step factor c"],
                    rows)


def ratio(sel: list[list[dict]]) -> float:
    return float(np.nanmean([np.nanmean([row["est_norm"] / row["grad_norm"] for row in s]) for s in sel]))


def falls(r: dict, k: int = 3) -> str:
    """The k iterations where mean J fell most: t (fall, first-order prediction)."""
    j = np.array([np.mean(row["J"]) for row in r["rows"]] + [np.mean(r["J_final"])])
    d = np.diff(j)
    order = np.argsort(d)[:k]
    return ", ".join(f"t={int(i) + 1} ({d[i]:+.3f}, pred. {np.mean(r['rows'][i]['dJ_lin']):+.3f}, "
                     f"cos {r['rows'][i]['cos_est']:+.2f})" for i in order)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="default", help=f"comma list of {', '.join(SETS)}, each optionally with "
                    "its own seeds after a colon (no_baseline:0-29)")
    ap.add_argument("--seeds", default="0-99", help="seeds, e.g. 0-99 or 0,4,7")
    ap.add_argument("--iterations", type=int, default=None, help="T (default: the parameter set's)")
    ap.add_argument("--render-only", action="store_true", help="only render from the cached runs")
    ap.add_argument("--rerun", action="store_true", help="rerun cached runs")
    ap.add_argument("--figure", default=None, help="write the figure here (default benchmarks/results/collapse.png)")
    ap.add_argument("--out", default="collapse", help="results name under benchmarks/results/ (json, md)")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    set_seeds = {}
    for item in (x for x in args.sets.split(",") if x):
        name, _, which = item.partition(":")
        set_seeds[name] = parse_seeds(which) if which else seeds
    sets = list(set_seeds)
    if any(s not in SETS for s in sets):
        ap.error(f"unknown set; choose from {list(SETS)}")
    env = build_env(PathNetworkConfig(n_agents=N_AGENTS))
    mdp = JointMDP(env)
    start = time.perf_counter()
    if not args.render_only:
        order = sorted({s for v in set_seeds.values() for s in v})
        for seed in order:  # seed by seed, so an interrupted run leaves paired results
            for pset in (p for p in sets if seed in set_seeds[p]):
                (CACHE / pset).mkdir(parents=True, exist_ok=True)
                if load(pset, seed) is not None and not args.rerun:
                    continue
                r = run_seed(env, mdp, SETS[pset][0], seed, args.iterations)
                (CACHE / pset / f"{seed}.json").write_text(json.dumps(r))
                print(f"[{pset}] seed {seed}: J0 {np.round(r['J0'], 3).tolist()} -> "
                      f"{np.round(r['J_final'], 3).tolist()} ps {r['ps_final']:.1e} gap {r['gap_closed']:.3f} "
                      f"{'BELOW START' if below_start(r) else ''} ({r['wall_s']:.0f} s)", flush=True)
    runs = {p: [r for s in set_seeds[p] if (r := load(p, s)) is not None] for p in sets}
    srows = [summarize(p, rs) for p, rs in runs.items() if rs]
    groups: dict[str, list[dict]] = {}
    for p, rs in runs.items():
        groups[f"{p}: below start"] = [r for r in rs if below_start(r)]
        groups[f"{p}: the others"] = [r for r in rs if not below_start(r)]
    fig_groups = {}
    first = sets[0]
    bad = groups[f"{first}: below start"]
    good = groups[f"{first}: the others"][: max(len(bad), 5)]
    fig_groups[f"{first}, ends below start ({len(bad)})"] = bad
    fig_groups[f"{first}, the others (first {len(good)})"] = good
    for p in sets[1:]:
        bad_seeds = {b["seed"] for b in bad}
        fig_groups[f"{p}, same seeds as the first group"] = [r for r in runs[p] if r["seed"] in bad_seeds]
    fig = Path(args.figure) if args.figure else RESULTS / f"{args.out}.png"
    plot(fig_groups, fig)
    fall_rows = [[p, r["seed"], " / ".join(f"{x:.3f}" for x in r["J0"]), " / ".join(f"{x:.3f}" for x in r["J_final"]),
                  falls(r)] for p, rs in runs.items() for r in rs if below_start(r)]
    md = "\n".join([
        f"Command: `{command_line()}` ({(time.perf_counter() - start) / 60:.1f} min)", "",
        machine_line(machine_info()), "",
        "Parameter sets: " + "; ".join(f"`{p}` = {SETS[p][1]}" for p in sets), "",
        md_table(["set", "seeds", "runs ending below J(θ_0) in some objective", "which", "PS(θ_T) ≤ 1e-3",
                  "gap closed ≥ 0.9", "both", "gap closed, mean (95% CI)", "worst gap",
                  "mean over objectives of J(θ_T), exact", "training + diagnosis wall [s]"], srows), "",
        phase_table({k: v for k, v in groups.items() if v}), "",
        f"![collapse]({fig.as_posix()})", "",
        md_table(["set", "seed", "J(θ_0)", "J(θ_T)", "the three steps where mean J fell most (fall, first-order "
                  "prediction ∇J·Δθ, cos(g_t, ∇J_λ))"], fall_rows) if fall_rows else "",
    ])
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{args.out}.md").write_text(md + "\n")
    keep = ("seed", "J0", "J_final", "ps_final", "gap_closed", "ref_J", "ref_lam", "wall_s", "iterations")
    summary = {"command": command_line(), "machine": machine_info(),
               "runs": {p: [{k: r[k] for k in keep} for r in rs] for p, rs in runs.items()}}
    (RESULTS / f"{args.out}.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
