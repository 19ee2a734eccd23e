"""Benchmark: the algorithm under injected link faults, Metropolis vs robust ratio consensus.

1. In-process engine (`DistributedEngine` with `FaultConfig`; the same seeded fault model as `momarl launch`),
   default setting (N = 10 ring, kappa = 1, M = 3, T = 300, K_lambda = 10, L = 40; Algorithm 2), drop rates
   0 / 10 / 30 / 50 % on every directed agent-agent link, both consensus protocols, SEEDS seeds each (the
   fault seed = the run seed). Reported: final J^m (Monte Carlo, EVAL_EPISODES episodes of theta_T to
   absorption), its relative change vs the fault-free run of the same protocol, lambda-hat disagreement
   max_i ||lambda-hat_i - mean_j lambda-hat_j||_1 per iteration (median / fraction above 1e-3 / max over the
   T iterations, mean over seeds), the same for lambda_{i,T} of update (17) at the end, messages lost per
   agent and iteration, and the in-process wall time per iteration. A second block repeats drop 0 and 30 %
   with L = 150 rounds.
   Delays do not change the in-process result as long as they are below faults.round_timeout_ms (200 ms
   default): checked bit for bit for 20 and 100 ms at 30 % drop.
2. Launched runs (`momarl launch` over Zenoh) under the same faults are measured at the default setting, both
   round schedules side by side, by benchmarks/bench_rounds.py (this script's earlier launched part ran a short
   setting and extrapolated to the default; it is gone).

    python benchmarks/bench_faults.py            # everything (about 40 min on 2 shared cores)
    python benchmarks/bench_faults.py --quick    # T = 20, 1 seed (smoke test)
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import command_line, machine_info, machine_line, md_table, mean_ci95, publish  # noqa: E402

NAME = "bench_faults"
DROPS = (0.0, 0.1, 0.3, 0.5)
PROTOCOLS = ("metropolis", "ratio")
EVAL_EPISODES = 1000


# ----------------------------------------------------------------------------- 1. in-process
def inprocess_job(job: dict) -> dict:
    from momarl.agent_node.envs import PathNetworkConfig
    from momarl.agent_node.faults import FaultConfig, LinkFaults
    from momarl.coordinator_free.params import AlgorithmParams
    from momarl.env_server.factory import build_env
    from momarl.launch.engine import DistributedEngine
    from momarl.launch.run import final_evaluation

    env = build_env(PathNetworkConfig())
    params = AlgorithmParams(iterations=job["T"], consensus_protocol=job["protocol"], consensus_rounds=job["L"],
                             relay_repeats=job.get("relay_repeats", 2),
                             lambda_consensus=job.get("lambda_consensus", AlgorithmParams.lambda_consensus))
    faults = None
    if job["drop"] > 0 or job.get("delay_ms", 0) > 0:
        faults = FaultConfig(seed=job["seed"], links=LinkFaults(drop=job["drop"], delay_ms=job.get("delay_ms", 0)))
    eng = DistributedEngine(env, params, job["seed"], faults)
    calls: list = []
    for a in eng.agents:
        _capture_consensus(a, calls)
    recs, errors = [], []
    for t in range(1, job["T"] + 1):
        recs.append(eng.run_iteration(t))
        errors.append(_consensus_error(calls))
        calls.clear()
    lam = np.stack([a.lam for a in eng.agents])
    theta = eng.theta()
    out = {**job,
           "lam_hat_disagreement": [r.lam_disagreement for r in recs],
           "consensus_disagreement": [r.consensus_disagreement for r in recs],
           "consensus_error": errors,
           "lam_final_disagreement": float(np.abs(lam - lam.mean(axis=0)).sum(axis=1).max()),
           "messages_lost_per_agent": float(np.mean([r.messages_lost for r in recs]) / env.n_agents),
           "messages_per_agent": float(np.mean([r.messages_per_agent for r in recs])),
           "wall_per_it": float(np.median([r.wall_time for r in recs])),
           "theta_digest": float(np.abs(theta).sum())}
    if job.get("evaluate", True):
        ev = final_evaluation(env, theta, EVAL_EPISODES, job["seed"] + 1_000_003)
        out["final_J"] = list(ev["mean"])
    if not job.get("evaluate", True) or job.get("keep_theta"):
        out["theta"] = theta
    return out


def _capture_consensus(agent, calls: list) -> None:
    """Record every consensus run's input and output (the bench's view; the algorithm is unchanged)."""
    orig = agent._consensus

    def wrapped(t, phase, rnd0, value, key, missing):
        out = yield from orig(t, phase, rnd0, value, key, missing)
        calls.append((rnd0, agent.id, np.array(value, dtype=np.float64), np.array(out, dtype=np.float64)))
        return out

    agent._consensus = wrapped


def _consensus_error(calls: list) -> float:
    """Median over this iteration's consensus runs of max_i |out_i - exact mean of the inputs|_inf / |mean|_inf."""
    runs: dict = {}
    for rnd0, _i, v_in, v_out in calls:
        runs.setdefault(rnd0, []).append((v_in, v_out))
    errs = []
    for items in runs.values():
        mean = np.mean([v for v, _ in items], axis=0)
        scale = float(np.abs(mean).max())
        if scale > 0:
            errs.append(max(float(np.abs(o - mean).max()) for _, o in items) / scale)
    return float(np.median(errs)) if errs else 0.0


