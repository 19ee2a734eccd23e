"""Benchmark: how fast two runs that differ by rounding drift apart (N = 3 ring, the setting of section c).

For each seed, three in-process engines side by side, T iterations: `on` (the defaults, lambda_consensus), `off`
(lambda_consensus = False) and `off_moved` (off with lambda_0 moved by 4e-16). On a 3-ring one averaging round is
the exact average, so `on` and `off` differ by rounding only. Per checkpoint iteration t: max |theta_on -
theta_off|, max |lambda_on - lambda_off|, max |lambda-hat_on - lambda-hat_off|, sum(lambda_on) - 1 (largest
|.| over agents), the same theta distance for off against off_moved, and ||g_t|| of each run; and the mean growth
factor of the theta distance per iteration while it is below 1e-3.

    python -m benchmarks.bench_chaos [--seeds 1 2] [--T 300]    # about 1 min
    python -m benchmarks.bench_chaos --quick                   # seed 1, T = 30
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks._common import command_line, machine_info, machine_line, md_table, publish
from momarl.coordinator_free.graph import ring
from momarl.coordinator_free.params import AlgorithmParams
from momarl.env_server.path_network import PathNetworkEnv
from momarl.launch.engine import DistributedEngine

NAME = "bench_chaos"
MOVED = (1 / 3 + 4e-16, 1 / 3 - 4e-16, 1 / 3)
CHECKPOINTS = (1, 2, 5, 10, 20, 30, 40, 50, 60, 80, 100, 150, 200, 250, 300)


def _lam(eng) -> np.ndarray:
    return np.array([a.lam for a in eng.agents])


def run_seed(seed: int, T: int) -> dict:
    env = PathNetworkEnv(n_agents=3, graph=ring(3))
    engines = {"on": DistributedEngine(env, AlgorithmParams(iterations=T), seed),
               "off": DistributedEngine(env, AlgorithmParams(iterations=T, lambda_consensus=False), seed),
               "off_moved": DistributedEngine(env, AlgorithmParams(iterations=T, lambda_consensus=False,
                                                                   lambda_init=MOVED), seed)}
    rows, dist = [], []
    for t in range(1, T + 1):
        recs = {k: e.run_iteration(t) for k, e in engines.items()}
        d = float(np.abs(engines["on"].theta() - engines["off"].theta()).max())
        dist.append(d)
        if t in CHECKPOINTS or t == T:
            lam_hat = {k: np.array([a.last_report.lambda_hat for a in e.agents]) for k, e in engines.items()}
            rows.append({
                "t": t, "theta_on_off": d,
                "lambda_on_off": float(np.abs(_lam(engines["on"]) - _lam(engines["off"])).max()),
                "lambda_hat_on_off": float(np.abs(lam_hat["on"] - lam_hat["off"]).max()),
                "lambda_sum_on": float(np.abs(_lam(engines["on"]).sum(axis=1) - 1).max()),
                "theta_off_moved": float(np.abs(engines["off"].theta() - engines["off_moved"].theta()).max()),
                "g_norm": {k: float(r.g_norm) for k, r in recs.items()}})
    small = [k for k, x in enumerate(dist) if 0 < x < 1e-3]
    growth = float((dist[small[-1]] / dist[small[0]]) ** (1 / (small[-1] - small[0]))) if len(small) > 1 else None
    return {"seed": seed, "T": T, "rows": rows, "growth_per_iteration": growth,
            "first_t_above_1e-3": next((k + 1 for k, x in enumerate(dist) if x >= 1e-3), None)}


def render(data: dict) -> str:
    out = [f"Command: `{data['command']}` (total {data['total_s']:.0f} s)", "", machine_line(data["machine"]), ""]
    for r in data["seeds"]:
        rows = [[x["t"], f"{x['theta_on_off']:.1e}", f"{x['lambda_on_off']:.1e}", f"{x['lambda_hat_on_off']:.1e}",
                 f"{x['lambda_sum_on']:.1e}", f"{x['theta_off_moved']:.1e}",
                 " / ".join(f"{x['g_norm'][k]:.2e}" for k in ("on", "off", "off_moved"))] for x in r["rows"]]
        growth = "n/a" if r["growth_per_iteration"] is None else f"{r['growth_per_iteration']:.2f}x"
        out += [f"Seed {r['seed']} (N = 3 ring, defaults, T = {r['T']}): the theta distance on/off grows "
                f"{growth} per iteration while below 1e-3 and passes 1e-3 at t = {r['first_t_above_1e-3']}.", "",
                md_table(["t", "max abs theta on - off", "max abs lambda on - off", "max abs lambda-hat on - off",
                          "max abs sum(lambda_on) - 1", "max abs theta off - off_moved",
                          "norm of g_t: on / off / off_moved"], rows), ""]
    return "\n".join(out).rstrip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--T", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="seed 1, T = 30")
    args = ap.parse_args()
    info, cmd, start = machine_info(), command_line(), time.perf_counter()
    seeds, T = ([1], 30) if args.quick else (args.seeds, args.T)
    data = {"machine": info, "command": cmd, "quick": args.quick, "seeds": [run_seed(s, T) for s in seeds]}
    data["total_s"] = time.perf_counter() - start
    publish(NAME, args.quick, data, render(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
