"""Secure by default and `--tls` (issue 12): certificates, session configs, and intruders against a running run.

Ring of 4 agents: agent 0's neighbours are 1 and 3; agent 2 is not a neighbour of 0.
With `momarl launch --tls` every process has a certificate of the run CA (CN = its principal), links are
tls/ only with mutual authentication, usrpwd refuses non-neighbours at link set-up, and Zenoh access control
admits per certificate CN only the keys of the protocol between the two processes. Intruders (each its own
process, tests/tls_intruder.py) try: plain tcp, a certificate of another CA, a non-neighbour's certificate
(with its own and with a stolen neighbour's password), and a neighbour's certificate publishing on keys it
may not use. None of them receives anything or gets anything accepted (the one key a neighbour may use is the
control: garbage there reaches agent 0, which rejects it); the run equals `momarl train` bit for bit.
"""

from __future__ import annotations

import json
import os
import signal
import stat
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from conftest import LaunchedRun, run_tool

from momarl.agent_node.provision import provision_run_config
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.netmodels import Deadlines, NetworkConfig, TlsConfig, UsrPwdAuth
from momarl.agent_node.runtime.runconfig import default_network, read_run_config, write_run_config
from momarl.agent_node.runtime.sessions import agent_session_config, env_session_config
from momarl.agent_node.runtime.tls import CA_FILE, describe, endpoint_host, generate_run_pki, key_file
from momarl.env_server.factory import build_env, env_spec_of
from momarl.launch.cli import main as cli_main
from momarl.launch.run import train

TOOL = Path(__file__).resolve().parent / "tls_intruder.py"
# rounds that wait for every neighbour (theta == train), where the runtime offers another schedule
LOCKSTEP = ["--round-schedule", "lockstep"] if "round_schedule" in Deadlines.model_fields else []
PARAMS = {"horizon": 4, "actor_episodes": 3, "critic_episodes": 3, "consensus_rounds": 4, "k_lambda": 2,
          "iterations": 350}


def run_intruder(args: list[str], timeout: float = 40) -> dict:
    """tests/tls_intruder.py ARGS in its own process group (always ended); its JSON line."""
    return run_tool(args, timeout, tool=TOOL)


# ----------------------------------------------------------------------------- certificates (no network)
def test_run_pki_names_modes_and_no_ca_key(tmp_path):
    d = tmp_path / "tls"
    generate_run_pki(d, {"env": ["127.0.0.1"], "agent-0": ["agent-0"], "agent-1": ["::1"]})
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    assert sorted(p.name for p in d.iterdir()) == sorted(
        [CA_FILE] + [f"{p}.{x}" for p in ("env", "agent-0", "agent-1") for x in ("pem", "key")])
    for p in ("env", "agent-0", "agent-1"):
        assert stat.S_IMODE(key_file(d, p).stat().st_mode) == 0o600
        assert b"PRIVATE KEY" in key_file(d, p).read_bytes()
    assert describe(d, "agent-0") | {"not_after": None} == {"cn": "agent-0", "issuer": "momarl run CA",
                                                            "san": ["agent-0"], "not_after": None}
    assert describe(d, "env")["san"] == ["127.0.0.1"] and describe(d, "agent-1")["san"] == ["::1"]
    # the CA's private key is never written: one private key per process, nothing else
    assert sum(b"PRIVATE KEY" in p.read_bytes() for p in d.iterdir()) == 3
    assert [endpoint_host(e) for e in ("tls/10.0.0.7:7447", "tls/[::1]:1", "tls/agent-3:7447")] == [
        "10.0.0.7", "::1", "agent-3"]


