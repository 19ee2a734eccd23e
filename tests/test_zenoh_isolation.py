"""Neighbour-only communication is enforced by the network.

Ring of 4 agents: agent 0's neighbours are 1 and 3; agent 2 is not a neighbour of 0.
- auth on (usrpwd from run_config.json): a process without credentials, with a non-neighbour's credentials
  or with a wrong password cannot open a link to agent 0 (nor to its neighbour 1, nor to the env server),
  so it can neither get a message to agent 0 nor read one; a configured neighbour's credentials can.
- auth off (--insecure): a peer connected only to agent 2 sees agent 2's traffic but none of agent 0's, and what it
  publishes on agent 0's keys never reaches agent 0.
In both cases the run is undisturbed: theta equals the in-process result and nothing was rejected.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from conftest import LaunchedRun, run_tool

from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.runconfig import read_run_config
from momarl.launch.run import train

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(150)]

PARAMS = {"horizon": 4, "actor_episodes": 3, "critic_episodes": 3, "consensus_rounds": 4, "k_lambda": 2,
          "iterations": 150}


def _toml(tmp_path):
    p = tmp_path / "iso.toml"
    p.write_text("[env]\nn_agents = 4\n[params]\n" + "".join(f"{k} = {v}\n" for k, v in PARAMS.items()))
    return p


def _run(tmp_path, name, auth: bool, intruders):
    """Start a run, let the intruders act while it runs, let it finish; -> (run dir, intruder results)."""
    out = tmp_path / "runs"
    args = ["--config", str(_toml(tmp_path)), "--out", str(out), "--run-name", name, "--no-progress",
            "--eval-episodes", "5"] + ([] if auth else ["--insecure"])  # usrpwd is the default
    with LaunchedRun(args, out / name) as run:
        run.wait_ready(60)
        run_config = out / name / "run_config.json"
        _cfg, net, _spec = read_run_config(run_config)
        with ThreadPoolExecutor(len(intruders)) as pool:
            results = list(pool.map(lambda spec: run_tool(["intruder", "--run-config", str(run_config),
                                                            *spec(net)], timeout=30), intruders))
        done_before = (out / name / "env_metrics.jsonl").read_bytes().count(b"\n")
        rc = run.wait(timeout=90)
        assert rc == 0, run.output()
    assert done_before < PARAMS["iterations"], "the run ended before the intruders were done; raise iterations"
    return out / name, net, results


def _same_as_train(tmp_path, run_dir):
    cfg = load_config(_toml(tmp_path), {"out": tmp_path / "runs", "run_name": run_dir.name + "-inproc",
                                        "progress": False})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    a = np.load(run_dir.parent / (run_dir.name + "-inproc") / "policy.npz")["theta"]
    b = np.load(run_dir / "policy.npz")["theta"]
    assert np.abs(a - b).max() <= 1e-9


def _undisturbed(run_dir):
    for i in range(4):
        s = json.loads((run_dir / "agents" / f"agent_{i}.summary.json").read_text())
        assert s["rejected"] == {}, (i, s)
        assert s["counters"].get("stale", 0) == 0 and s["counters"].get("duplicate", 0) == 0
    env = json.loads((run_dir / "env_server.summary.json").read_text())
    assert env["rejected"] == {}


def _agent0_keys(run: str) -> list[str]:
    return [f"momarl/{run}/link/1/0/nb", f"momarl/{run}/link/3/0/nb", f"momarl/{run}/env/0/obs",
            f"momarl/{run}/env/0/act"]


def _publish(net):
    return [x for k in _agent0_keys(net.run_id) for x in ("--publish", k)]


def test_auth_refuses_everyone_but_configured_neighbours(tmp_path):
    pw = None

    def creds(user, wrong=False):
        def f(net):
            nonlocal pw
            pw = net.auth.passwords
            return ["--user", user, "--password", "wrong" if wrong else net.auth.passwords[user]]
        return f

    intruders = [
        lambda net: ["--connect", net.agents[0], *_publish(net)],  # no credentials at all
        lambda net: ["--connect", net.agents[0], *creds("agent-2")(net), *_publish(net)],  # a non-neighbour
        lambda net: ["--connect", net.agents[0], *creds("agent-1", wrong=True)(net), *_publish(net)],
        lambda net: ["--connect", net.agents[1], *_publish(net)],  # a neighbour of 0, no credentials
        lambda net: ["--connect", net.env_server, *_publish(net)],  # the env server, no credentials
        # the controls: with a configured peer's credentials each of those endpoints is reachable, so only the
        # credentials decided above
        lambda net: ["--connect", net.agents[0], *creds("agent-1")(net)],
        lambda net: ["--connect", net.agents[1], *creds("agent-0")(net)],
        lambda net: ["--connect", net.env_server, *creds("agent-3")(net)],
    ]
    run_dir, net, res = _run(tmp_path, "auth", True, intruders)
    for k, r in enumerate(res[:5]):
        assert r["peers"] == 0 and r["peers_end"] == 0, (k, r)
        assert r["seen"] == {} and r["liveliness"] == [], (k, r)
        assert r["sent"] > 0
    assert [r["peers"] for r in res[5:]] == [1, 1, 1], res[5:]
    assert any(k.startswith(f"momarl/{net.run_id}/alive/agent/0") for k in res[5]["liveliness"])
    _undisturbed(run_dir)
    _same_as_train(tmp_path, run_dir)


def test_non_neighbour_peer_sees_none_of_agent0_traffic(tmp_path):
    intruders = [lambda net: ["--connect", net.agents[2], *_publish(net), "--duration", "1.5"]]
    run_dir, net, (r,) = _run(tmp_path, "noauth", False, intruders)
    assert r["peers"] == 1
    run = net.run_id
    mine = [k for k in r["seen"] if k.startswith(f"momarl/{run}/link/0/") or "/0/nb" in k
            or k.startswith(f"momarl/{run}/env/0/")]
    assert mine == [], mine
    assert any(k.startswith(f"momarl/{run}/link/2/") for k in r["seen"]), r["seen"]  # control: 2's own traffic
    assert not any("/agent/0" in k or "/agent/1" in k or "/agent/3" in k or k.endswith("/env")
                   for k in r["liveliness"]), r["liveliness"]
    _undisturbed(run_dir)
    _same_as_train(tmp_path, run_dir)
