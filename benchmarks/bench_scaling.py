"""Benchmark b: per-agent cost vs N — the in-process distributed engine on a ring, kappa = 1 and 2, with the
default AlgorithmParams (same per-iteration work at every N; only the number of iterations run is small).

Every configuration runs in a fresh subprocess (`--worker`), so peak memory (ru_maxrss) does not mix
between configurations. In the worker: build the env and the engine, run WARMUP iterations, then time
DistributedEngine.run_iteration (CentralizedEngine.run_iteration for the baseline) until at least
MIN_ITERS iterations and MIN_SECONDS seconds are measured. Reported per configuration:
  * wall time per iteration (median over the measured iterations) and per agent (/ N);
  * process CPU time per iteration and per agent (less sensitive to other jobs on the shared cores);
  * peak RSS of the worker, and its increase over the RSS after imports (the engine's own memory).

Target (issue 2): per-agent time at N = 1000 within 1.5x of N = 10.

    python -m benchmarks.bench_scaling            # N = 10, 100, 1000; kappa = 1, 2; centralized
    python -m benchmarks.bench_scaling --quick    # N = 10, 100 only, few iterations (smoke test)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from benchmarks._common import ROOT, command_line, machine_info, machine_line, md_table, publish

NAME = "bench_scaling"
TARGET_RATIO = 1.5
WARMUP = 2
MIN_ITERS = 5
MIN_SECONDS = 5.0
MAX_ITERS = 200
REPEATS = 3  # fresh subprocesses per configuration, interleaved; the minimum over repeats is reported


def rss_mb() -> float:
    """Current resident set size (Linux /proc), MB."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KB on Linux


def worker(algorithm: str, n: int, kappa: int, warmup: int, min_iters: int, min_seconds: float,
           gc_mode: str = "on") -> dict:
    import gc

    import numpy as np

    if gc_mode == "off":
        gc.disable()  # diagnostic only: how much of the cost is Python's cyclic garbage collector

    from momarl.agent_node.runtime.envs import PathNetworkConfig
    from momarl.coordinator_free.params import AlgorithmParams
    from momarl.env_server.factory import build_env
    from momarl.launch.engine import CentralizedEngine, DistributedEngine

    rss_imports = rss_mb()
    peak_imports = peak_rss_mb()
    params = AlgorithmParams(kappa=kappa)
    env = build_env(PathNetworkConfig(n_agents=n, graph="ring"))
    t0 = time.perf_counter()
    engine = (DistributedEngine if algorithm == "distributed" else CentralizedEngine)(env, params, 0)
    build_s = time.perf_counter() - t0
    rss_built = rss_mb()
    t = 0
    for _ in range(warmup):
        t += 1
        engine.run_iteration(t)
    walls, cpus, recs = [], [], []
    start = time.perf_counter()
    while len(walls) < min_iters or (time.perf_counter() - start < min_seconds and len(walls) < MAX_ITERS):
        t += 1
        c0, w0 = time.process_time(), time.perf_counter()
        rec = engine.run_iteration(t)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        recs.append(rec)
    out = {
        "algorithm": algorithm, "n": n, "kappa": kappa if algorithm == "distributed" else None, "gc": gc_mode,
        "gc_collections": [g["collections"] for g in gc.get_stats()],
        "warmup": warmup, "iterations_measured": len(walls), "build_s": build_s,
        "wall_per_it_median": float(np.median(walls)), "wall_per_it_min": float(np.min(walls)),
        "wall_per_it_mean": float(np.mean(walls)), "cpu_per_it_median": float(np.median(cpus)),
        "record_wall_time_median": float(np.median([r.wall_time for r in recs])),
        "samples_per_it": recs[-1].samples,
        "messages_per_agent": recs[-1].messages_per_agent, "bytes_per_agent": recs[-1].bytes_per_agent,
        "rss_after_imports_mb": rss_imports, "peak_rss_after_imports_mb": peak_imports,
        "rss_after_build_mb": rss_built, "rss_end_mb": rss_mb(), "peak_rss_mb": peak_rss_mb(),
        "walls": walls, "cpus": cpus,
    }
    if algorithm == "distributed":
        keys = [a.critic.n_keys for a in engine.agents]
        out["critic_keys_per_agent_mean"] = float(np.mean(keys))
        out["critic_keys_per_agent_max"] = int(np.max(keys))
        out["feature_dim_per_agent"] = int(engine.agents[0].features.dim)
    else:
        out["critic_keys"] = int(engine.learner.critic.n_keys)
    return out


