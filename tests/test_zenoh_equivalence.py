"""`momarl launch` (one OS process per agent + env server over Zenoh) == in-process `momarl train`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SMALL, LaunchedRun, pid_alive

from momarl.agent_node.runtime.config import load_config
from momarl.launch.run import train

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(150)]



def write_toml(path, env: dict, params: dict) -> None:
    def fmt(v):
        return json.dumps(v) if not isinstance(v, bool) else str(v).lower()

    lines = ["[env]"] + [f"{k} = {fmt(v)}" for k, v in env.items()]
    lines += ["[params]"] + [f"{k} = {fmt(v)}" for k, v in params.items()]
    path.write_text("\n".join(lines) + "\n")


def run_both(tmp_path, env: dict, params: dict, seed: int = 3, extra: list[str] = (), launcher_default: bool = False):
    toml = tmp_path / "cfg.toml"
    write_toml(toml, env, params)
    out = tmp_path / "runs"
    cfg = load_config(toml, {"seed": seed, "out": out, "run_name": "inproc", "progress": False})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    args = ["--config", str(toml), "--seed", str(seed), "--out", str(out), "--run-name", "zenoh", "--no-progress",
            "--eval-episodes", "5", "--startup-timeout", "60", *extra]
    with LaunchedRun(args, out / "zenoh", launcher_default=launcher_default) as run:
        rc = run.wait(timeout=120)
        assert rc == 0, run.output()
        pids = run.pids()
    assert not [name for name, pid in pids.items() if pid_alive(pid)], "processes left after the run"
    return out / "inproc", out / "zenoh"


def assert_same_run(a, b, iterations):
    pa, pb = np.load(a / "policy.npz"), np.load(b / "policy.npz")
    assert pa["theta"].shape == pb["theta"].shape
    assert np.abs(pa["theta"] - pb["theta"]).max() <= 1e-9
    if "theta_t_hat" in pa:
        assert np.abs(pa["theta_t_hat"] - pb["theta_t_hat"]).max() <= 1e-9
        assert int(pa["t_hat"]) == int(pb["t_hat"])
    ma = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (b / "metrics.jsonl").read_text().splitlines()]
    assert len(ma) == len(mb) == iterations
    for ra, rb in zip(ma, mb, strict=True):
        assert ra.keys() == rb.keys()
        for k in ra:
            if k in ("wall_time", "bytes_per_agent"):  # timing; launch counts envelope bytes too
                continue
            assert ra[k] == pytest.approx(rb[k], abs=1e-9), (ra["t"], k)
    sa, sb = json.loads((a / "summary.json").read_text()), json.loads((b / "summary.json").read_text())
    assert sa["final_J"] == pytest.approx(sb["final_J"], abs=1e-9)
    assert sb["network"]["rejected_by_reason"] == {} and sb["network"]["round_deadline_misses"] == 0
    for name in ("config.json", "run_config.json", "env_metrics.jsonl", "net_metrics.jsonl", "logs/env_server.log"):
        assert (b / name).exists(), name


def _transport(run_dir) -> str:
    line = next(x for x in (run_dir / "logs" / "env_server.log").read_text().splitlines() if "listening on" in x)
    return line.rsplit("Zenoh transport: ", 1)[1].rstrip(")")


def test_launch_equals_train_n4(tmp_path):
    a, b = run_both(tmp_path, {"n_agents": 4}, {**SMALL, "iterations": 4})
    assert_same_run(a, b, 4)
    assert _transport(b) == "low-latency"


def test_launch_equals_train_over_the_usual_transport_when_messages_exceed_the_lowlatency_limit(tmp_path):
    """Relay messages of this run can exceed runconfig.LOWLATENCY_MAX_BYTES (4 agents on a complete graph, 40
    episodes of 12 steps), so its sessions keep Zenoh's usual transport; still == train."""
    a, b = run_both(tmp_path, {"n_agents": 4, "graph": "complete"},
                    {**SMALL, "iterations": 2, "horizon": 12, "actor_episodes": 20, "critic_episodes": 20})
    assert_same_run(a, b, 2)
    assert _transport(b) == "usual"


def test_launch_equals_train_line_kappa2_gram(tmp_path):
    """Multi-hop relay (kappa = 2 on a line) and Gram-mode consensus."""
    a, b = run_both(tmp_path, {"n_agents": 5, "graph": "line"},
                    {**SMALL, "iterations": 3, "kappa": 2, "consensus": "gram"})
    assert_same_run(a, b, 3)


def assert_bit_identical(a, b):
    """Fault-free, the default round schedule loses nothing: every value of every round is train's, so theta and
    every metric but timing are equal bit for bit, and no message was missing for any reason."""
    pa, pb = np.load(a / "policy.npz"), np.load(b / "policy.npz")
    for k in pa.files:
        if k != "config_json":  # names the run
            assert np.array_equal(pa[k], pb[k]), k
    ma = [json.loads(x) for x in (a / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (b / "metrics.jsonl").read_text().splitlines()]
    for ra, rb in zip(ma, mb, strict=True):
        assert {k: v for k, v in ra.items() if k not in ("wall_time", "bytes_per_agent")} == \
            {k: v for k, v in rb.items() if k not in ("wall_time", "bytes_per_agent")}
        assert rb["values_missing"] == 0 == rb["messages_lost"]
    for line in (b / "net_metrics.jsonl").read_text().splitlines():
        net = json.loads(line)
        assert net["missing_messages"] == 0 and net["missing_by_reason"] == {"drop": 0, "late": 0, "gone": 0}
    sb = json.loads((b / "summary.json").read_text())
    assert sb["network"]["missing_by_reason"] == {"drop": 0, "late": 0, "gone": 0}


def test_launch_equals_train_default_n10(tmp_path):
    """The default (adaptive) round schedule without faults == train bit for bit."""
    a, b = run_both(tmp_path, {}, {**SMALL, "iterations": 3}, launcher_default=True)
    assert_same_run(a, b, 3)
    assert_bit_identical(a, b)
    cfg = json.loads((b / "config.json").read_text())
    assert cfg["env"]["n_agents"] == 10 and cfg["env"]["graph"] == "ring"
    assert json.loads((b / "run_config.json").read_text())["network"]["deadlines"]["round_schedule"] == "adaptive"
