"""What the per-iteration checkpoints cost: `momarl train`'s checkpoint.msgpack (launch.run.write_train_checkpoint:
every agent's state + the env server core's RNG, msgpack, temp file + fsync + rename) against the iteration it
follows, on the default config (N = 10, ring, kappa = 1) unless flags say otherwise.

    nice -n 10 python -m benchmarks.bench_checkpoint [--iterations 40] [--agents 10]

Prints one JSON line: median iteration and checkpoint times (ms), the checkpoint's size at the first and the last
iteration (the warm-started critic grows), and the checkpoint time as a share of the iteration; and the same for
what one agent process of `momarl launch` writes (and waits for) per iteration: agents/ckpt_<i>.msgpack with its
state after t and t - 1 (agent_node.checkpoint.encode_checkpoint + atomic_write), for agent 0.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from momarl.agent_node.checkpoint import encode_checkpoint
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.rundir import atomic_write
from momarl.env_server.factory import build_env
from momarl.launch.engine import DistributedEngine
from momarl.launch.run import write_train_checkpoint


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--iterations", type=int, default=40)
    p.add_argument("--agents", type=int, default=10)
    args = p.parse_args()
    cfg = load_config(None, {"env": {"n_agents": args.agents}, "params": {"iterations": args.iterations},
                             "progress": False})
    env = build_env(cfg.env)
    engine = DistributedEngine(env, cfg.params, cfg.seed, cfg.faults)
    its, cks, sizes, agent_cks = [], [], [], []
    prev = None
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "checkpoint.msgpack"
        for t in range(1, args.iterations + 1):
            t0 = time.perf_counter()
            rec = engine.run_iteration(t)
            t1 = time.perf_counter()
            write_train_checkpoint(path, t, engine, rec.to_json(), None, 0)
            t2 = time.perf_counter()
            its.append(t1 - t0)
            cks.append(t2 - t1)
            sizes.append(path.stat().st_size)
            t3 = time.perf_counter()
            state = engine.agents[0].checkpoint()
            snap = {"t": t, "state": state, "report": {"t": t}, "fault_line": None}
            data = encode_checkpoint("bench", 0, t, state, {"t": t}, None, 0, {"prev": prev, "env_restart": 0})
            atomic_write(Path(d) / "ckpt_0.msgpack", data)
            agent_cks.append(time.perf_counter() - t3)
            prev = snap
    it_ms, ck_ms = 1000 * statistics.median(its), 1000 * statistics.median(cks)
    print(json.dumps({"agents": args.agents, "iterations": args.iterations, "iteration_ms_median": round(it_ms, 2),
                      "checkpoint_ms_median": round(ck_ms, 3), "checkpoint_ms_max": round(1000 * max(cks), 3),
                      "checkpoint_bytes_first": sizes[0], "checkpoint_bytes_last": sizes[-1],
                      "share": round(ck_ms / it_ms, 4),
                      "agent_checkpoint_ms_median": round(1000 * statistics.median(agent_cks), 3),
                      "agent_checkpoint_bytes_last": len(data)}))


if __name__ == "__main__":
    main()