def run_config(algorithm: str, n: int, kappa: int, warmup: int, min_iters: int, min_seconds: float,
               gc_mode: str) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", algorithm, str(n), str(kappa),
           str(warmup), str(min_iters), str(min_seconds), gc_mode]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode != 0:
        return {"algorithm": algorithm, "n": n, "kappa": kappa, "gc": gc_mode,
                "error": proc.stderr.strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def combine(reps: list[dict]) -> dict:
    """One row from the repeats of a configuration: minimum over repeats of the per-repeat medians."""
    ok = [r for r in reps if "error" not in r]
    if not ok:
        return reps[0]
    out = dict(min(ok, key=lambda r: r["cpu_per_it_median"]))
    for key in ("wall_per_it_median", "cpu_per_it_median", "peak_rss_mb", "rss_after_imports_mb"):
        out[key] = min(r[key] for r in ok)
    out["repeats"] = len(ok)
    out["cpu_per_it_median_per_repeat"] = [r["cpu_per_it_median"] for r in ok]
    out["wall_per_it_median_per_repeat"] = [r["wall_per_it_median"] for r in ok]
    out["iterations_measured"] = sum(r["iterations_measured"] for r in ok)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 10, 100; 1 warm-up + 2 measured iterations")
    ap.add_argument("--worker", nargs=7, metavar=("ALG", "N", "KAPPA", "WARMUP", "MIN_ITERS", "MIN_S", "GC"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=None, help=f"subprocesses per configuration (default {REPEATS})")
    ap.add_argument("--ns", default=None, help="comma list of N (default 10,100,1000)")
    args = ap.parse_args()
    if args.worker:
        alg, n, kappa, warmup, min_iters, min_s, gc_mode = args.worker
        print(json.dumps(worker(alg, int(n), int(kappa), int(warmup), int(min_iters), float(min_s), gc_mode)))
        return 0
    quick = args.quick
    ns = [int(x) for x in (args.ns or ("10,100" if quick else "10,100,1000")).split(",")]
    warmup, min_iters, min_s = (1, 2, 0.0) if quick else (WARMUP, MIN_ITERS, MIN_SECONDS)
    repeats = args.repeats or (1 if quick else REPEATS)
    info = machine_info()
    cmd = command_line()
    configs = ([("distributed", n, k, "on") for k in (1, 2) for n in ns] + [("centralized", n, 1, "on") for n in ns]
               + [("distributed", n, 1, "off") for n in (min(ns), max(ns))])
    raw: dict[tuple, list[dict]] = {c: [] for c in configs}
    start = time.perf_counter()
    for rep in range(repeats):  # interleaved, so that drifting load from other jobs hits every configuration
        for alg, n, k, gc_mode in configs:
            r = run_config(alg, n, k, warmup, min_iters, min_s, gc_mode)
            raw[(alg, n, k, gc_mode)].append(r)
            if "error" in r:
                print(f"[{rep}] {alg} N={n} kappa={k} gc={gc_mode}: FAILED {r['error']}", flush=True)
            else:
                print(f"[{rep}] {alg} N={n} kappa={k} gc={gc_mode}: {r['wall_per_it_median']:.4f} s/it wall, "
                      f"{1e3 * r['wall_per_it_median'] / n:.3f} ms/agent, "
                      f"{1e3 * r['cpu_per_it_median'] / n:.3f} ms CPU/agent, "
                      f"peak RSS {r['peak_rss_mb']:.0f} MB ({r['iterations_measured']} its)", flush=True)
    total = time.perf_counter() - start
    results = [combine(raw[c]) for c in configs]

    def base_of(r):
        return next((b for b in results if b["algorithm"] == r["algorithm"] and b.get("kappa") == r.get("kappa")
                     and b.get("gc") == r.get("gc") and b["n"] == min(ns) and "error" not in b), None)

    rows, ratios = [], {}
    for r in results:
        if "error" in r:
            rows.append([r["algorithm"], r["n"], r.get("kappa"), "failed: " + " ".join(r["error"])] + [""] * 12)
            continue
        b = base_of(r)
        wall_pa = r["wall_per_it_median"] / r["n"]
        cpu_pa = r["cpu_per_it_median"] / r["n"]
        ratio_w = wall_pa / (b["wall_per_it_median"] / b["n"])
        ratio_c = cpu_pa / (b["cpu_per_it_median"] / b["n"])
        ratios[f"{r['algorithm']}-N{r['n']}-k{r.get('kappa')}-gc{r['gc']}"] = {"wall": ratio_w, "cpu": ratio_c}
        grow = r["peak_rss_mb"] - r["rss_after_imports_mb"]
        keys = (f"{r['critic_keys_per_agent_mean']:.0f} of {r['feature_dim_per_agent']}"
                if r["algorithm"] == "distributed" else f"{r['critic_keys']} (global)")
        alg_label = r["algorithm"] + (" (GC off, diagnostic)" if r["gc"] == "off" else "")
        rows.append([alg_label, r["n"], r["kappa"] if r["kappa"] is not None else "—",
                     r["iterations_measured"], f"{r['wall_per_it_median']:.4f}", f"{1e3 * wall_pa:.3f}",
                     f"{1e3 * cpu_pa:.3f}", f"{ratio_w:.2f} / **{ratio_c:.2f}**",
                     f"{r['peak_rss_mb']:.0f}", f"{grow:.1f}", f"{1024 * grow / r['n']:.1f}", keys,
                     f"{r['messages_per_agent']:.0f}", f"{r['bytes_per_agent']:.0f}", f"{r['build_s']:.2f}"])
    table = md_table(["algorithm", "N", "kappa", "its measured (all repeats)", "wall s / it (median)",
                      "wall ms / agent / it",
                      "CPU ms / agent / it", f"per-agent ratio vs N = {min(ns)} (wall / CPU)", "peak RSS [MB]",
                      "peak RSS − RSS after imports [MB]", "… per agent [KB]", "critic keys / agent (of d_i)",
                      "messages / agent / it", "bytes / agent / it", "engine build [s]"], rows)
    big = max(ns)
    verdicts = []
    for k in (1, 2):
        key = f"distributed-N{big}-k{k}-gcon"
        if key in ratios:
            ok_c = ratios[key]["cpu"] <= TARGET_RATIO
            ok_w = ratios[key]["wall"] <= TARGET_RATIO
            verdicts.append(f"kappa = {k}: per-agent CPU time at N = {big} is {ratios[key]['cpu']:.2f}x N = "
                            f"{min(ns)} -> target ≤ {TARGET_RATIO}x **{'met' if ok_c else 'missed'}** "
                            f"(wall time {ratios[key]['wall']:.2f}x, {'met' if ok_w else 'missed'})")
    key = f"distributed-N{big}-k1-gcoff"
    if key in ratios:
        verdicts.append(f"diagnostic, kappa = 1 with Python's garbage collector disabled: {ratios[key]['cpu']:.2f}x "
                        f"(CPU), {ratios[key]['wall']:.2f}x (wall)")
    md = "\n".join([
        f"Command: `{cmd}` (total {total / 60:.1f} min)",
        "",
        machine_line(info),
        "",
        f"Ring, default AlgorithmParams (H = 20, 10 + 10 episodes, Algorithm 2 with K_lambda = 10, L = 40), "
        f"seed 0; every configuration runs {repeats}x, each time in a fresh subprocess, the repeats interleaved "
        f"over configurations; per repeat {warmup} warm-up iterations, then at least {min_iters} iterations and "
        f"{min_s:g} s measured, time = median over the measured iterations of the run_iteration call (wall: "
        f"perf_counter, CPU: process_time); the row shows the minimum over repeats of that median (the least "
        f"disturbed by the other jobs on the shared cores). The target is judged on CPU time, which other jobs "
        f"disturb much less than wall time. Memory: ru_maxrss of the subprocess (minimum over repeats); the RSS "
        f"after imports (numpy, scipy, pydantic, ...) is subtracted in the next column.",
        "",
        table,
        "",
        *[f"- {v}" for v in verdicts],
    ])
    data = {"benchmark": NAME, "command": cmd, "machine": info, "quick": quick, "ns": ns, "warmup": warmup,
            "min_iters": min_iters, "min_seconds": min_s, "repeats": repeats, "target_ratio": TARGET_RATIO,
            "results": results, "raw": [r for c in configs for r in raw[c]],
            "per_agent_ratios": ratios, "total_wall_s": total}
    publish(NAME, quick, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
