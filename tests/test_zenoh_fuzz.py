"""12,000 malformed payloads at every key of a running run's agents and env server.

A fuzzing process (auth off, connected straight to every agent and the env server) pushes payloads that
are not msgpack, have the wrong schema, version or run id, are oversized, claim a sender that may not use
the key, or carry out-of-range values, at every key each process listens on. The run must complete with
the in-process theta, and every payload must show up as a rejection (by reason) in the metrics.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import LaunchedRun, run_tool
from zenoh_tools import build_fuzz

from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime.config import build_graph_from_config, load_config
from momarl.agent_node.runtime.runconfig import read_run_config
from momarl.launch.run import train

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(180)]

COUNT = 12_000
PARAMS = {"horizon": 4, "actor_episodes": 3, "critic_episodes": 3, "consensus_rounds": 4, "k_lambda": 2,
          "iterations": 150}


def _toml(tmp_path):
    p = tmp_path / "fuzz.toml"
    p.write_text("[env]\nn_agents = 4\n[params]\n" + "".join(f"{k} = {v}\n" for k, v in PARAMS.items()))
    return p


def test_fuzz_payloads_are_all_invalid_and_cover_every_key(tmp_path):
    out = tmp_path / "runs"
    with LaunchedRun(["--config", str(_toml(tmp_path)), "--out", str(out), "--run-name", "cfgonly",
                      "--no-progress", "--iterations", "1", "--eval-episodes", "5"], out / "cfgonly") as run:
        assert run.wait(timeout=60) == 0, run.output()
    items = build_fuzz(out / "cfgonly" / "run_config.json", 3000, seed=7)  # validates each one itself
    keys = {k for k, _ in items}
    assert len(keys) == 4 * (2 * 1 + 1 + 1 + 1) + 1  # per agent: 2 neighbour links, a non-neighbour link, obs, act
    cfg, net, spec = read_run_config(out / "cfgonly" / "run_config.json")
    limit = P.make_context(cfg, spec, net.run_id, 0, None, build_graph_from_config(cfg.env)).max_bytes
    assert sum(len(d) > limit for k, d in items if k.endswith("/0/nb")) > 10  # oversized ones are in there


def test_run_survives_fuzzing_and_counts_every_rejection(tmp_path):
    out = tmp_path / "runs"
    args = ["--config", str(_toml(tmp_path)), "--out", str(out), "--run-name", "fuzzed", "--no-progress",
            "--eval-episodes", "5", "--insecure"]  # the fuzzer connects without credentials
    run_dir = out / "fuzzed"
    with LaunchedRun(args, run_dir) as run:
        run.wait_ready(60)
        res = run_tool(["fuzz", "--run-config", str(run_dir / "run_config.json"), "--count", str(COUNT)],
                       timeout=90)
        done_before = (run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        rc = run.wait(timeout=120)
        assert rc == 0, run.output()
    assert res["sent"] == COUNT and res["keys"] == 21
    assert done_before < PARAMS["iterations"], "the run ended before the fuzzer was done; raise iterations"

    summary = json.loads((run_dir / "summary.json").read_text())
    net = summary["network"]
    total = sum(net["rejected_agents"]) + net["rejected_env_server"]
    assert total == COUNT, net
    assert net["rejected_env_server"] > 0 and all(r > 0 for r in net["rejected_agents"])
    assert set(net["rejected_by_reason"]) == set(P.REJECT_REASONS) - {"key"}, net["rejected_by_reason"]
    # per-iteration metrics show the rejections as they happened
    per_t = [json.loads(x) for x in (run_dir / "net_metrics.jsonl").read_text().splitlines()]
    assert sum(r["rejected_total"] for r in per_t) <= COUNT and max(r["rejected_total"] for r in per_t) > 0

    cfg = load_config(_toml(tmp_path), {"out": out, "run_name": "inproc", "progress": False})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    a = np.load(out / "inproc" / "policy.npz")["theta"]
    b = np.load(run_dir / "policy.npz")["theta"]
    assert np.abs(a - b).max() <= 1e-9
