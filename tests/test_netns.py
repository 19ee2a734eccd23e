"""Every process in its own network namespace: the run over links that exist only where the graph has an edge.

Ring of 4 agents + the env server, five namespaces created (and always deleted) by the test. One veth pair per
graph edge and one per agent-env link, each with its own /30 inside 10.213.0.0/16; every process has a host
address 10.213.200.<k> on its namespace's loopback, reached only over its links (a route per neighbour and one to
the env server). Nothing of it exists outside the namespaces, and agent 0 has no route at all to agent 2 (not a
neighbour). Each process is started by hand with `ip netns exec` (as on separate hosts, from one run config),
the results merged by `finalize_run`; theta equals `momarl train` bit for bit, with usrpwd (the default) and
with mutual TLS (certificates whose SAN is the namespace's host address).
Skipped when not root or `ip netns` is unavailable.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from momarl.agent_node.runtime.config import build_graph_from_config, load_config
from momarl.agent_node.runtime.netmodels import Deadlines, NetworkConfig, TlsConfig
from momarl.agent_node.runtime.process_frame import PARENT_ENV
from momarl.agent_node.runtime.runconfig import random_passwords, write_run_config
from momarl.agent_node.runtime.rundir import RunDir
from momarl.agent_node.runtime.tls import generate_run_pki
from momarl.env_server.factory import build_env, env_spec_of
from momarl.launch.launch import finalize_run
from momarl.launch.run import train

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(240)]

N = 4
PORT = 7447
PARAMS = {"horizon": 4, "actor_episodes": 2, "critic_episodes": 2, "consensus_rounds": 3, "iterations": 6}
ENV_HOST = "10.213.200.100"


def _ip_netns_usable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns)"
    if shutil.which("ip") is None:
        return "no ip command"
    probe = f"momarl-probe-{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, timeout=10)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.decode().strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)
    return None


_reason = _ip_netns_usable()
pytestmark.append(pytest.mark.skipif(_reason is not None, reason=_reason or ""))


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def must(*args: str) -> None:
    r = ip(*args)
    assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr}"


def agent_host(i: int) -> str:
    return f"10.213.200.{i + 1}"


class Topology:
    """The namespaces and veth pairs of one run; `close()` deletes every namespace (and so every veth in it)."""

    def __init__(self, edges: list[tuple[int, int]]):
        tag = f"{os.getpid() % 100000}"
        self.ns = {f"a{i}": f"momarl-{tag}-a{i}" for i in range(N)} | {"env": f"momarl-{tag}-env"}
        self.created: list[str] = []
        self.links: list[tuple[str, str]] = []
        self.tag = tag
        try:
            for name in self.ns.values():
                must("netns", "add", name)
                self.created.append(name)
                must("-n", name, "link", "set", "lo", "up")
            for i in range(N):
                must("-n", self.ns[f"a{i}"], "addr", "add", f"{agent_host(i)}/32", "dev", "lo")
            must("-n", self.ns["env"], "addr", "add", f"{ENV_HOST}/32", "dev", "lo")
            pairs = [(f"a{a}", f"a{b}", agent_host(a), agent_host(b)) for a, b in edges]
            pairs += [(f"a{i}", "env", agent_host(i), ENV_HOST) for i in range(N)]
            for k, (x, y, host_x, host_y) in enumerate(pairs):
                self._veth(k, x, y, host_x, host_y)
        except BaseException:
            self.close()
            raise

    def _veth(self, k: int, x: str, y: str, host_x: str, host_y: str) -> None:
        """A veth pair between namespaces x and y, 10.213.k.1/30 and .2/30, and a route to each side's host address
        over it (the only way to reach that host)."""
        nx, ny = self.ns[x], self.ns[y]
        vx, vy = f"v{self.tag}x{k}", f"v{self.tag}y{k}"
        must("link", "add", vx, "netns", nx, "type", "veth", "peer", "name", vy, "netns", ny)
        must("-n", nx, "addr", "add", f"10.213.{k}.1/30", "dev", vx)
        must("-n", ny, "addr", "add", f"10.213.{k}.2/30", "dev", vy)
        must("-n", nx, "link", "set", vx, "up")
        must("-n", ny, "link", "set", vy, "up")
        must("-n", nx, "route", "add", f"{host_y}/32", "via", f"10.213.{k}.2", "dev", vx, "src", host_x)
        must("-n", ny, "route", "add", f"{host_x}/32", "via", f"10.213.{k}.1", "dev", vy, "src", host_y)
        self.links.append((x, y))

    def routable(self, frm: str, addr: str) -> bool:
        return ip("-n", self.ns[frm], "route", "get", addr).returncode == 0

    def close(self) -> None:
        for name in self.created:
            ip("netns", "del", name)
        self.created = []


@pytest.fixture
def topology():
    cfg = load_config(None, {"env": {"n_agents": N}})
    topo = Topology(list(build_graph_from_config(cfg.env).edges))
    try:
        yield topo
    finally:
        topo.close()
    leftover = [n for n in topo.ns.values() if n in ip("netns", "list").stdout]
    assert leftover == [], leftover


def _start(topo: Topology, ns_key: str, argv: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
    with open(log, "wb") as f:
        return subprocess.Popen(["ip", "netns", "exec", topo.ns[ns_key], *argv], stdin=subprocess.DEVNULL, stdout=f,
                                stderr=subprocess.STDOUT, start_new_session=True, env=env)


def _end(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    for p in procs:
        p.wait(timeout=10)


@pytest.mark.parametrize("security", ["usrpwd", "tls"])
def test_run_across_namespaces_equals_train(topology, tmp_path, security):
    # only the graph's links exist: agent 0 reaches 1, 3 and the env server, has no route to 2; nothing outside
    assert topology.routable("a0", agent_host(1)) and topology.routable("a0", agent_host(3))
    assert topology.routable("a0", ENV_HOST) and not topology.routable("a0", agent_host(2))
    assert not topology.routable("a1", agent_host(3)) and topology.routable("env", agent_host(2))
    assert agent_host(0) not in ip("-o", "addr").stdout  # the addresses exist only inside the namespaces
    out = tmp_path / "runs"
    cfg = load_config(None, {"env": {"n_agents": N}, "params": PARAMS, "out": out, "run_name": "netns",
                             "progress": False})
    files = RunDir(out / "netns")
    files.root.mkdir(parents=True)
    proto = "tls" if security == "tls" else "tcp"
    net = NetworkConfig(run_id="netns", agents=[f"{proto}/{agent_host(i)}:{PORT}" for i in range(N)],
                        env_server=f"{proto}/{ENV_HOST}:{PORT}",
                        auth=random_passwords(["env"] + [f"agent-{i}" for i in range(N)]),
                        deadlines=Deadlines(round_schedule="lockstep"),  # theta == train bit for bit
                        tls=TlsConfig(dir=str(files.root / "tls")) if proto == "tls" else None)
    if net.tls_on:
        generate_run_pki(Path(net.tls.dir), net.san_hosts())
    write_run_config(files.run_config, cfg, net, env_spec_of(build_env(cfg.env)))
    files.logs.mkdir()
    rc = str(files.run_config)
    procs = []
    try:
        procs.append(_start(topology, "env", [sys.executable, "-m", "momarl.env_server.process", "--run-config", rc],
                            files.process_log("env_server")))
        for i in range(N):
            procs.append(_start(topology, f"a{i}", [sys.executable, "-m", "momarl.agent_node", "--run-config", rc,
                                                    "--agent", str(i)], files.process_log(f"agent_{i}")))
        deadline = time.monotonic() + 180
        for p in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
        logs = "\n".join(f.read_text(errors="replace")[-1500:] for f in files.logs.iterdir())
        assert [p.returncode for p in procs] == [0] * (N + 1), logs
    finally:
        _end(procs)
    finalize_run(files.root, 5)
    train(cfg.model_copy(update={"run_name": "inproc"}), eval_episodes=5, log=lambda *a: None)
    assert np.array_equal(np.load(out / "inproc" / "policy.npz")["theta"], np.load(files.policy)["theta"])