def summarize(results: list[dict], groups: list[tuple[str, str, int, tuple]], L: int) -> tuple[list[list], dict]:
    """groups: (label, protocol, relay_repeats, drops). The fault-free reference of every group is its protocol's
    run with relay_repeats = 2 (without loss relay_repeats changes nothing: nothing is re-sent)."""
    rows, data = [], {}
    by: dict = {}
    for r in results:
        if r["L"] == L:
            by.setdefault((r["protocol"], r.get("relay_repeats", 2), r["drop"]), []).append(r)
    for label, proto, repeats, drops in groups:
        base = np.mean([r["final_J"] for r in by[(proto, 2, 0.0)]], axis=0)
        for drop in drops:
            rs = by[(proto, repeats if drop > 0 else 2, drop)]
            js = np.array([r["final_J"] for r in rs])
            jm = [mean_ci95(js[:, m]) for m in range(js.shape[1])]
            rel = (js.mean(axis=0) - base) / np.abs(base)
            jbar = js.mean(axis=1)  # mean over the M objectives, per seed (a scalar across Pareto points)
            jbar_m, jbar_h = mean_ci95(jbar)
            jbar_rel = (jbar_m - base.mean()) / abs(base.mean())
            dis = np.array([r["lam_hat_disagreement"] for r in rs])
            cdis = np.array([r["consensus_disagreement"] for r in rs])
            cerr = np.array([r["consensus_error"] for r in rs]) if "consensus_error" in rs[0] else np.full(1, np.nan)
            d = {
                "final_J_mean": js.mean(axis=0).tolist(), "final_J_ci95": [h for _, h in jm],
                "rel_change_vs_fault_free": rel.tolist(),
                "mean_J": jbar_m, "mean_J_ci95": jbar_h, "mean_J_rel_change_vs_fault_free": jbar_rel,
                "lam_hat_dis_median": float(np.median(dis)), "lam_hat_dis_frac_above_1e-3": float((dis > 1e-3).mean()),
                "lam_hat_dis_max": float(dis.max()), "lam_hat_dis_last50_max": float(dis[:, -50:].max()),
                "consensus_dis_median": float(np.median(cdis)),
                "consensus_error_median": float(np.median(cerr)),
                "lam_final_dis_max": float(max(r["lam_final_disagreement"] for r in rs)),
                "messages_lost_per_agent": float(np.mean([r["messages_lost_per_agent"] for r in rs])),
                "messages_per_agent": float(np.mean([r["messages_per_agent"] for r in rs])),
                "wall_per_it": float(np.median([r["wall_per_it"] for r in rs])), "seeds": len(rs),
            }
            data[f"{label}/drop{drop}/L{L}"] = d
            j_cell = " / ".join(f"{m:.3f} ± {h:.3f}" if np.isfinite(h) else f"{m:.3f}" for m, h in jm)
            jbar_cell = f"{jbar_m:.3f} ± {jbar_h:.3f}" if np.isfinite(jbar_h) else f"{jbar_m:.3f}"
            rows.append([label, f"{drop:.0%}", j_cell, " / ".join(f"{x:+.1%}" for x in rel), jbar_cell,
                         f"{jbar_rel:+.1%}",
                         f"{d['lam_hat_dis_median']:.1e}", f"{d['lam_hat_dis_frac_above_1e-3']:.1%}",
                         f"{d['lam_hat_dis_max']:.2f}", f"{d['lam_final_dis_max']:.1e}",
                         f"{d['consensus_dis_median']:.1e}", f"{d['consensus_error_median']:.1e}",
                         f"{d['messages_lost_per_agent']:.0f}",
                         f"{d['wall_per_it']:.3f}"])
    return rows, data


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="T = 20, 1 seed, drops 0 / 30 %%")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per in-process configuration (default 3)")
    ap.add_argument("--workers", type=int, default=2, help="in-process runs in parallel (default 2)")
    ap.add_argument("--seeds-l150", type=int, default=1, help="seeds of the L = 150 block (default 1)")
    ap.add_argument("--render-only", type=Path, metavar="JSON",
                    help="re-render the tables from a results file of an earlier run (no measurement)")
    args = ap.parse_args()
    if args.render_only:
        import json

        data = json.loads(args.render_only.read_text())
        publish(NAME, data["quick"], data, render(data))
        return 0
    quick = args.quick
    info = machine_info()
    cmd = command_line()
    start = time.perf_counter()
    T = 20 if quick else 300
    seeds = list(range(1 if quick else args.seeds))
    drops = (0.0, 0.3) if quick else DROPS
    jobs = [{"protocol": p, "drop": d, "L": 40, "seed": s, "T": T} for p in PROTOCOLS for d in drops for s in seeds]
    jobs += [{"protocol": "ratio", "drop": 0.3, "L": 40, "seed": s, "T": T, "relay_repeats": 4} for s in seeds]
    seeds150 = seeds[:args.seeds_l150]
    jobs += [{"protocol": p, "drop": d, "L": 150, "seed": s, "T": T} for p in PROTOCOLS for d in (0.0, 0.3)
             for s in seeds150]
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers) as pool:
        results = []
        for k, r in enumerate(pool.imap_unordered(inprocess_job, jobs), 1):
            results.append(r)
            print(f"[{k}/{len(jobs)}] {r['protocol']} drop {r['drop']} L {r['L']} seed {r['seed']}: "
                  f"J {np.round(r['final_J'], 3).tolist()} {r['wall_per_it']:.3f} s/it", flush=True)
    t_inproc = time.perf_counter() - start

    # delays below the deadline change nothing in-process (bit for bit)
    delay_check = {}
    base = inprocess_job({"protocol": "ratio", "drop": 0.3, "L": 40, "seed": 0, "T": 10, "evaluate": False})
    for d in (20, 100):
        r = inprocess_job({"protocol": "ratio", "drop": 0.3, "L": 40, "seed": 0, "T": 10, "evaluate": False,
                           "delay_ms": d})
        delay_check[d] = bool(np.array_equal(r["theta"], base["theta"]))

    total = time.perf_counter() - start
    data = {"machine": info, "command": cmd, "quick": quick, "T": T, "seeds": seeds, "seeds150": seeds150,
            "drops": list(drops), "inprocess": results, "delay_check_identical": delay_check,
            "inprocess_s": t_inproc, "total_s": total}
    for r in data["inprocess"]:
        r.pop("theta", None)
    publish(NAME, quick, data, render(data))
    return 0


