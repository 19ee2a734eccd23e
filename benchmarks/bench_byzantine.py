"""One agent that sends wrong consensus values: what it does to every agent's lambda and to J (issue 12, item 6).

    python -m benchmarks.bench_byzantine [--agents 6] [--iterations 60] [--bad 0] [--eval-episodes 400]

In-process distributed engine (launch.engine.DistributedEngine, the same state machines as `momarl launch`),
default parameters otherwise (ring, Algorithm 2, ratio consensus). Agent `--bad` is honest in everything except
the consensus values it sends its neighbours in every Algorithm 2 / Gram round (its running sums `sy`, or `y` /
`G` with Metropolis): scaled by 10, sign-flipped, or replaced by Gaussian noise of 10x their size. Everything
else (its actions, relayed trajectories, its own lambda) is computed as usual. Reported per setting: every
agent's final lambda-hat, its L1 distance from the honest run's, the spread between agents, and J of the
final policy (Monte Carlo, the same seed in every setting). Prints a markdown section.
No defence is implemented; docs/PROTOCOL.md ("Threat model") says what one would need.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime.config import load_config
from momarl.coordinator_free.graph import hop_distances
from momarl.coordinator_free.schedule import PHASE_ALG2, PHASE_GRAM
from momarl.env_server.factory import build_env
from momarl.launch.engine import DistributedEngine
from momarl.launch.run import final_evaluation

CONSENSUS_KEYS = ("sy", "y", "G")  # ratio consensus running sums; Metropolis values (Algorithm 2, Gram)


def tamper(mode: str, rng: np.random.Generator):
    """payload -> the payload a misbehaving agent sends instead (None: nothing for you this round, unchanged)."""
    def f(payload):
        if not isinstance(payload, dict):
            return payload
        out = dict(payload)
        for k in CONSENSUS_KEYS:
            if k in out:
                v = np.asarray(out[k], dtype=np.float64)
                if mode == "scale x10":
                    out[k] = 10.0 * v
                elif mode == "sign flip":
                    out[k] = -v
                elif mode == "noise 10x":
                    out[k] = rng.normal(0.0, 10.0 * (np.abs(v).max() + 1e-12), size=v.shape)
        return out
    return f


def run(cfg, bad: int | None, mode: str, eval_episodes: int) -> dict:
    env = build_env(cfg.env)
    eng = DistributedEngine(env, cfg.params, cfg.seed)
    if bad is not None:
        change = tamper(mode, np.random.default_rng(12345))
        exchange = eng.transport.exchange

        def bad_exchange(outgoing, t=0, phase="", rnd=0):
            if phase in (PHASE_ALG2, PHASE_GRAM) and bad in outgoing:
                outgoing = {**outgoing, bad: {j: change(p) for j, p in outgoing[bad].items()}}
            return exchange(outgoing, t, phase, rnd)

        eng.transport.exchange = bad_exchange
    start = time.perf_counter()
    for t in range(1, cfg.params.iterations + 1):
        eng.run_iteration(t)
    lam = np.stack([np.asarray(a.last_report.lambda_hat, dtype=np.float64) for a in eng.agents])
    ev = final_evaluation(env, eng.theta(), eval_episodes, cfg.seed + 1_000_003)
    return {"lam": lam, "j": np.asarray(ev["mean"]), "j_se": np.asarray(ev["stderr"]),
            "wall": time.perf_counter() - start}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=6)
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--bad", type=int, default=0, help="the misbehaving agent (default 0)")
    ap.add_argument("--eval-episodes", type=int, default=400)
    ap.add_argument("--output", type=Path)
    a = ap.parse_args(argv)
    cfg = load_config(None, {"env": {"n_agents": a.agents}, "params": {"iterations": a.iterations},
                             "progress": False})
    graph = build_env(cfg.env).graph
    hops = _hops(graph, a.bad)
    honest = run(cfg, None, "", a.eval_episodes)
    rows = [("honest", honest)] + [(m, run(cfg, a.bad, m, a.eval_episodes))
                                   for m in ("scale x10", "sign flip", "noise 10x")]
    fmt = lambda v: "(" + ", ".join(f"{x:.3f}" for x in v) + ")"  # noqa: E731
    lines = ["## One agent sending wrong consensus values (`benchmarks/bench_byzantine.py`)\n",
             f"Measured {time.strftime('%Y-%m-%d %H:%M')} on {platform.machine()}, Python {platform.python_version()}; "
             f"N = {a.agents} ring, {a.iterations} iterations, default parameters otherwise "
             f"({cfg.params.consensus}, {cfg.params.consensus_protocol} consensus, K_lambda = {cfg.params.k_lambda}, "
             f"L = {cfg.params.consensus_rounds}); agent {a.bad} misbehaves; J of the final policy from "
             f"{a.eval_episodes} Monte Carlo episodes (same seed in every row).\n",
             f"Command: `python -m benchmarks.bench_byzantine --agents {a.agents} --iterations {a.iterations} "
             f"--bad {a.bad} --eval-episodes {a.eval_episodes}`\n",
             "| agent {bad} sends | final J (+/- s.e.) | max_i L1(lambda_i - honest lambda_i) | spread between agents "
             "(max_i L1 to the mean) | L1 by hop distance from the bad agent |".replace("{bad}", str(a.bad)),
             "|---|---|---|---|---|"]
    for name, r in rows:
        d = np.abs(r["lam"] - honest["lam"]).sum(axis=1)
        spread = np.abs(r["lam"] - r["lam"].mean(axis=0)).sum(axis=1).max()
        by_hop = " / ".join(f"{h}: {max(d[i] for i in range(a.agents) if hops[i] == h):.3f}"
                            for h in sorted(set(hops)))
        j = ", ".join(f"{x:.3f} +/- {s:.3f}" for x, s in zip(r["j"], r["j_se"], strict=True))
        lines.append(f"| {name} | {j} | {d.max():.3f} | {spread:.3f} | {by_hop} |")
    lines.append("\nFinal lambda-hat per agent (rows: setting; each agent's vector over the 3 objectives):\n")
    for name, r in rows:
        lines.append(f"- {name}: " + "; ".join(f"{i}: {fmt(r['lam'][i])}" for i in range(a.agents)))
    text = "\n".join(lines)
    print(text)
    if a.output:
        a.output.write_text(text + "\n")
    return 0


def _hops(graph, src: int) -> list[int]:
    dist = hop_distances(graph, src, None)  # the project's breadth-first distances
    return [dist.get(i, -1) for i in range(graph.n)]


if __name__ == "__main__":
    sys.exit(main())
