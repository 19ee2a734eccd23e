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

Hyper-parameter sets of the distributed algorithm (PARAM_SETS below, `--param-sets`): the defaults (with the
trust region), the defaults without it, the paper preset, and a set chosen for N = 3 before the trust region.
A diagnosis (`diagnose`) measures the first iterations of the plain update (18) against the exact gradient.

    python -m benchmarks.bench_small_n --seeds 20  # default and no_trust_region, 20 seeds, + diagnosis
    python -m benchmarks.bench_small_n --quick    # 1 seed, few iterations (smoke test)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, ROOT, command_line, machine_info, machine_line, md_table, mean_ci95, publish
from momarl.coordinator_free.exact import JointMDP, evaluate, pareto_stationarity
from momarl.coordinator_free.minnorm import min_norm_weights
from momarl.coordinator_free.params import PRESETS, AlgorithmParams

try:  # the layouts this benchmark runs on (it compares checkouts side by side)
    from momarl.agent_node.runtime.envs import PathNetworkConfig
    from momarl.env_server.factory import build_env
except ImportError:
    try:
        from momarl.agent_node.runtime.config import EnvConfig as PathNetworkConfig
        from momarl.env_server.factory import build_env
    except ImportError:
        from momarl.launch.config import EnvConfig as PathNetworkConfig
        from momarl.launch.config import build_env
from momarl.launch.engine import DistributedEngine

NAME = "bench_small_n"
N_AGENTS = 3
REF_TOL = 1e-9
REF_MAX_STEPS = 20_000
TARGET_GAP = 0.9
TARGET_PS = 1e-3

PARAM_SETS: dict[str, tuple[dict, str]] = {
    "default": ({}, "AlgorithmParams defaults (T = 300, B = 10 actor + 10 critic episodes, Algorithm 2, L = 40, "
                    "trust region max_policy_kl = 0.2, actor_baseline = critic_value)"),
    "no_trust_region": (dict(max_policy_kl="off"), "the defaults without the trust region (max_policy_kl = off: "
                        "plain update (18), the defaults before the change)"),
    "no_baseline": (dict(actor_baseline="none"), "the defaults with the actor estimate (14) as printed "
                    "(actor_baseline = none, the defaults before the change)"),
    "own_lambda": (dict(lambda_consensus=False), "the defaults with update (17) on each agent's own lambda "
                   "(lambda_consensus = False, the defaults before the change)"),
    # The same two with lambda_0 moved by 4e-16 (a rounding-level change): after t ~ 40 a run is chaotic in such
    # changes, so these measure how much of a difference between two settings is one draw of that chaos.
    "default_perturbed": (dict(lambda_init=(1 / 3 + 4e-16, 1 / 3 - 4e-16, 1 / 3)),
                          "the defaults with lambda_0 = (1/3 + 4e-16, 1/3 - 4e-16, 1/3)"),
    "own_lambda_perturbed": (dict(lambda_consensus=False, lambda_init=(1 / 3 + 4e-16, 1 / 3 - 4e-16, 1 / 3)),
                             "own_lambda with lambda_0 = (1/3 + 4e-16, 1/3 - 4e-16, 1/3)"),
    "paper": (dict(PRESETS["paper"]), "the `paper` preset (constant eta_w, critic reset to w = 0, Metropolis "
              "averaging, no trust region; its policy is theta_T-hat, so see the PS(θ_T̂) / T-hat columns too)"),
    "n3": (
        dict(iterations=600, actor_episodes=40, critic_episodes=40, consensus="gram", gram_solver="exact",
             max_policy_kl="off"),
        "chosen for N = 3 before the trust region: T = 600, 40 actor + 40 critic episodes per iteration, Gram mode "
        "with the exact min-norm solver (L = 40; on a 3-ring one averaging round is already the exact average), no "
        "trust region; everything else default (eta_theta = 20, eta_lambda,t = 1/(t+1)^2, H = 20)",
    ),
}
DIAG_ITERATIONS = 10
DIAG_DRAWS = 200


