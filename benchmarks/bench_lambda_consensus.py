"""Benchmark: what params.lambda_consensus changes (a departure from the paper; README "Choices").

With lambda_consensus (the default) every agent's lambda_{i,t-1} rides along in the iteration's consensus runs
and update (17) starts from its consensus estimate; without it (the paper as printed) from the agent's own
lambda_{i,t-1}. In-process engine (the seeded fault model of `momarl launch`, lockstep semantics), default
setting (N = 10 ring, kappa = 1, Algorithm 2 with K_lambda = 10, L = 40, ratio consensus, T = 300), drop 0 / 30 /
50 % on every directed agent-agent link, both settings, SEEDS seeds each (fault seed = run seed). Reported:
final J^m (Monte Carlo, 1000 episodes of theta_T), lambda_{i,T} disagreement max_i ||lambda_i - mean||_1 at the
end, the lambda-hat disagreement over the iterations, and, fault-free, how far theta_T of the two settings is
apart (rounding only: the lambdas agree, and their consensus estimate equals them up to rounding).

    python -m benchmarks.bench_lambda_consensus [--seeds 3] [--workers 2]    # about 20 min on 2 shared cores
    python -m benchmarks.bench_lambda_consensus --quick                      # T = 20, 1 seed
    python -m benchmarks.bench_lambda_consensus --render-only benchmarks/results/bench_lambda_consensus.json
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks._common import command_line, machine_info, machine_line, md_table, mean_ci95, publish

NAME = "bench_lambda_consensus"
DROPS = (0.0, 0.3, 0.5)
EVAL_EPISODES = 1000


# One in-process run with the consensus runs recorded (the engine is unchanged; the wrapper only watches).
def inprocess_job(job: dict) -> dict:
    from momarl.agent_node.runtime.envs import PathNetworkConfig
    from momarl.agent_node.runtime.faults import FaultConfig, LinkFaults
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




def _job(job: dict) -> dict:
    r = inprocess_job(job)
    theta = r.pop("theta", None)
    if theta is not None:
        r["theta_list"] = np.asarray(theta).tolist()
    return r


def render(data: dict) -> str:
    res = data["runs"]
    seeds = data["seeds"]
    rows = []
    for drop in data["drops"]:
        for on in (True, False):
            rs = sorted((r for r in res if r["drop"] == drop and r["lambda_consensus"] == on), key=lambda r: r["seed"])
            if not rs:
                continue
            J = np.array([r["final_J"] for r in rs])
            cells = []
            for m in range(J.shape[1]):
                mu, half = mean_ci95(J[:, m])
                cells.append(f"{mu:.3f} ± {half:.3f}")
            mu, half = mean_ci95(J.mean(axis=1))
            lam_end = [r["lam_final_disagreement"] for r in rs]
            hat = [x for r in rs for x in r["lam_hat_disagreement"]]
            rows.append([f"{'on (default)' if on else 'off (as printed)'}", f"{drop:.0%}", " / ".join(cells),
                         f"{mu:.3f} ± {half:.3f}", ", ".join(f"{x:.1e}" for x in lam_end), f"{max(lam_end):.1e}",
                         f"{np.mean(np.array(hat) > 1e-3):.1%}", f"{max(hat):.2f}"])
    out = [f"Command: `{data['command']}` (total {data['total_s'] / 60:.1f} min)", "", machine_line(data["machine"]),
           "", f"Setting: defaults (N = 10 ring, kappa = 1, Algorithm 2, K_lambda = 10, L = 40, ratio consensus), "
           f"T = {data['T']}, seeds {seeds} (fault seed = run seed), in-process engine; final J^m = Monte Carlo of "
           "theta_T (1000 episodes); ± = 95 % CI over seeds.", "",
           md_table(["lambda_consensus", "drop", "final J^1 / J^2 / J^3", "mean_m J^m", "lambda_{i,T} disagreement "
                     "per seed", "max", "iterations with lambda-hat disagr. > 1e-3", "lambda-hat disagr. max"], rows)]
    if data.get("fault_free_theta_max_diff") is not None:
        out += ["", "Fault-free, seed 0, T = {T}: max |theta_T(on) - theta_T(off)| = {d:.1e}; final J equal to the "
                "last digit: {eq}.".format(T=data["T"], d=data["fault_free_theta_max_diff"],
                                           eq=data["fault_free_J_equal"])]
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="T = 20, 1 seed")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--render-only", type=Path, metavar="JSON", help="re-render the block from a results file")
    args = ap.parse_args()
    if args.render_only:
        import json

        data = json.loads(args.render_only.read_text())
        publish(NAME, data["quick"], data, render(data))
        return 0
    info, cmd, start = machine_info(), command_line(), time.perf_counter()
    T = 20 if args.quick else 300
    seeds = list(range(1 if args.quick else args.seeds))
    jobs = [{"protocol": "ratio", "drop": d, "L": 40, "seed": s, "T": T, "lambda_consensus": on,
             "keep_theta": d == 0.0 and s == 0} for d in DROPS for on in (True, False) for s in seeds]
    runs = []
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for k, r in enumerate(pool.imap_unordered(_job, jobs), 1):
            runs.append(r)
            print(f"[{k}/{len(jobs)}] lambda_consensus {r['lambda_consensus']} drop {r['drop']} seed {r['seed']}: "
                  f"J {np.round(r['final_J'], 3).tolist()} lambda_T disagreement {r['lam_final_disagreement']:.1e}",
                  flush=True)
    data = {"machine": info, "command": cmd, "quick": args.quick, "T": T, "seeds": seeds, "drops": list(DROPS),
            "runs": runs, "total_s": time.perf_counter() - start}
    ff = {r["lambda_consensus"]: r for r in runs if r["drop"] == 0.0 and r["seed"] == 0}
    if len(ff) == 2 and all("theta_list" in r for r in ff.values()):
        data["fault_free_theta_max_diff"] = float(np.abs(np.array(ff[True]["theta_list"])
                                                         - np.array(ff[False]["theta_list"])).max())
        data["fault_free_J_equal"] = ff[True]["final_J"] == ff[False]["final_J"]
    for r in runs:
        r.pop("theta_list", None)
    publish(NAME, args.quick, data, render(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
