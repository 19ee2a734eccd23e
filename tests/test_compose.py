"""`momarl compose`: the generated compose file, and the distributed run as containers on a real Docker Engine."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from agent_node.netconfig import NetworkConfig, agent_session_config, env_session_config
from launch.cli import main as cli_main
from launch.compose import ComposeOptions, build_compose
from launch.config import load_config
from launch.launch import LaunchOptions, finalize_run, launch

ROOT = Path(__file__).resolve().parents[1]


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


# ----------------------------------------------------------------------------- the generator (no Docker)
def test_checked_in_compose_file_is_the_generators_default_output(tmp_path, capsys):
    """docker-compose.yml and compose/run_config.json at the top level == `momarl compose` with no flags."""
    out = tmp_path / "docker-compose.yml"
    assert cli_main(["compose", "--output", str(out)]) == 0
    assert "20 per-link networks" in capsys.readouterr().out
    assert out.read_text() == (ROOT / "docker-compose.yml").read_text(), "regenerate it: momarl compose"
    assert (tmp_path / "compose" / "run_config.json").read_text() == (ROOT / "compose" / "run_config.json").read_text()


def _services_networks(compose: dict) -> dict[str, set[str]]:
    return {name: set(s.get("networks", [])) for name, s in compose["services"].items()}


@pytest.mark.parametrize("graph,n,kappa", [("ring", 10, 1), ("line", 5, 2), ("grid", 9, 1), ("complete", 4, 1)])
def test_per_link_networks_are_the_graph(graph, n, kappa):
    cfg = load_config(None, {"env": {"n_agents": n, "graph": graph}, "params": {"kappa": kappa}})
    compose, run_cfg, net, res, _ = build_compose(ComposeOptions(run=cfg))
    from launch.config import build_graph_from_config

    g = build_graph_from_config(cfg.env)
    nets = _services_networks(compose)
    assert res.network_mode == "per-link" and res.networks == len(g.edges) + n == len(compose["networks"])
    assert all(v == {"internal": True} for v in compose["networks"].values())
    for i in range(n):
        for j in range(n):
            if i != j:  # agents share a network exactly when they are graph neighbours
                assert bool(nets[f"agent-{i}"] & nets[f"agent-{j}"]) == (j in g.neighbours(i)), (i, j)
        assert nets[f"agent-{i}"] & nets["env-server"] == {f"env-{i}"}
    assert compose["services"]["finalize"]["network_mode"] == "none"
    assert set(compose["services"]["finalize"]["depends_on"]) == {"env-server"} | {f"agent-{i}" for i in range(n)}
    assert net.agents[3] == "tcp/agent-3:7447" and net.agent_listen(3) == "tcp/0.0.0.0:7447" and not net.auth_on
    assert run_cfg.out == Path("/home/momarl/runs") and run_cfg.run_name == res.run_name


def test_above_the_network_limit_shared_network_with_auth(tmp_path, capsys):
    """16 agents on a ring need 32 networks > 30: one shared network + usrpwd auth, said on stderr and in the file;
    forcing per-link is an error, not a broken file."""
    out = tmp_path / "big.yml"
    assert cli_main(["compose", "--agents", "16", "--output", str(out), "--config-dir", "big"]) == 0
    err = capsys.readouterr().err
    assert "warning: 16 edges + 16 agent-env links need 32 networks" in err and "ONE shared network" in err
    text = out.read_text()
    assert "# WARNING: 16 edges + 16 agent-env links need 32 networks" in text
    rc = json.loads((tmp_path / "big" / "run_config.json").read_text())
    assert rc["network"]["auth"]["enabled"] and len(rc["network"]["auth"]["passwords"]) == 17
    assert (tmp_path / "big" / "run_config.json").stat().st_mode & 0o777 == 0o600
    cfg = load_config(None, {"env": {"n_agents": 16}})
    compose, *_ = build_compose(ComposeOptions(run=cfg))
    assert all(v == {"momarl"} for k, v in _services_networks(compose).items() if k not in ("prepare", "finalize"))
    assert cli_main(["compose", "--agents", "16", "--network-mode", "per-link", "--output", str(out)]) == 2
    assert "needs 32 networks" in capsys.readouterr().err
    # an engine with bigger address pools: say so
    assert build_compose(ComposeOptions(run=cfg, max_networks=32))[3].network_mode == "per-link"
    assert build_compose(ComposeOptions(run=load_config(None, {"env": {"n_agents": 15}})))[3].networks == 30


def test_compose_usage_errors(tmp_path, capsys):
    out = str(tmp_path / "x.yml")
    for argv, msg in [(["--algorithm", "centralized"], "distributed only"), (["--drop", "0.1"], "injected faults"),
                      (["--run-name", "a b"], "--run-name must match"), (["--restart", "sometimes"], "--restart"),
                      (["--neighbour-timeout", "0"], "--neighbour-timeout must be > 0"),
                      (["--out", "a", "--runs-dir", "b"], "--out and --runs-dir")]:
        assert cli_main(["compose", "--output", out, *argv]) == 2, argv
        assert msg in capsys.readouterr().err, argv
    assert not Path(out).exists()


def test_edges_file_travels_with_the_run_config(tmp_path):
    edges = tmp_path / "e.txt"
    edges.write_text("0 1\n1 2\n")
    assert cli_main(["compose", "--agents", "3", "--graph", "edges", "--edges-file", str(edges),
                     "--output", str(tmp_path / "c.yml")]) == 0
    rc = json.loads((tmp_path / "compose" / "run_config.json").read_text())
    assert rc["env"]["edges_file"] == "/home/momarl/runs/compose-N3-edges-k1-T300-s0/edges.txt"
    assert (tmp_path / "compose" / "edges.txt").read_text() == "0 1\n1 2\n"
    assert "edges.txt" in (tmp_path / "c.yml").read_text()