def diagnose(env, mdp, seed: int) -> dict:
    """What the first iterations of the plain update (18) do (defaults without the trust region), by exact
    evaluation: the estimated direction's error against the exact one, the largest logit change of one step,
    and the saturation of the softmax at the agents' start nodes; plus the pure sampling noise of B actor
    episodes at theta_0 (the estimate (13)-(14) with the exact Q-hat (7) in place of the critic)."""
    from momarl.coordinator_free.actor import policy_gradient_estimate
    from momarl.coordinator_free.exact import action_averaged_q
    from momarl.coordinator_free.policy import sample_actions, softmax_policy

    params = AlgorithmParams(max_policy_kl="off")
    eng = DistributedEngine(env, params, seed)
    s0 = env.initial_states()
    n = env.n_agents
    rows = []
    for t in range(1, DIAG_ITERATIONS + 1):
        theta = eng.theta()
        ev = evaluate(mdp, theta)
        eng.run_iteration(t)
        lam = np.mean([a.lam for a in eng.agents], axis=0)
        d_est = (eng.theta() - theta) / params.eta_theta  # the plain (18): step / eta_theta = g_t
        d_ex = np.tensordot(lam, ev.grad, axes=1)
        pi = softmax_policy(eng.theta())[np.arange(n), s0]
        rows.append({"t": t, "grad_norm_exact": float(np.linalg.norm(d_ex)),
                     "grad_err_rel": float(np.linalg.norm(d_est - d_ex) / np.linalg.norm(d_ex)),
                     "cos": float((d_est * d_ex).sum() / (np.linalg.norm(d_est) * np.linalg.norm(d_ex))),
                     "max_logit_step": float(np.abs(eng.theta() - theta).max()),
                     "max_start_prob": pi.max(axis=1).tolist()})
    # Sampling noise alone at theta_0: B episodes of pi_theta with the exact Q-hat, DIAG_DRAWS repetitions.
    theta0 = DistributedEngine(env, params, seed).theta()
    ev0 = evaluate(mdp, theta0)
    lam0 = np.full(mdp.n_objectives, 1.0 / mdp.n_objectives)
    d_ex0 = np.tensordot(lam0, ev0.grad, axes=1)
    q_hat = [action_averaged_q(mdp, theta0, i, params.kappa) for i in range(n)]
    gamma = np.asarray(env.gamma)
    pi0 = softmax_policy(theta0)
    rng = np.random.default_rng(seed + 12345)
    errs = []
    b, horizon = params.actor_episodes, params.horizon
    for _ in range(DIAG_DRAWS):
        states = np.empty((b, horizon, n), dtype=np.int64)
        actions = np.empty_like(states)
        cur = np.repeat(s0[None], b, axis=0)
        for h in range(horizon):
            states[:, h] = cur
            actions[:, h] = sample_actions(pi0[np.arange(n), cur], rng)
            cur, _ = env.step(cur, actions[:, h], rng)
        idx = mdp.index(states.reshape(-1, n)).reshape(b, horizon)
        g = np.stack([policy_gradient_estimate(theta0[i], states[:, :, i], actions[:, :, i],
                                               q_hat[i][:, idx, actions[:, :, i]], gamma) for i in range(n)], axis=1)
        errs.append(np.linalg.norm(np.tensordot(lam0, g, axes=1) - d_ex0) / np.linalg.norm(d_ex0))
    return {"seed": seed, "rows": rows, "sampling_err_rel_exact_q": float(np.mean(errs)),
            "grad_norm_exact_0": float(np.linalg.norm(d_ex0))}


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


def t_hat_meets(r: dict) -> bool:
    return r.get("gap_closed_t_hat_vs_schedule", -1.0) >= TARGET_GAP and r.get("ps_t_hat", 1.0) <= TARGET_PS


def weighted(lam: np.ndarray, j: np.ndarray) -> float:
    return float(np.asarray(lam) @ np.asarray(j))


def gap_closed(lam: np.ndarray, j0, j_end, j_ref) -> float:
    return (weighted(lam, j_end) - weighted(lam, j0)) / (weighted(lam, j_ref) - weighted(lam, j0))