def render(data: dict) -> str:
    info, cmd, T = data["machine"], data["command"], data["T"]
    seeds, seeds150, drops = data["seeds"], data["seeds150"], tuple(data["drops"])
    results = data["inprocess"]
    delay_check = {int(k): v for k, v in data["delay_check_identical"].items()}
    total, t_inproc = data["total_s"], data["inprocess_s"]
    groups = [(p, p, 2, drops) for p in PROTOCOLS] + [("ratio, relay_repeats = 4", "ratio", 4, (0.3,))]
    rows40, data40 = summarize(results, groups, 40)
    rows150, data150 = summarize(results, [(p, p, 2, (0.0, 0.3)) for p in PROTOCOLS], 150)
    data["summary_L40"], data["summary_L150"] = data40, data150
    headers = ["protocol", "drop", "final J^1 / J^2 / J^3 (MC, ± 95% CI over seeds)", "vs fault-free (J^1/J^2/J^3)",
               "mean_m J^m", "vs fault-free",
               "λ̂ disagr. median", "iterations with λ̂ disagr. > 1e-3", "λ̂ disagr. max", "λ_{i,T} disagr. (17)",
               "consensus rel. spread median", "consensus error vs exact average, median",
               "messages lost / agent / it", "wall s / it (in-process)"]
    r30 = data40.get("ratio/drop0.3/L40", {})
    r30_150 = data150.get("ratio/drop0.3/L150", {})
    md = "\n".join([
        f"Command: `{cmd}` (total {total / 60:.1f} min; in-process part {t_inproc / 60:.1f} min)"
        + (" (rendered without its launched rows: an extrapolation of a short setting, superseded by "
           "benchmarks/bench_rounds.py at the default setting)" if "launched" in data else ""),
        "",
        machine_line(info),
        "",
        f"**In-process engine**, default setting (N = 10 ring, kappa = 1, Algorithm 2 with K_lambda = 10, T = {T}), "
        f"drop probability on every directed agent-agent link, seeds {seeds} (fault seed = run seed), final J^m "
        f"from {EVAL_EPISODES} Monte Carlo episodes of θ_T. λ̂ disagreement = max_i ‖λ̂_i − mean_j λ̂_j‖₁ "
        "(IterationRecord.lam_disagreement) over all T iterations and seeds; λ_{i,T} = the agents' λ of update "
        "(17) at the end; consensus rel. spread = IterationRecord.consensus_disagreement (relative spread between "
        "agents of the averaged y of the last Frank-Wolfe step); consensus error = max_i ‖y_i(L) − mean_j y_j(0)‖_∞ / "
        "‖mean_j y_j(0)‖_∞ per consensus run (how far each agent's result is from the exact average of the inputs), "
        "median over all runs; mean_m J^m = the average of the three objectives (per seed; the runs end at "
        "different Pareto trade-offs between J^2 and J^3, so a single objective varies much more across seeds).",
        "",
        "L = 40 consensus rounds (the default):",
        "",
        md_table(headers, rows40),
        "",
        f"L = 150 consensus rounds (seeds {seeds150}):",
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
        "Delays in the in-process engine: with 30 % drop, ratio consensus, 10 iterations, θ with every message "
        f"delayed by 20 ms identical to no delay: **{delay_check[20]}**; by 100 ms: **{delay_check[100]}** "
        "(both below round_timeout_ms = 200; a copy later than that would be missing).",
    ])
    return md


if __name__ == "__main__":
    sys.exit(main())