def test_session_configs_tls_acl_and_usrpwd(tmp_path):
    net = default_network(4, run_id="r", auth=True, tls_dir=tmp_path / "tls")
    assert all(e.startswith("tls/127.0.0.1:") for e in [*net.agents, net.env_server])
    conf, dict_file = agent_session_config(net, 0, (1, 3), tmp_path, max_message_size=123456)
    try:
        assert sorted(dict_file.read_text().split()) == sorted([f"agent-1:{net.auth.passwords['agent-1']}",
                                                                f"agent-3:{net.auth.passwords['agent-3']}"])
    finally:
        dict_file.unlink()
    link = conf["transport"]["link"]
    assert link["protocols"] == ["tls"] and link["tls"]["enable_mtls"] and link["tls"]["verify_name_on_connect"]
    assert link["tls"]["connect_certificate"].endswith("/agent-0.pem")
    assert link["rx"] == {"max_message_size": 123456}  # TLS's link section joins the size limit, not replaces it
    acl = conf["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [["agent-1"], ["agent-3"], ["env"]]
    allowed = {(r["id"].rsplit("-", 1)[0], r["messages"][0], r["flows"][0]): r["key_exprs"] for r in acl["rules"]}
    assert allowed[("agent-1", "put", "ingress")] == ["momarl/r/link/1/0/nb"]
    assert allowed[("agent-1", "put", "egress")] == ["momarl/r/link/0/1/nb"]
    assert allowed[("env", "put", "ingress")] == ["momarl/r/env/0/obs"]
    assert allowed[("env", "put", "egress")] == ["momarl/r/env/0/act"]
    assert all(r["permission"] == "allow" for r in acl["rules"])
    conf, dict_file = env_session_config(net, tmp_path)
    dict_file.unlink()
    env_rules = {(r["id"].rsplit("-", 1)[0], r["messages"][0], r["flows"][0]): r["key_exprs"]
                 for r in conf["access_control"]["rules"]}
    assert env_rules[("agent-2", "put", "ingress")] == ["momarl/r/env/2/act"]
    assert env_rules[("agent-2", "put", "egress")] == ["momarl/r/env/2/obs"]
    # the run config names files, it holds no key material
    write_run_config(tmp_path / "rc.json", load_config(None, {"env": {"n_agents": 4}}), net,
                     env_spec_of(build_env(load_config(None, {"env": {"n_agents": 4}}).env)))
    assert b"PRIVATE KEY" not in (tmp_path / "rc.json").read_bytes()
    with pytest.raises(ValueError, match="every endpoint must be tls/"):
        NetworkConfig(run_id="r", agents=["tcp/a:1"], env_server="tls/e:1", tls=TlsConfig(dir="/x"))
    with pytest.raises(ValueError, match="absolute"):
        TlsConfig(dir="relative/tls")


def test_provision_fills_in_passwords_and_certificates(tmp_path):
    """The compose flow: a run config that asks for auth and TLS without secrets; provision fills them in once;
    a process refuses to start before."""
    cfg = load_config(None, {"env": {"n_agents": 3}})
    tls_dir = tmp_path / "run" / "tls"
    net = NetworkConfig(run_id="r", agents=[f"tls/agent-{i}:7447" for i in range(3)], env_server="tls/env-server:7447",
                        auth=UsrPwdAuth(), tls=TlsConfig(dir=str(tls_dir)))
    rc = tmp_path / "run_config.json"
    write_run_config(rc, cfg, net, env_spec_of(build_env(cfg.env)))
    from momarl.agent_node.runtime.config import UserError

    with pytest.raises(UserError, match="no password for agent-1: provision"):
        agent_session_config(read_run_config(rc).net, 1, (0, 2), tmp_path)
    assert provision_run_config(rc).startswith("generated 4 passwords and a run CA and 4 certificates")
    net2 = read_run_config(rc).net
    assert len(net2.auth.passwords) == 4 and describe(tls_dir, "agent-2")["san"] == ["agent-2"]
    assert describe(tls_dir, "env")["san"] == ["env-server"]
    ca = (tls_dir / CA_FILE).read_bytes()
    assert provision_run_config(rc) == "nothing to do (already provisioned)"
    assert read_run_config(rc).net == net2 and (tls_dir / CA_FILE).read_bytes() == ca
    assert stat.S_IMODE(rc.stat().st_mode) == 0o600


def test_launch_security_flags(tmp_path, capsys):
    base = ["launch", "--agents", "3", "--out", str(tmp_path), "--no-progress"]
    assert cli_main([*base, "--insecure", "--tls"]) == 2
    assert "--insecure turns authentication off" in capsys.readouterr().err


# ----------------------------------------------------------------------------- a launched --tls run
def _toml(tmp_path):
    p = tmp_path / "tls.toml"
    p.write_text("[env]\nn_agents = 4\n[params]\n" + "".join(f"{k} = {v}\n" for k, v in PARAMS.items()))
    return p


@pytest.mark.zenoh
@pytest.mark.timeout(240)
def test_tls_run_refuses_intruders_and_equals_train(tmp_path):
    out = tmp_path / "runs"
    other_ca = tmp_path / "other-ca"
    generate_run_pki(other_ca, {"agent-1": ["127.0.0.1"], "agent-2": ["127.0.0.1"]})
    args = ["--config", str(_toml(tmp_path)), "--out", str(out), "--run-name", "tls", "--no-progress",
            "--eval-episodes", "5", "--tls", *LOCKSTEP]
    run_dir = out / "tls"
    with LaunchedRun(args, run_dir) as run:
        run.wait_ready(90)
        rc = run_dir / "run_config.json"
        net = read_run_config(rc).net
        r, pw, tls = net.run_id, net.auth.passwords, net.tls.dir
        a0, env = net.agents[0], net.env_server
        agent0_keys = [f"momarl/{r}/link/1/0/nb", f"momarl/{r}/link/3/0/nb", f"momarl/{r}/env/0/obs",
                       f"momarl/{r}/env/0/act"]
        pub0 = [x for k in agent0_keys for x in ("--publish", k)]

        def creds(user):
            return ["--user", user, "--password", pw[user]]

        as_ = {p: ["--cert-dir", tls, "--as", p] for p in ("agent-1", "agent-2")}
        intruders = {
            "plain tcp, neighbour's password": ["--connect", a0.replace("tls/", "tcp/"), *creds("agent-1"), *pub0],
            "tls without a certificate": ["--connect", a0, *pub0],  # (no client certificate: mTLS refuses)
            "other CA's agent-1": ["--connect", a0, "--cert-dir", str(other_ca), "--as", "agent-1",
                                   *creds("agent-1"), *pub0],
            "non-neighbour agent-2": ["--connect", a0, *as_["agent-2"], *creds("agent-2"), *pub0],
            "agent-2 cert, stolen agent-1 password": ["--connect", a0, *as_["agent-2"], *creds("agent-1"), *pub0,
                                                      "--subscribe", f"momarl/{r}/link/*/1/nb"],
            "agent-2 at the env server as agent 0": ["--connect", env, *as_["agent-2"], *creds("agent-2"),
                                                     "--publish", f"momarl/{r}/env/0/act",
                                                     "--subscribe", f"momarl/{r}/env/0/obs"],
            # agent 1 is a neighbour of 0: it may send link/1/0/nb (garbage there is a control: agent 0 receives
            # and rejects it), nothing else
            "neighbour agent-1 on others' keys": ["--connect", a0, *as_["agent-1"], *creds("agent-1"),
                                                  "--publish", f"momarl/{r}/link/1/0/nb",
                                                  "--publish", f"momarl/{r}/link/3/0/nb", "--publish",
                                                  f"momarl/{r}/env/0/obs", "--publish", f"momarl/{r}/link/2/0/nb",
                                                  "--subscribe", f"momarl/{r}/link/*/1/nb"],
        }
        with ThreadPoolExecutor(len(intruders)) as pool:
            res = dict(zip(intruders, pool.map(lambda a: run_intruder(["--run-config", str(rc), *a]),
                                               intruders.values()), strict=True))
        done_before = (run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        assert run.wait(timeout=150) == 0, run.output()
    assert done_before < PARAMS["iterations"], "the run ended before the intruders were done; raise iterations"

    for name in ("plain tcp, neighbour's password", "tls without a certificate", "other CA's agent-1",
                 "non-neighbour agent-2"):  # refused at link set-up
        assert res[name]["peers"] == 0 and res[name]["seen"] == {} and res[name]["liveliness"] == [], (name, res[name])
    # the link comes up (a stolen password admits it) but access control, by certificate CN, lets nothing through
    stolen = res["agent-2 cert, stolen agent-1 password"]
    assert stolen["peers"] == 1 and stolen["seen"] == {} and stolen["liveliness"] == [], stolen
    # agent 2's certificate at the env server: at most agent 2's own observations (it holds 2's identity; whether
    # they reach it depends on timing: seen in some runs, not in others), never agent 0's, and its
    # actions for agent 0 are dropped (the env server rejected nothing, below); the link itself is up
    as2 = res["agent-2 at the env server as agent 0"]
    assert as2["peers"] == 1 and set(as2["seen"]) <= {f"momarl/{r}/env/2/obs"}, as2
    assert all("/agent/0" not in k for k in as2["liveliness"]), as2
    nb = res["neighbour agent-1 on others' keys"]
    assert nb["peers"] == 1 and nb["sent"] > 0
    # control: the neighbour's certificate works: it receives what agent 0 sends agent 1, and 0's tokens
    assert set(nb["seen"]) == {f"momarl/{r}/link/0/1/nb"}, nb["seen"]
    assert f"momarl/{r}/alive/agent/0" in nb["liveliness"], nb["liveliness"]
    # the control: garbage on the one key agent 1 may use reached agent 0 (and was rejected there)
    s0 = json.loads((run_dir / "agents" / "agent_0.summary.json").read_text())
    assert set(s0["rejected"]) == {"not_msgpack"} and 0 < s0["rejected"]["not_msgpack"] <= nb["sent"] // 4, s0
    # and nothing else any intruder published was accepted: no other process rejected (or even received) a message
    for i in range(4):
        s = json.loads((run_dir / "agents" / f"agent_{i}.summary.json").read_text())
        assert i == 0 or s["rejected"] == {}, (i, s)
        assert s["counters"].get("stale", 0) == 0 and s["counters"].get("duplicate", 0) == 0
    assert json.loads((run_dir / "env_server.summary.json").read_text())["rejected"] == {}
    # private keys: 0600 and never in a log
    keys = sorted((run_dir / "tls").glob("*.key"))
    assert [p.name for p in keys] == [f"{x}.key" for x in ("agent-0", "agent-1", "agent-2", "agent-3", "env")]
    for p in keys:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    logs = b"".join(p.read_bytes() for p in (run_dir / "logs").iterdir()) + (out / "tls.launcher.log").read_bytes()
    assert b"PRIVATE KEY" not in logs and b"BEGIN" not in logs
    # bit for bit the in-process result
    cfg = load_config(_toml(tmp_path), {"out": out, "run_name": "inproc", "progress": False})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    assert np.array_equal(np.load(out / "inproc" / "policy.npz")["theta"], np.load(run_dir / "policy.npz")["theta"])


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_default_launch_refuses_a_stranger_insecure_does_not(tmp_path, capsys):
    """No flag: usrpwd (a session without credentials gets no link); --insecure: anyone, with a warning. Either
    way the run goes on after the stranger left; the test then ends it with Ctrl-C (it is long enough to outlast
    the stranger on any machine)."""
    out = tmp_path / "runs"
    base = ["--config", str(_toml(tmp_path)), "--out", str(out), "--no-progress", "--eval-episodes", "5",
            "--iterations", "100000"]
    res = {}
    for name, extra in (("default", []), ("insecure", ["--insecure"])):
        with LaunchedRun([*base, "--run-name", name, *extra], out / name) as run:
            run.wait_ready(60)
            rc = out / name / "run_config.json"
            net = read_run_config(rc).net
            res[name] = run_intruder(["--run-config", str(rc), "--connect", net.agents[0], "--duration", "0.5"])
            done = (out / name / "env_metrics.jsonl").read_bytes().count(b"\n")
            run.wait_iterations(done + 2, 60)  # still stepping after the stranger (raises if the run ended)
            os.kill(run.proc.pid, signal.SIGINT)
            assert run.wait(timeout=90) == 130, run.output()  # a bound on ending, not a speed
        res[name]["auth"] = net.auth_on
        res[name]["log"] = run.output()
    assert res["default"]["auth"] and res["default"]["peers"] == 0 and res["default"]["seen"] == {}
    assert not res["insecure"]["auth"] and res["insecure"]["peers"] == 1 and res["insecure"]["seen"] != {}
    warning = [ln for ln in res["insecure"]["log"].splitlines() if "warning: --insecure" in ln]
    assert len(warning) == 1 and "--insecure" not in res["default"]["log"]