def run_seed(env, mdp, pset: str, overrides: dict, seed: int, quick: bool, refs_cache: dict,
             ref_modes: tuple[str, ...] = ("schedule", "mgda"), ref_tol: float = REF_TOL) -> dict:
    params = AlgorithmParams(**overrides)
    if quick:
        params = AlgorithmParams(**{**overrides, "iterations": 20})
    eng = DistributedEngine(env, params, seed)
    theta0 = eng.theta()
    key = (seed, theta0.tobytes(), params.eta_theta, params.eta_lambda)
    if key not in refs_cache:  # the same start theta (the init stream depends on the seed only)
        max_steps = 200 if quick else REF_MAX_STEPS
        refs_cache[key] = {mode: exact_ascent(mdp, theta0, params, mode, max_steps, ref_tol)
                           for mode in ref_modes}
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
    ap.add_argument("--param-sets", default="default,no_trust_region",
                    help=f"comma list of {', '.join(PARAM_SETS)}, each optionally with its own seed count "
                         "(name:n); default: default,no_trust_region")
    ap.add_argument("--agents", type=int, default=N_AGENTS,
                    help=f"N (default {N_AGENTS}); other N publish to bench_small_n_n<N> (results and doc block)")
    ap.add_argument("--no-mgda", action="store_true", help="skip the plain-MGDA reference (half the exact cost)")
    ap.add_argument("--ref-tol", type=float, default=REF_TOL,
                    help=f"stop the exact references at PS <= this (default {REF_TOL:g}; 1e-7 takes ~300 steps "
                         "instead of ~2600 and moves the reference's lambda_ref-weighted J by ~0.002)")
    ap.add_argument("--publish-as", default=None, metavar="NAME",
                    help="results files and doc block NAME instead of bench_small_n (a second table beside the main "
                         "one, e.g. the *_perturbed sets)")
    ap.add_argument("--diagnose-seeds", type=int, default=None,
                    help="seeds 0..n-1 of the first-iterations diagnosis of the plain update (default 10, quick 1)")
    args = ap.parse_args()
    quick = args.quick
    n_seeds = args.seeds or (1 if quick else 10)
    set_seeds = {}
    for item in (x for x in args.param_sets.split(",") if x):
        name, _, count = item.partition(":")
        set_seeds[name] = int(count) if count else n_seeds
    psets = list(set_seeds)
    if any(p not in PARAM_SETS for p in psets):
        ap.error(f"unknown parameter set; choose from {list(PARAM_SETS)}")
    info = machine_info()
    cmd = command_line()
    n_agents = args.agents
    name = NAME if n_agents == N_AGENTS else f"{NAME}_n{n_agents}"  # its own results files and doc block
    name = args.publish_as or name
    env = build_env(PathNetworkConfig(n_agents=n_agents))  # ring by default
    mdp_start = time.perf_counter()
    mdp = JointMDP(env)
    mdp_build_s = time.perf_counter() - mdp_start
    results, refs_cache = [], {}
    start = time.perf_counter()
    ref_modes = ("schedule",) if args.no_mgda else ("schedule", "mgda")
    for pset in psets:
        for seed in range(set_seeds[pset]):
            r = run_seed(env, mdp, pset, PARAM_SETS[pset][0], seed, quick, refs_cache, ref_modes, args.ref_tol)
            results.append(r)
            print(f"[{pset}] seed {seed}: gap closed {r['gap_closed_vs_schedule']:.3f} (vs mgda "
                  f"{r.get('gap_closed_vs_mgda', float('nan')):.3f}), ps {r['ps_final']:.2e}, "
                  f"J {np.round(r['J_final'], 3).tolist()}, "
                  f"ref J {np.round(r['references']['schedule']['J'], 3).tolist()} "
                  f"({r['references']['schedule']['steps']} steps), {r['wall_s']:.0f} s", flush=True)
    n_diag = args.diagnose_seeds if args.diagnose_seeds is not None else (1 if quick else 10)
    diags = [diagnose(env, mdp, seed) for seed in range(n_diag)]
    total = time.perf_counter() - start

    plain = {r["seed"]: r for r in results if r["param_set"] == "no_trust_region"}
    drows = []
    for d in diags:
        r1, r2, r10 = d["rows"][0], d["rows"][1], d["rows"][-1]
        outcome = plain.get(d["seed"])
        drows.append([d["seed"], f"{d['grad_norm_exact_0']:.3f}", f"{d['sampling_err_rel_exact_q']:.2f}",
                      f"{r1['grad_err_rel']:.2f}", f"{r1['cos']:.2f}",
                      f"{float(np.median([r['grad_err_rel'] for r in d['rows']])):.2f}",
                      f"{r1['max_logit_step']:.2f}",
                      " / ".join(f"{x:.2f}" for x in r2["max_start_prob"]),
                      " / ".join(f"{x:.2f}" for x in r10["max_start_prob"]),
                      "-" if outcome is None else f"{outcome['gap_closed_vs_schedule']:.3f}"])
    diag_table = md_table(["seed", "‖∇J_λ(θ_0)‖ exact", "sampling error alone, B = 10, exact Q̂ (mean of "
                           f"{DIAG_DRAWS})", "error of the run's g_1 (critic + sampling)", "cos(g_1, ∇J_λ)",
                           f"median error t ≤ {DIAG_ITERATIONS}", "largest logit change at t = 1",
                           "largest π(a, s_0) per agent after t = 2", f"after t = {DIAG_ITERATIONS}",
                           "final gap closed (no trust region)"], drows)

    rows = []
    for r in results:
        ref, mg = r["references"]["schedule"], r["references"].get("mgda", {"J": [float("nan")] * 3})
        rows.append([r["param_set"], r["seed"], " / ".join(f"{x:.3f}" for x in r["J0"]),
                     " / ".join(f"{x:.3f}" for x in ref["J"]) + f" ({ref['steps']} steps, ps {ref['ps']:.1e})",
                     " / ".join(f"{x:.3f}" for x in mg["J"]),
                     " / ".join(f"{x:.3f}" for x in r["J_final"]),
                     " / ".join(f"{x:.3f}" for x in ref["lam"]),
                     f"**{r['gap_closed_vs_schedule']:.3f}**", f"{r.get('gap_closed_vs_mgda', float('nan')):.3f}",
                     f"{r['gap_closed_vs_schedule_own_lambda']:.3f}",
                     f"{r['ps0']:.1e}", f"**{r['ps_final']:.1e}**",
                     f"{r.get('ps_t_hat', float('nan')):.1e}",
                     f"{r.get('gap_closed_t_hat_vs_schedule', float('nan')):.3f}",
                     "yes" if r["meets_targets"] else "no"])
    table = md_table(["params", "seed", "J(θ_0)", "J(θ_ref), schedule reference", "J, MGDA reference",
                      "J(θ_T) distributed",
                      "λ_ref", "gap closed (λ_ref)", "gap closed vs MGDA ref (its λ)",
                      "gap closed (own final λ)", "PS(θ_0)", "PS(θ_T)", "PS(θ_T̂)", "gap closed (θ_T̂)",
                      "both targets met"], rows)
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
                      f"{sum(r['gap_closed_vs_schedule'] < 0.5 for r in rs)}/{len(rs)}",
                      f"{sum(t_hat_meets(r) for r in rs)}/{len(rs)}",
                      f"{float(np.mean([r['wall_s'] for r in rs])):.0f}",
                      f"{float(np.mean([r['references']['schedule']['wall_s'] for r in rs])):.0f}"])
    summary = md_table(["params", "seeds", "T", "joint env steps / it.", "gap closed, mean (95% CI)",
                        "worst seed", f"seeds ≥ {TARGET_GAP}", "PS(θ_T) median", "PS(θ_T) worst",
                        f"seeds PS ≤ {TARGET_PS:g}", "both targets", "collapsed (gap < 0.5)",
                        "both targets with θ_T̂", "training wall [s]", "exact reference wall [s]"], srows)
    pdesc = "\n".join(f"- `{k}`: {PARAM_SETS[k][1]}" for k in psets)
    out_dir = RESULTS / ("quick" if quick else "")
    out_dir.mkdir(parents=True, exist_ok=True)
    png = out_dir / ("small_n_convergence.png" if n_agents == N_AGENTS else f"small_n{n_agents}_convergence.png")
    if args.publish_as:
        png = out_dir / f"{args.publish_as}_convergence.png"  # the main table keeps its own figure
    plot(results, png)
    md = "\n".join([
        f"Command: `{cmd}` (total {total / 60:.1f} min)",
        "",
        machine_line(info),
        "",
        f"N = {n_agents} ring (kappa = 1; for N = 3 that covers everyone), seeds "
        f"{', '.join(f'0..{n - 1} ({k})' for k, n in set_seeds.items())}; the joint MDP has "
        f"{mdp.n_states} reachable joint states (built in {mdp_build_s:.1f} s). Reference: exact multi-gradient "
        f"ascent from the distributed "
        f"run's θ_0 with update (17) and the same 1/(t+1)^2 schedule (\"schedule\"; plain MGDA in the "
        f"\"vs MGDA\" column), η_θ = 20, until PS ≤ {args.ref_tol:g} (at most {REF_MAX_STEPS} steps). PS = exact "
        f"Pareto-stationarity min_λ ||Σ_m λ_m ∇J^m||². Gap closed weighted with the reference's final λ "
        f"(λ_ref), target ≥ {TARGET_GAP}; target PS(θ_T) ≤ {TARGET_PS:g}. J triples are J^1 / J^2 / J^3, exact.",
        "",
        "Parameter sets of the distributed run:",
        pdesc,
        "",
        summary,
        "",
        f"![N = {n_agents} convergence](../{png.relative_to(ROOT).as_posix()})",
        "",
        *([f"Diagnosis of the plain update (18) (defaults without the trust region), first {DIAG_ITERATIONS} "
           "iterations, exact evaluation: error = ‖g − ∇J_λ‖ / ‖∇J_λ‖ of the λ-combined direction (g = the step / "
           "η_θ); largest π(a, s_0) = each agent's largest action probability at its start node s_0.",
           "",
           diag_table,
           ""] if diags else []),
        "<details><summary>per seed</summary>",
        "",
        table,
        "",
        "</details>",
    ])
    data = {"benchmark": name, "command": cmd, "machine": info, "quick": quick, "n_agents": n_agents,
            "mdp_build_s": mdp_build_s,
            "joint_states": mdp.n_states, "ref_tol": args.ref_tol, "ref_max_steps": REF_MAX_STEPS,
            "param_sets": {k: {"overrides": PARAM_SETS[k][0], "description": PARAM_SETS[k][1]} for k in psets},
            "results": results, "diagnosis": diags, "total_wall_s": total, "plot": str(png.relative_to(ROOT))}
    publish(name, quick, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
