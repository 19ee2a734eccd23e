"""Benchmark: the hot cost of the wire codec per message (one process, hot caches, no transport).

Default setting (N = 10 ring, Algorithm 2 with ratio consensus): one consensus message decoded by the fixed-layout
path (`protocol.decode(..., src)`, as an agent's receiver calls it) and by the general path (msgpack, then the dict
checks: the same call without the sender), `encode_nb_many` for the agent's two neighbours, `act` decode by both
paths (the env server's receiver names the sender), `obs` decode, and encode of both. Median of `--repeats`
timeit runs of `--number` calls each.

    python -m benchmarks.bench_codec
    python -m benchmarks.bench_codec --quick     # smoke test, fewer calls
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import timeit

import numpy as np

from benchmarks._common import command_line, machine_info, machine_line, md_table, publish
from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime.config import RunConfig, build_graph_from_config
from momarl.env_server.factory import build_env, env_spec_of

NAME = "bench_codec"


def cases() -> list[tuple[str, object]]:
    cfg = RunConfig()
    spec = env_spec_of(build_env(cfg.env))
    ctx = P.make_context(cfg, spec, "r1", 3, graph=build_graph_from_config(cfg.env))
    env_ctx = P.make_context(cfg, spec, "r1", P.ENV_SENDER)
    sch, e, m = ctx.schedule, cfg.params.episodes, spec.n_objectives
    shape = sch.consensus_shape(m)
    body = {"sy": np.arange(float(np.prod(shape))).reshape(shape), "sz": 0.5}
    nb = P.encode_nb("r1", 2, 3, 5, sch.consensus_phase, 7, body, 0.001)
    acts, states, rewards = np.zeros(e, int), np.zeros(e, int), np.zeros((e, m))
    act = P.encode_act("r1", 3, 5, 7, acts, spec.n_local_actions)
    obs = P.encode_obs("r1", 3, 5, 7, states, rewards, spec.n_local_states)
    assert P.decode(nb, "nb", ctx, 2).t == P.decode(nb, "nb", ctx).t == 5
    assert P.decode(act, "act", env_ctx, 3).t == P.decode(act, "act", env_ctx).t == 5
    return [
        (f"decode nb, fixed-layout path ({len(nb)} bytes)", lambda: P.decode(nb, "nb", ctx, 2)),
        ("decode nb, general path (msgpack + dict checks)", lambda: P.decode(nb, "nb", ctx)),
        ("encode_nb_many, 2 neighbours, one shared body",
         lambda: P.encode_nb_many("r1", 2, 5, sch.consensus_phase, 7, {1: body, 3: body}, 0.001)),
        (f"decode act, fixed-layout path ({len(act)} bytes)", lambda: P.decode(act, "act", env_ctx, 3)),
        ("decode act, general path (msgpack + dict checks)", lambda: P.decode(act, "act", env_ctx)),
        (f"decode obs ({len(obs)} bytes)", lambda: P.decode(obs, "obs", ctx)),
        ("encode act", lambda: P.encode_act("r1", 3, 5, 7, acts, spec.n_local_actions)),
        ("encode obs", lambda: P.encode_obs("r1", 3, 5, 7, states, rewards, spec.n_local_states)),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    number, repeats = (500, 2) if args.quick else (args.number, args.repeats)
    start = time.perf_counter()
    rows = []
    for what, fn in cases():
        times = [timeit.timeit(fn, number=number) / number for _ in range(repeats)]
        rows.append({"what": what, "us": statistics.median(times) * 1e6, "min_us": min(times) * 1e6})
    data = {"command": command_line(), "machine": machine_info(), "number": number, "repeats": repeats,
            "rows": rows, "total_min": (time.perf_counter() - start) / 60}
    md = "\n".join([f"Command: `{data['command']}` (total {data['total_min']:.1f} min)", "",
                    machine_line(data["machine"]), "",
                    f"Default setting; median (min) of {repeats} runs of {number} calls, one process, hot caches.", "",
                    md_table(["what", "us per call, median", "min"],
                             [[r["what"], f"{r['us']:.2f}", f"{r['min_us']:.2f}"] for r in rows])])
    publish(NAME, args.quick, data, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
