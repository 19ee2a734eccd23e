"""The cost of exactness as N grows: the exact joint-MDP method against the distributed algorithm (issue 11, item 5).

For each N (ring, default env and parameters) in its own subprocess (so that peak memory is per N):
  * the reachable joint MDP: joint states, transitions (the sparse kernel's non-zeros), build time;
  * one exact evaluation of J and its gradient (coordinator_free.exact.evaluate) for a new policy, the unit of
    the exact-gradient reference of section c (which takes ~300 of them), median of 3 random policies;
  * the distributed algorithm's in-process iteration (DistributedEngine.run_iteration), median of a few;
  * peak resident memory of the subprocess.
From these: an exact reference of `--ref-steps` evaluations against a distributed training of T = 300.

    python -m benchmarks.bench_exact_cost [--sizes 3 4 5] [--iterations 5] [--ref-steps 300] [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

from benchmarks._common import command_line, machine_info, machine_line, md_table, publish

NAME = "exact_cost"


def measure(n: int, iterations: int) -> dict:
    """In this process: the numbers for one N."""
    import numpy as np

    from momarl.agent_node.runtime.envs import PathNetworkConfig
    from momarl.coordinator_free.exact import JointMDP, evaluate
    from momarl.coordinator_free.params import AlgorithmParams
    from momarl.env_server.factory import build_env
    from momarl.launch.engine import DistributedEngine

    env = build_env(PathNetworkConfig(n_agents=n))
    out: dict = {"N": n}
    t0 = time.perf_counter()
    try:
        mdp = JointMDP(env, max_joint_states=1_000_000, max_transitions=100_000_000)
    except (ValueError, MemoryError) as e:
        out["exact_error"] = str(e)
        mdp = None
    if mdp is not None:
        out["build_s"] = time.perf_counter() - t0
        out["joint_states"] = int(mdp.states.shape[0])
        out["transitions"] = int(len(mdp.rows))
        rng = np.random.default_rng(0)
        times = []
        for _ in range(3):  # a new policy each time: nothing of the previous evaluation can be reused
            theta = 0.1 * rng.standard_normal((n, mdp.n_local_states, mdp.n_local_actions))
            t1 = time.perf_counter()
            evaluate(mdp, theta)
            times.append(time.perf_counter() - t1)
        out["eval_s"] = float(np.median(times))
        del mdp
    params = AlgorithmParams()
    eng = DistributedEngine(env, params, seed=0)
    its = []
    for t in range(1, iterations + 1):
        its.append(eng.run_iteration(t).wall_time)
    out["iteration_s"] = float(np.median(its))
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _budget() -> str:
    from momarl.coordinator_free.params import AlgorithmParams

    p = AlgorithmParams()
    return f"{p.actor_episodes} actor + {p.critic_episodes} critic episodes of H = {p.horizon} steps"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 4, 5])
    ap.add_argument("--iterations", type=int, default=5, help="distributed iterations timed per N (median)")
    ap.add_argument("--ref-steps", type=int, default=300, help="exact evaluations of one reference (section c)")
    ap.add_argument("--quick", action="store_true", help="N = 3 only, 2 iterations")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)  # internal: measure this N and print JSON
    args = ap.parse_args()
    if args.one is not None:
        print(json.dumps(measure(args.one, args.iterations)))
        return
    sizes, iterations = ([3], 2) if args.quick else (args.sizes, args.iterations)
    info, cmd, start = machine_info(), command_line(), time.perf_counter()
    rows_data = []
    for n in sizes:
        proc = subprocess.run([sys.executable, __file__, "--one", str(n), "--iterations", str(iterations)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            rows_data.append({"N": n, "exact_error": f"exit {proc.returncode}: {proc.stderr.strip()[-300:]}"})
        else:
            rows_data.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(rows_data[-1], flush=True)
    T = 300
    rows = []
    for r in rows_data:
        if "eval_s" in r:
            exact = [r["joint_states"], r["transitions"], f"{r['build_s']:.1f}", f"{r['eval_s']:.3f}",
                     f"{(r['build_s'] + args.ref_steps * r['eval_s']) / 60:.1f}"]
        else:
            exact = ["—"] * 4 + [r.get("exact_error", "")[:80]]
        dist = [f"{r['iteration_s']:.3f}", f"{T * r['iteration_s'] / 60:.1f}"] if "iteration_s" in r else ["—", "—"]
        rows.append([r["N"], *exact, *dist, f"{r.get('peak_rss_mb', float('nan')):.0f}"])
    md = "\n".join([
        f"Command: `{cmd}` (total {(time.perf_counter() - start) / 60:.1f} min)", "", machine_line(info), "",
        f"Ring, default env and AlgorithmParams ({_budget()} per iteration). One exact "
        "evaluation = J and its gradient for a new policy (momarl.coordinator_free.exact.evaluate, median of 3); the "
        f"exact reference of section c takes about {args.ref_steps} of them. Distributed: in-process "
        f"DistributedEngine.run_iteration, median of {iterations}; T = {T} for a training. Peak RSS: the "
        "subprocess that measured that N (MDP and training).", "",
        md_table(["N", "joint states", "transitions", "MDP build [s]", "one exact evaluation [s]",
                  f"exact reference = build + {args.ref_steps} x one evaluation (projected) [min]",
                  "distributed iteration [s]",
                  f"distributed training, T = {T} [min]", "peak RSS [MB]"], rows),
    ])
    publish(NAME, args.quick, {"command": cmd, "machine": info, "rows": rows_data}, md)


if __name__ == "__main__":
    main()
