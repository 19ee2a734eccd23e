"""Benchmark d: consensus cost of Algorithm 2 vs Gram mode, and the lambda-hat difference between them.

1. Cost per policy iteration: one iteration of DistributedEngine on the default setting (N = 10 ring,
   kappa = 1) per consensus mode and L (consensus_rounds): IterationRecord.messages_per_agent and
   bytes_per_agent (the in-memory transport encodes every payload with the wire codec, so the bytes are
   real), neighbour-exchange rounds per iteration, and wall time per iteration (median of a few).
2. lambda-hat on the same, real gradients: a default distributed run (Algorithm 2, seed 0) is trained for
   T iterations; at CHECKPOINTS the local gradient estimates g_{i,t}^m of every agent are captured (the
   bench wraps each agent's _algorithm2 to copy its input; the algorithm is unchanged). On each captured
   set and each L, the lambda-hat step alone is re-run through a fresh in-memory transport by the lockstep
   driver (as tests/test_algorithm.py::_lambda_hats does) with Algorithm 2, Gram mode + Frank-Wolfe
   (K_lambda = 10, the same iterates as Algorithm 2 under exact consensus) and Gram mode + the exact
   min-norm solver. Reported: max_i ||lambda-hat_i^alg2 - lambda-hat_i^gram||_1, disagreement between
   agents, the distance to the centralized values (Frank-Wolfe / exact min-norm on the full Gram matrix
   sum_i G_i), the relative sub-optimality in problem (15), and messages / bytes of the consensus alone.

    python -m benchmarks.bench_consensus            # T = 300, L in 0..160
    python -m benchmarks.bench_consensus --quick    # T = 20, fewer L (smoke test)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks._common import command_line, machine_info, machine_line, md_table, publish
from momarl.agent_node.runtime.envs import PathNetworkConfig
from momarl.coordinator_free.agent import DistributedAgent, NeighbourRequest
from momarl.coordinator_free.minnorm import frank_wolfe_weights, min_norm_weights
from momarl.coordinator_free.params import AlgorithmParams
from momarl.env_server.factory import (
    build_env,
    env_spec_of,
)
from momarl.launch.engine import DistributedEngine, run_lockstep
from momarl.launch.memory_exchange import InMemoryTransport

NAME = "bench_consensus"
L_VALUES = (0, 1, 2, 5, 10, 20, 40, 80, 160)
METHODS = {
    "alg2": dict(consensus="algorithm2"),
    "gram_fw": dict(consensus="gram", gram_solver="frank_wolfe"),
    "gram_exact": dict(consensus="gram", gram_solver="exact"),
}


def iteration_cost(env, l_rounds: int, method: str, iters: int) -> dict:
    params = AlgorithmParams(consensus_rounds=l_rounds, **METHODS[method])
    eng = DistributedEngine(env, params, 0)
    walls, cpus, rec = [], [], None
    rounds = {"n": 0}
    real_exchange = eng.transport.exchange

    def counting_exchange(*args, **kwargs):
        rounds["n"] += 1
        return real_exchange(*args, **kwargs)

    eng.transport.exchange = counting_exchange
    for t in range(1, iters + 1):
        c0 = time.process_time()
        rec = eng.run_iteration(t)
        cpus.append(time.process_time() - c0)
        walls.append(rec.wall_time)
    return {"method": method, "L": l_rounds, "messages_per_agent": rec.messages_per_agent,
            "bytes_per_agent": rec.bytes_per_agent, "exchange_rounds_per_iteration": rounds["n"] / iters,
            "wall_per_it_median": float(np.median(walls)), "cpu_per_it_median": float(np.median(cpus)),
            "iterations_timed": iters}


def capture_gradients(env, iterations: int, checkpoints: tuple[int, ...]) -> tuple[dict, dict]:
    """Train the default distributed run; return {t: [g_flat of agent i]} at the checkpoints and run info."""
    params = AlgorithmParams(iterations=iterations)
    eng = DistributedEngine(env, params, 0)
    store: dict[int, dict[int, np.ndarray]] = {t: {} for t in checkpoints}
    lam_hat_run: dict[int, np.ndarray] = {}

    def wrap(agent):
        original = agent._algorithm2

        def capturing(t, g_flat, missing=None):
            if t in store:
                store[t][agent.id] = np.array(g_flat, copy=True)
            return (yield from original(t, g_flat, missing))

        agent._algorithm2 = capturing  # instance attribute: only this bench's engine is affected

    for a in eng.agents:
        wrap(a)
    j = {}
    for t in range(1, iterations + 1):
        rec = eng.run_iteration(t)
        if t in store:
            lam_hat_run[t] = np.stack([a.last_report.lambda_hat for a in eng.agents])
            j[t] = rec.j_mean
    grads = {t: [store[t][i] for i in range(env.n_agents)] for t in checkpoints}
    return grads, {"lambda_hat_in_run": lam_hat_run, "j_estimate": j}


def lambda_hats(env, g_local: list[np.ndarray], params: AlgorithmParams) -> tuple[np.ndarray, InMemoryTransport]:
    """The lambda-hat step alone for every agent, through a fresh in-memory transport (lockstep)."""
    spec = env_spec_of(env)
    agents = [DistributedAgent(i, env.graph, spec, params, seed=0) for i in range(env.n_agents)]
    transport = InMemoryTransport(env.n_agents, [a.neighbours for a in agents])

    def serve(reqs):
        assert all(isinstance(r, NeighbourRequest) for r in reqs)
        inbox = transport.exchange({i: r.outgoing for i, r in enumerate(reqs)})
        return [inbox[i] for i in range(len(reqs))]

    method = "_algorithm2" if params.consensus == "algorithm2" else "_gram_mode"
    gens = [getattr(a, method)(1, g_local[i]) for i, a in enumerate(agents)]
    return np.array([lam_hat for lam_hat, _ in run_lockstep(gens, serve)]), transport  # (lambda-hat, lambda_{t-1})


def compare(env, g_local: list[np.ndarray], l_values, k_lambda: int) -> list[dict]:
    gram = sum(g @ g.T for g in g_local)  # Gram matrix of the concatenated gradient
    lam_star, j_star = min_norm_weights(gram)
    lam_fw = frank_wolfe_weights(gram, k_lambda)

    def subopt(lams):  # relative sub-optimality in (15), worst agent
        return float(max((lam @ gram @ lam - j_star) / j_star for lam in lams))

    def direction(lams):  # the ascent direction the agents would take: block i is sum_m lam_i^m g_i^m
        return np.concatenate([lams[i] @ g_local[i] for i in range(len(g_local))])

    d_star = direction(np.repeat(lam_star[None], len(g_local), axis=0))
    d_scale = float(np.linalg.norm(d_star))

    rows = []
    for l_rounds in l_values:
        res, cost = {}, {}
        for method, kw in METHODS.items():
            lams, tr = lambda_hats(env, g_local, AlgorithmParams(consensus_rounds=l_rounds, k_lambda=k_lambda, **kw))
            res[method] = lams
            cost[method] = (float(tr.messages_sent.mean()), float(tr.bytes_sent.mean()))
        a2, gf, ge = res["alg2"], res["gram_fw"], res["gram_exact"]
        rows.append({
            "L": l_rounds,
            "alg2_vs_gram_fw_max_l1": float(np.abs(a2 - gf).sum(axis=1).max()),
            "alg2_vs_gram_exact_max_l1": float(np.abs(a2 - ge).sum(axis=1).max()),
            "alg2_disagreement": float(np.abs(a2 - a2.mean(axis=0)).sum(axis=1).max()),
            "gram_fw_disagreement": float(np.abs(gf - gf.mean(axis=0)).sum(axis=1).max()),
            "alg2_vs_central_fw_max_l1": float(np.abs(a2 - lam_fw).sum(axis=1).max()),
            "gram_fw_vs_central_fw_max_l1": float(np.abs(gf - lam_fw).sum(axis=1).max()),
            "gram_exact_vs_lambda_star_max_l1": float(np.abs(ge - lam_star).sum(axis=1).max()),
            "direction_alg2_vs_gram_fw_rel": float(np.linalg.norm(direction(a2) - direction(gf)) / d_scale),
            "direction_alg2_vs_star_rel": float(np.linalg.norm(direction(a2) - d_star) / d_scale),
            "direction_gram_exact_vs_star_rel": float(np.linalg.norm(direction(ge) - d_star) / d_scale),
            "alg2_subopt": subopt(a2), "gram_fw_subopt": subopt(gf), "gram_exact_subopt": subopt(ge),
            "consensus_messages_per_agent": {m: c[0] for m, c in cost.items()},
            "consensus_bytes_per_agent": {m: c[1] for m, c in cost.items()},
            "lambda_hat_alg2_agent0": a2[0].tolist(), "lambda_hat_gram_fw_agent0": gf[0].tolist(),
            "lambda_hat_gram_exact_agent0": ge[0].tolist(),
        })
    return [{"lambda_star": lam_star.tolist(), "j_star": j_star, "lambda_central_fw": lam_fw.tolist(),
             "local_gram_spread": float(np.std([np.linalg.norm(g @ g.T) for g in g_local])
                                        / np.mean([np.linalg.norm(g @ g.T) for g in g_local]))}, rows]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="T = 20, L in (0, 5, 40), 1 timed iteration")
    args = ap.parse_args()
    quick = args.quick
    info = machine_info()
    cmd = command_line()
    env = build_env(PathNetworkConfig())  # defaults: N = 10 ring
    defaults = AlgorithmParams()
    iterations = 20 if quick else defaults.iterations
    checkpoints = (1, 10, 20) if quick else (1, 10, 100, 300)
    l_values = (0, 5, 40) if quick else L_VALUES
    timed = 1 if quick else 10
    start = time.perf_counter()

    costs = [iteration_cost(env, l_rounds, m, timed) for l_rounds in l_values for m in ("alg2", "gram_fw")]
    print("per-iteration cost measured", flush=True)
    grads, run_info = capture_gradients(env, iterations, checkpoints)
    print("gradients captured", flush=True)
    comparisons = {}
    for t in checkpoints:
        head, rows = compare(env, grads[t], l_values, defaults.k_lambda)
        comparisons[t] = {**head, "rows": rows,
                          "lambda_hat_in_run_agent0": run_info["lambda_hat_in_run"][t][0].tolist()}
        print(f"t = {t}: compared", flush=True)
    total = time.perf_counter() - start

    crow = []
    by = {(c["method"], c["L"]): c for c in costs}
    for l_rounds in l_values:
        a, g = by[("alg2", l_rounds)], by[("gram_fw", l_rounds)]
        crow.append([l_rounds, f"{a['exchange_rounds_per_iteration']:.0f}", f"{g['exchange_rounds_per_iteration']:.0f}",
                     f"{a['messages_per_agent']:.0f}", f"{g['messages_per_agent']:.0f}",
                     f"{a['bytes_per_agent']:.0f}", f"{g['bytes_per_agent']:.0f}",
                     f"{a['cpu_per_it_median']:.4f}", f"{g['cpu_per_it_median']:.4f}",
                     f"{a['wall_per_it_median']:.4f}", f"{g['wall_per_it_median']:.4f}"])
    cost_table = md_table(["L", "neighbour rounds / it, Alg. 2", "… Gram", "messages / agent / it, Alg. 2",
                           "… Gram", "bytes / agent / it, Alg. 2", "… Gram", "CPU s / it, Alg. 2", "… Gram",
                           "wall s / it, Alg. 2", "… Gram"], crow)
    consensus_only = comparisons[checkpoints[0]]["rows"]
    orow = [[r["L"], f"{r['consensus_messages_per_agent']['alg2']:.0f}",
             f"{r['consensus_messages_per_agent']['gram_fw']:.0f}",
             f"{r['consensus_bytes_per_agent']['alg2']:.0f}", f"{r['consensus_bytes_per_agent']['gram_fw']:.0f}"]
            for r in consensus_only]
    only_table = md_table(["L", "messages / agent, Alg. 2", "… Gram", "bytes / agent, Alg. 2", "… Gram"], orow)
    lam_tables = []
    for t in checkpoints:
        c = comparisons[t]
        rows = [[r["L"], f"**{r['alg2_vs_gram_fw_max_l1']:.2e}**", f"{r['alg2_vs_gram_exact_max_l1']:.2e}",
                 f"{r['alg2_disagreement']:.2e}", f"{r['gram_fw_disagreement']:.2e}",
                 f"{r['alg2_vs_central_fw_max_l1']:.2e}", f"{r['gram_fw_vs_central_fw_max_l1']:.2e}",
                 f"{r['gram_exact_vs_lambda_star_max_l1']:.2e}",
                 f"**{r['direction_alg2_vs_gram_fw_rel']:.2e}**", f"{r['direction_alg2_vs_star_rel']:.2e}",
                 f"{r['direction_gram_exact_vs_star_rel']:.2e}",
                 f"{r['alg2_subopt']:.2e}", f"{r['gram_fw_subopt']:.2e}", f"{r['gram_exact_subopt']:.2e}"]
                for r in c["rows"]]
        lam_tables.append("\n".join([
            f"Gradients of iteration t = {t}: λ* (exact min-norm of Σ_i G_i) = "
            f"{' / '.join(f'{x:.3f}' for x in c['lambda_star'])}, centralized Frank-Wolfe (K = "
            f"{defaults.k_lambda}) = {' / '.join(f'{x:.3f}' for x in c['lambda_central_fw'])}; "
            f"J*(15) = {c['j_star']:.3e}.",
            "",
            md_table(["L", "max_i ‖λ̂_i Alg.2 − λ̂_i Gram-FW‖₁", "… vs Gram-exact", "disagreement Alg. 2",
                      "disagreement Gram-FW", "Alg. 2 vs central FW", "Gram-FW vs central FW",
                      "Gram-exact vs λ*", "‖d Alg.2 − d Gram-FW‖/‖d*‖", "‖d Alg.2 − d*‖/‖d*‖",
                      "‖d Gram-exact − d*‖/‖d*‖", "rel. subopt. (15) Alg. 2", "… Gram-FW", "… Gram-exact"], rows),
        ]))
    md = "\n".join([
        f"Command: `{cmd}` (total {total / 60:.1f} min)",
        "",
        machine_line(info),
        "",
        f"Default setting (N = 10 ring, kappa = 1, M = 3, K_lambda = {defaults.k_lambda}), seed 0. "
        f"Consensus protocol: the default `consensus_protocol = {defaults.consensus_protocol!r}` (on this "
        "fault-free ring every agent has degree 2, so its averaging weights equal the Metropolis weights (16)). "
        "**Per policy iteration** (IterationRecord of one engine iteration; includes the kappa x relay_repeats = "
        f"{defaults.kappa * defaults.relay_repeats} relay rounds of trajectories; CPU and wall time: median of "
        f"{timed} iterations):",
        "",
        cost_table,
        "",
        "**Consensus step alone** (the lambda-hat step re-run through a fresh transport; per agent):",
        "",
        only_table,
        "",
        f"**λ̂ on the same real gradients** (captured from a default Algorithm 2 run of T = {iterations} "
        "iterations; max over agents; disagreement = max_i ‖λ̂_i − mean_j λ̂_j‖₁; relative sub-optimality "
        "= (λ̂ᵀGλ̂ − J*)/J*, worst agent, G = Σ_i G_i; d = the ascent direction the agents take, block i = "
        "Σ_m λ̂_i^m g_i^m, d* = the one of λ*):",
        "",
        *[t + "\n" for t in lam_tables],
    ])
    data = {"benchmark": NAME, "command": cmd, "machine": info, "quick": quick, "iterations": iterations,
            "checkpoints": list(checkpoints), "L_values": list(l_values), "iteration_costs": costs,
            "comparisons": {str(t): c for t, c in comparisons.items()},
            "j_estimate_at_checkpoints": {str(t): v for t, v in run_info["j_estimate"].items()},
            "total_wall_s": total}
    publish(NAME, quick, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
