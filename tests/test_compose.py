"""`momarl compose`: the generated compose file, and the distributed run as containers on a real Docker Engine."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from agent_node.netconfig import NetworkConfig, agent_session_config, env_session_config
from launch.cli import main as cli_main
from launch.config import load_config
from launch.launch import LaunchOptions, finalize_run, launch


# ----------------------------------------------------------------------------- endpoint split (no Docker)
def test_listen_endpoint_split():
    """Containers listen on tcp/0.0.0.0:7447 and are reached by their service name."""
    net = NetworkConfig(run_id="r", agents=[f"tcp/agent-{i}:7447" for i in range(3)], env_server="tcp/env-server:7447",
                        agents_listen=["tcp/0.0.0.0:7447"] * 3, env_server_listen="tcp/0.0.0.0:7447")
    conf, _ = agent_session_config(net, 2, (0, 1))
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert conf["connect"]["endpoints"] == ["tcp/agent-0:7447", "tcp/agent-1:7447", "tcp/env-server:7447"]
    conf, _ = env_session_config(net)
    assert conf["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"] and conf["connect"]["endpoints"] == []
    # default: listen where the others connect
    plain = NetworkConfig(run_id="r", agents=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], env_server="tcp/127.0.0.1:3")
    assert agent_session_config(plain, 1, (0,))[0]["listen"]["endpoints"] == ["tcp/127.0.0.1:2"]
    assert env_session_config(plain)[0]["listen"]["endpoints"] == ["tcp/127.0.0.1:3"]
    with pytest.raises(ValueError, match="agents_listen lists 1 endpoints for 2 agents"):
        NetworkConfig(run_id="r", agents=["tcp/a:1", "tcp/b:1"], env_server="tcp/e:1", agents_listen=["tcp/0.0.0.0:1"])
    with pytest.raises(ValueError, match="not a Zenoh endpoint"):
        NetworkConfig(run_id="r", agents=["tcp/a:1"], env_server="tcp/e:1", env_server_listen="0.0.0.0")


# ----------------------------------------------------------------------------- finalize (no Docker)
@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_finalize_rebuilds_what_launch_wrote(tmp_path, capsys):
    """`momarl finalize RUN_DIR` builds metrics.jsonl, net_metrics.jsonl, policy.npz and summary.json from the
    processes' files alone, the same as `momarl launch` wrote them."""
    cfg = load_config(None, {"env": {"n_agents": 3}, "params": {"iterations": 2, "horizon": 3, "actor_episodes": 2,
                                                                  "critic_episodes": 2, "consensus_rounds": 3},
                             "out": tmp_path, "run_name": "L", "progress": False})
    launch(LaunchOptions(run=cfg, eval_episodes=10), log=lambda *a: None)
    run, copy = tmp_path / "L", tmp_path / "copy"
    shutil.copytree(run, copy)
    for name in ("metrics.jsonl", "net_metrics.jsonl", "summary.json", "policy.npz", "config.json"):
        (copy / name).unlink()
    assert cli_main(["finalize", str(copy), "--eval-episodes", "10"]) == 0
    assert "final J: J1 = " in capsys.readouterr().out
    for name in ("metrics.jsonl", "net_metrics.jsonl", "config.json"):
        assert (copy / name).read_text() == (run / name).read_text(), name
    a, b = np.load(run / "policy.npz"), np.load(copy / "policy.npz")
    assert sorted(a.files) == sorted(b.files) and np.array_equal(a["theta"], b["theta"])
    sa, sb = json.loads((run / "summary.json").read_text()), json.loads((copy / "summary.json").read_text())
    assert sa.keys() == sb.keys()
    for k in ("final_J", "final_J_se", "network", "iterations", "seed"):
        assert sa[k] == sb[k], k
    assert sb["wall_time_s"] > 0 and sb["startup_s"] >= 0 and sb["startup_to_first_step_s"] >= 0
    # idempotent, and an incomplete run is refused with one line naming what is missing
    assert finalize_run(copy, 10)["final_J"] == sa["final_J"]
    (copy / "agents" / "theta_1.npy").unlink()
    assert cli_main(["finalize", str(copy)]) == 1
    assert "is not a finished run: theta_1.npy missing" in capsys.readouterr().err
    assert cli_main(["finalize", str(tmp_path / "nothing")]) == 2
