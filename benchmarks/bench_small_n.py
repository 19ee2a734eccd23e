"""Benchmark c: N = 3 on a ring against the exact optimum.

For every seed:
  * theta_0 = DistributedEngine(env, params, seed).theta() before training (the distributed run's own start).
  * Reference = exact-gradient multi-gradient ascent from theta_0 on the joint MDP (coordinator_free.exact):
    grad J^m exact, lambda-hat = exact min-norm weights (coordinator_free.minnorm.min_norm_weights) of the
    exact gradients, theta += eta_theta * sum_m lambda_m grad J^m, run until the exact Pareto-stationarity
    min_lambda ||sum_m lambda_m grad J^m||^2 <= REF_TOL or REF_MAX_STEPS steps. Two variants:
      - "schedule" (primary): lambda follows update (17) with the distributed run's eta_lambda,t schedule
        (1/(t+1)^2) from lambda_0 = 1/M, so reference and distributed run share everything but the
        gradient estimates and the consensus;
      - "mgda": plain MGDA, lambda = lambda-hat at every step.
  * The distributed algorithm (in-process engine, all consensus through the in-memory transport) for
    T iterations; the exact J^m and the exact Pareto-stationarity of its final theta_T.
  * Gap closed = (lambda_ref . J(theta_T) - lambda_ref . J(theta_0)) / (lambda_ref . J(theta_ref) -
    lambda_ref . J(theta_0)), lambda_ref = the reference's final lambda. Targets: >= 0.9 and exact
    Pareto-stationarity of theta_T <= 1e-3.

Two hyper-parameter sets of the distributed algorithm (PARAM_SETS below): the defaults, and a set chosen
for N = 3 (documented there).

    python benchmarks/bench_small_n.py            # 10 seeds, both parameter sets
    python benchmarks/bench_small_n.py --quick    # 1 seed, few iterations (smoke test)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, ROOT, command_line, machine_info, machine_line, md_table, mean_ci95, publish  # noqa: E402

from coordinator_free.exact import JointMDP, evaluate, pareto_stationarity  # noqa: E402
from coordinator_free.minnorm import min_norm_weights  # noqa: E402
from coordinator_free.params import AlgorithmParams  # noqa: E402

try:  # the config moved from launch/config.py to agent_node/config.py, the env factory to env_server/factory.py
    from agent_node.config import EnvConfig  # noqa: E402
    from env_server.factory import build_env  # noqa: E402
except ImportError:  # before the move
    from launch.config import EnvConfig, build_env  # noqa: E402
from launch.engine import DistributedEngine  # noqa: E402

NAME = "bench_small_n"
N_AGENTS = 3
REF_TOL = 1e-9
REF_MAX_STEPS = 20_000
TARGET_GAP = 0.9
TARGET_PS = 1e-3

PARAM_SETS: dict[str, tuple[dict, str]] = {
    "default": ({}, "AlgorithmParams defaults (T = 300, B = 10 actor + 10 critic episodes, Algorithm 2, L = 40)"),
    "n3": (
        dict(iterations=600, actor_episodes=40, critic_episodes=40, consensus="gram", gram_solver="exact"),
        "chosen for N = 3: T = 600, 40 actor + 40 critic episodes per iteration, Gram mode with the exact "
        "min-norm solver (L = 40; on a 3-ring one averaging round is already the exact average); "
        "everything else default (eta_theta = 20, eta_lambda,t = 1/(t+1)^2, H = 20)",
    ),
}


def exact_ascent(mdp: JointMDP, theta0: np.ndarray, params: AlgorithmParams, mode: str, max_steps: int,
                 tol: float) -> dict:
    """Exact multi-gradient ascent from theta0; mode "schedule" (update (17)) or "mgda"."""
    m = mdp.n_objectives
    theta = theta0.copy()
    lam = np.full(m, 1.0 / m)
    trace = []
    start = time.perf_counter()
    step = 0
    for step in range(1, max_steps + 1):
        ev = evaluate(mdp, theta)
        flat = ev.grad.reshape(m, -1)
        lam_hat, ps = min_norm_weights(flat @ flat.T)
        if step == 1 or step % 100 == 0:
            trace.append((step, ev.J.tolist(), float(ps)))
        if ps <= tol:
            break
        if mode == "schedule":
            eta = params.eta_lambda_at(step)
            lam = (1.0 - eta) * lam + eta * lam_hat
        else:
            lam = lam_hat
        theta = theta + params.eta_theta * np.tensordot(lam, ev.grad, axes=1)
    ev = evaluate(mdp, theta)
    ps, _ = pareto_stationarity(ev.grad)
    return {"mode": mode, "steps": step, "theta": theta, "lam": lam, "J": ev.J, "ps": float(ps),
            "converged": bool(ps <= tol), "wall_s": time.perf_counter() - start, "trace": trace}


def weighted(lam: np.ndarray, j: np.ndarray) -> float:
    return float(np.asarray(lam) @ np.asarray(j))


def gap_closed(lam: np.ndarray, j0, j_end, j_ref) -> float:
    return (weighted(lam, j_end) - weighted(lam, j0)) / (weighted(lam, j_ref) - weighted(lam, j0))


def run_seed(env, mdp, pset: str, overrides: dict, seed: int, quick: bool, refs_cache: dict) -> dict:
    params = AlgorithmParams(**overrides)
    if quick:
        params = AlgorithmParams(**{**overrides, "iterations": 20})
    eng = DistributedEngine(env, params, seed)
    theta0 = eng.theta()
    key = (seed, theta0.tobytes(), params.eta_theta, params.eta_lambda)
    if key not in refs_cache:  # the same start theta (the init stream depends on the seed only)
        max_steps = 200 if quick else REF_MAX_STEPS
        refs_cache[key] = {mode: exact_ascent(mdp, theta0, params, mode, max_steps, REF_TOL)
                           for mode in ("schedule", "mgda")}
    refs = refs_cache[key]
    ev0 = evaluate(mdp, theta0)
    ps0, _ = pareto_stationarity(ev0.grad)
    ref = refs["schedule"]
    checkpoints = sorted({max(1, params.iterations * k // 20) for k in range(1, 21)})
    curve = []
    start = time.perf_counter()
    rec = None
    for t in range(1, params.iterations + 1):
        rec = eng.run_iteration(t)
        if t in checkpoints:
            ev = evaluate(mdp, eng.theta())
            ps, _ = pareto_stationarity(ev.grad)
            curve.append({"t": t, "J": ev.J.tolist(), "ps": float(ps),
                          "gap_closed": gap_closed(ref["lam"], ev0.J, ev.J, ref["J"])})
    wall = time.perf_counter() - start
    theta_t = eng.theta()
    ev_t = evaluate(mdp, theta_t)
    ps_t, lam_ps = pareto_stationarity(ev_t.grad)
    out = {
        "param_set": pset, "seed": seed, "iterations": params.iterations, "wall_s": wall,
        "samples_per_iteration": rec.samples, "J0": ev0.J.tolist(), "ps0": float(ps0),
        "J_final": ev_t.J.tolist(), "ps_final": float(ps_t), "ps_final_lambda": lam_ps.tolist(),
        "lam_final_distributed": rec.lam_mean, "lam_disagreement_final": rec.lam_disagreement,
        "curve": curve,
        "references": {mode: {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()
                              if k != "theta"} for mode, r in refs.items()},
    }
    for mode, r in refs.items():
        out[f"gap_closed_vs_{mode}"] = gap_closed(r["lam"], ev0.J, ev_t.J, r["J"])
    # Same, weighted with the distributed run's own final lambda (a check that the choice of weights matters).
    out["gap_closed_vs_schedule_own_lambda"] = gap_closed(np.asarray(rec.lam_mean), ev0.J, ev_t.J, ref["J"])
    t_hat_theta = eng.theta_at_t_hat()
    if t_hat_theta is not None:
        ev_h = evaluate(mdp, t_hat_theta)
        out["t_hat"] = eng.agents[0].t_hat
        out["J_t_hat"] = ev_h.J.tolist()
        out["ps_t_hat"] = float(pareto_stationarity(ev_h.grad)[0])
        out["gap_closed_t_hat_vs_schedule"] = gap_closed(ref["lam"], ev0.J, ev_h.J, ref["J"])
    out["meets_targets"] = bool(out["gap_closed_vs_schedule"] >= TARGET_GAP and out["ps_final"] <= TARGET_PS)
    return out


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = sorted({r["param_set"] for r in results}, key=list(PARAM_SETS).index)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for k, pset in enumerate(sets):
        colour = ("tab:blue", "tab:green", "tab:red")[k % 3]
        for r in results:
            if r["param_set"] != pset:
                continue
            t = [c["t"] for c in r["curve"]]
            label = pset if r["seed"] == min(x["seed"] for x in results if x["param_set"] == pset) else None
            axes[0].plot(t, [c["gap_closed"] for c in r["curve"]], color=colour, alpha=0.7, label=label)
            axes[1].plot(t, [max(c["ps"], 1e-14) for c in r["curve"]], color=colour, alpha=0.7, label=label)
    axes[0].axhline(TARGET_GAP, color="k", linestyle="--", linewidth=0.8)
    lowest = min(c["gap_closed"] for r in results for c in r["curve"])
    axes[0].set_ylim(max(-3.0, min(-0.1, lowest - 0.1)), 1.1)
    axes[0].set_title("gap closed to the exact reference (lambda_ref-weighted J)")
    axes[1].axhline(TARGET_PS, color="k", linestyle="--", linewidth=0.8)
    axes[1].set_yscale("log")
    axes[1].set_title("exact Pareto-stationarity of theta_t")
    for ax in axes:
        ax.set_xlabel("iteration t")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle("N = 3 ring, one line per seed (exact evaluation at 20 checkpoints)", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 seed, 20 iterations, reference capped at 200 steps")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds 0..n-1 (default 10, quick 1)")
    ap.add_argument("--param-sets", default=",".join(PARAM_SETS), help=f"comma list of {', '.join(PARAM_SETS)}")
    args = ap.parse_args()
    quick = args.quick
    n_seeds = args.seeds or (1 if quick else 10)
    psets = [p for p in args.param_sets.split(",") if p]
    if any(p not in PARAM_SETS for p in psets):
        ap.error(f"unknown parameter set; choose from {list(PARAM_SETS)}")
    info = machine_info()
    cmd = command_line()
    env = build_env(EnvConfig(n_agents=N_AGENTS))  # ring by default
    mdp = JointMDP(env)
    results, refs_cache = [], {}
    start = time.perf_counter()
    for pset in psets:
        for seed in range(n_seeds):
            r = run_seed(env, mdp, pset, PARAM_SETS[pset][0], seed, quick, refs_cache)
            results.append(r)
            print(f"[{pset}] seed {seed}: gap closed {r['gap_closed_vs_schedule']:.3f} (vs mgda "
                  f"{r['gap_closed_vs_mgda']:.3f}), ps {r['ps_final']:.2e}, J {np.round(r['J_final'], 3).tolist()}, "
                  f"ref J {np.round(r['references']['schedule']['J'], 3).tolist()} "
                  f"({r['references']['schedule']['steps']} steps), {r['wall_s']:.0f} s", flush=True)
    total = time.perf_counter() - start

    rows = []
    for r in results:
        ref, mg = r["references"]["schedule"], r["references"]["mgda"]
        rows.append([r["param_set"], r["seed"], " / ".join(f"{x:.3f}" for x in r["J0"]),
                     " / ".join(f"{x:.3f}" for x in ref["J"]) + f" ({ref['steps']} steps, ps {ref['ps']:.1e})",
                     " / ".join(f"{x:.3f}" for x in mg["J"]),
                     " / ".join(f"{x:.3f}" for x in r["J_final"]),
                     " / ".join(f"{x:.3f}" for x in ref["lam"]),
                     f"**{r['gap_closed_vs_schedule']:.3f}**", f"{r['gap_closed_vs_mgda']:.3f}",
                     f"{r['gap_closed_vs_schedule_own_lambda']:.3f}",
                     f"{r['ps0']:.1e}", f"**{r['ps_final']:.1e}**",
                     f"{r.get('ps_t_hat', float('nan')):.1e}",
                     "yes" if r["meets_targets"] else "no"])
    table = md_table(["params", "seed", "J(θ_0)", "J(θ_ref), schedule reference", "J, MGDA reference",
                      "J(θ_T) distributed",
                      "λ_ref", "gap closed (λ_ref)", "gap closed vs MGDA ref (its λ)",
                      "gap closed (own final λ)", "PS(θ_0)", "PS(θ_T)", "PS(θ_T̂)", "both targets met"], rows)
    srows = []
    for pset in psets:
        rs = [r for r in results if r["param_set"] == pset]
        g = mean_ci95([r["gap_closed_vs_schedule"] for r in rs])
        srows.append([pset, len(rs), rs[0]["iterations"], rs[0]["samples_per_iteration"],
                      f"{g[0]:.3f} ± {g[1]:.3f}" if len(rs) > 1 else f"{g[0]:.3f}",
                      f"{min(r['gap_closed_vs_schedule'] for r in rs):.3f}",
                      f"{sum(r['gap_closed_vs_schedule'] >= TARGET_GAP for r in rs)}/{len(rs)}",
                      f"{float(np.median([r['ps_final'] for r in rs])):.1e}",
                      f"{max(r['ps_final'] for r in rs):.1e}",
                      f"{sum(r['ps_final'] <= TARGET_PS for r in rs)}/{len(rs)}",
                      f"{sum(r['meets_targets'] for r in rs)}/{len(rs)}",
                      f"{float(np.mean([r['wall_s'] for r in rs])):.0f}"])
    summary = md_table(["params", "seeds", "T", "joint env steps / it.", "gap closed, mean (95% CI)",
                        "worst seed", f"seeds ≥ {TARGET_GAP}", "PS(θ_T) median", "PS(θ_T) worst",
                        f"seeds PS ≤ {TARGET_PS:g}", "both targets", "training wall [s]"], srows)
    pdesc = "\n".join(f"- `{k}`: {PARAM_SETS[k][1]}" for k in psets)
    out_dir = RESULTS / ("quick" if quick else "")
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / "small_n_convergence.png"
    plot(results, png)
    md = "\n".join([
        f"Command: `{cmd}` (total {total / 60:.1f} min)",
        "",
        machine_line(info),
        "",
        f"N = {N_AGENTS} ring (kappa = 1 covers everyone), seeds 0..{n_seeds - 1}; the joint MDP has "
        f"{mdp.n_states} reachable joint states. Reference: exact multi-gradient ascent from the distributed "
        f"run's θ_0 with update (17) and the same 1/(t+1)^2 schedule (\"schedule\"; plain MGDA in the "
        f"\"vs MGDA\" column), η_θ = 20, until PS ≤ {REF_TOL:g} (at most {REF_MAX_STEPS} steps). PS = exact "
        f"Pareto-stationarity min_λ ||Σ_m λ_m ∇J^m||². Gap closed weighted with the reference's final λ "
        f"(λ_ref), target ≥ {TARGET_GAP}; target PS(θ_T) ≤ {TARGET_PS:g}. J triples are J^1 / J^2 / J^3, exact.",
        "",
        "Parameter sets of the distributed run:",
        pdesc,
        "",
        summary,
        "",
        f"![N = 3 convergence](../{png.relative_to(ROOT).as_posix()})",
        "",
        "<details><summary>per seed</summary>",
        "",
        table,
        "",
        "</details>",
    ])
    data = {"benchmark": NAME, "command": cmd, "machine": info, "quick": quick, "n_agents": N_AGENTS,
            "joint_states": mdp.n_states, "ref_tol": REF_TOL, "ref_max_steps": REF_MAX_STEPS,
            "param_sets": {k: {"overrides": PARAM_SETS[k][0], "description": PARAM_SETS[k][1]} for k in psets},
            "results": results, "total_wall_s": total, "plot": str(png.relative_to(ROOT))}
    publish(NAME, quick, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
