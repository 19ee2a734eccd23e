"""`momarl compose --swarm` on a Docker Swarm of several engines that the test builds and leaves (issue 33): the run
with its processes on different engines, overlay traffic between them, the runs folder on storage every node shares,
the isolation probes across nodes, and a node lost mid-run (a worker running agents; the env server's node).

The swarm: NODES containers of momarl-node:bookworm (docker/build-node-image.sh: Debian's docker.io), each running
its own dockerd with its own data root (a host folder, overlay2) on a bridge network of its own, reached by the
test through a unix socket in a host folder; node 0 is the manager, the others join it at its address on that
network (which exists only there). The momarl image is loaded into every engine (`docker save | docker load`, no
registry); one host folder is bound into every node at the same path and holds the stack file, its config folder
and the runs folder. Node labels (momarl=agents / env) and `--constraint` keep the agents on nodes 0 and 2, the env
server on node 1 (node 3 its standby) and finalize on the manager. A node is lost by killing its container: its
dockerd and every container it runs end at once, the manager marks it down after missed heartbeats and swarm
starts its tasks elsewhere; the processes restore their checkpoints from the shared run directory."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL
from dockerutil import IMAGE, docker_unusable_reason, image_build_env, run_cmd, train_in_image
from test_compose import RES_OPTIONS, _probe_script
from test_swarm import Stack

from momarl.launch.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[1]
NODE_IMAGE = os.environ.get("MOMARL_NODE_IMAGE", "momarl-node:bookworm")
BUILD_TIMEOUT = 1800  # s, per build script
RUN_TIMEOUT = 300  # s, a whole stack run
NODES = 4
LABELS = {0: "agents", 1: "env", 2: "agents", 3: "env"}  # node -> its momarl label (node 0: the manager)
MANAGER, AGENT_WORKER = 0, 2
ENV_NODES = (1, 3)  # the env server runs on one of them (swarm's choice), the other is its standby
# the agents wait this long for a new env server (and every process for its peers at the start): the lost node's
# detection and a new container's start, on 2 loaded cores
LOSS_ARGS = ["--startup-timeout", "150"]
SLOW_DELAY_MS = 190  # under the round deadline (200 ms): every round waits for it, no message is lost
HEARTBEAT = "2s"  # the dispatcher's heartbeat: a node is down after ~3 missed ones
PLACE = ["--constraint", "agents=node.labels.momarl==agents", "--constraint", "env-server=node.labels.momarl==env",
         "--constraint", "finalize=node.role==manager"]  # finalize has no restart policy: not on a node we stop
_REASON = docker_unusable_reason(("docker",))
if _REASON is None and os.geteuid() != 0:
    _REASON = "the node engines' data roots and cgroups need root"

pytestmark = [pytest.mark.docker, pytest.mark.multinode, pytest.mark.timeout(BUILD_TIMEOUT * 2 + 3 * RUN_TIMEOUT)]


def _wait(cond, timeout: float, what: str, interval: float = 0.2):
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(interval)


class Cluster:
    """NODES engines in node containers, joined into one swarm; everything it made carries the name and label
    momarl-node-<uid> and goes in close(), which also checks that nothing of it is left."""

    def __init__(self):
        self.uid = uuid.uuid4().hex[:8]
        self.prefix = f"momarl-node-{self.uid}"
        self.base = Path(tempfile.mkdtemp(prefix=f"{self.prefix}-", dir="/tmp"))  # short: unix socket paths
        self.shared = self.base / "shared"
        self.shared.mkdir()
        self.network = self.prefix
        self.names = [f"{self.prefix}-{k}" for k in range(NODES)]
        self.hostnames = [f"momarl-node-{k}" for k in range(NODES)]
        self.ips: list[str] = []
        self.down: set[int] = set()

    def cli(self, k: int) -> list[str]:
        return ["docker", "-H", f"unix://{self.base}/node-{k}/sock/docker.sock"]

    @property
    def manager(self) -> list[str]:
        return self.cli(MANAGER)

    def live(self) -> tuple[tuple[str, ...], ...]:
        return tuple(tuple(self.cli(k)) for k in range(NODES) if k not in self.down)

    def start(self, image: str) -> None:
        t0 = time.perf_counter()
        # MTU 1500 (an Ethernet): the overlay networks' VXLAN (1450 + 50) fits; the host engine's default may not
        run_cmd(["docker", "network", "create", "--internal", "--label", self.prefix, "-o",
                 "com.docker.network.driver.mtu=1500", self.network])
        for k in range(NODES):
            for sub in ("data", "sock"):
                (self.base / f"node-{k}" / sub).mkdir(parents=True)
        # the image goes into node 0's engine once; the others start with its image store (below)
        self._run_node(MANAGER)
        self._wait_engine(MANAGER)
        t_engine0 = time.perf_counter() - t0
        self._load(image, MANAGER)
        t_load = time.perf_counter() - t0 - t_engine0
        self._copy_images(MANAGER, [k for k in range(NODES) if k != MANAGER])
        t_copy = time.perf_counter() - t0 - t_engine0 - t_load
        for k in range(NODES):
            if k != MANAGER:
                self._run_node(k)
        for k in range(NODES):
            self._wait_engine(k)
            run_cmd([*self.cli(k), "image", "inspect", image])
        self.ips = [run_cmd(["docker", "inspect", "-f", f'{{{{(index .NetworkSettings.Networks "{self.network}")'
                             '.IPAddress}}', n]).stdout.strip() for n in self.names]
        t_engines = time.perf_counter() - t0 - t_load - t_copy
        t1 = time.perf_counter()
        run_cmd([*self.manager, "swarm", "init", "--advertise-addr", self.ips[MANAGER], "--listen-addr",
                 f"{self.ips[MANAGER]}:2377", "--dispatcher-heartbeat", HEARTBEAT])
        token = run_cmd([*self.manager, "swarm", "join-token", "-q", "worker"]).stdout.strip()
        for k in range(NODES):
            if k != MANAGER:
                run_cmd([*self.cli(k), "swarm", "join", "--token", token, "--advertise-addr", self.ips[k],
                         f"{self.ips[MANAGER]}:2377"])
        _wait(lambda: sorted(h for h, st in self.nodes().items() if st == "ready") == sorted(self.hostnames), 60,
              "swarm of every node ready")
        for k, label in LABELS.items():
            run_cmd([*self.manager, "node", "update", "--label-add", f"momarl={label}", self.hostnames[k]])
        print(f"\n{NODES} engines up in {t_engines:.1f} s, {image} loaded into node {MANAGER}'s in {t_load:.1f} s "
              f"and its image store copied to the others in {t_copy:.1f} s, swarm joined in "
              f"{time.perf_counter() - t1:.1f} s")

    def _run_node(self, k: int) -> None:
        d = self.base / f"node-{k}"
        # what a privileged container gets, minus the capabilities this host's engine may lack itself
        # (CAP_SYS_RESOURCE here: --privileged fails with "unable to apply caps"), which dockerd does not need
        run_cmd(["docker", "run", "-d", "--name", self.names[k], "--hostname", self.hostnames[k], "--label",
                 self.prefix, "--init", "--network", self.network, "--cap-add", "ALL", "--cap-drop",
                 "SYS_RESOURCE", "--security-opt", "seccomp=unconfined", "--security-opt", "apparmor=unconfined",
                 "--security-opt", "systempaths=unconfined", "--device-cgroup-rule", "a *:* rwm",
                 "-v", "/sys/fs/cgroup:/sys/fs/cgroup", "-v", f"{d}/data:/var/lib/docker",
                 "-v", f"{d}/sock:/momarl-sock", "-v", f"{self.shared}:{self.shared}", "--tmpfs", "/run",
                 NODE_IMAGE, "dockerd", "--host", "unix:///momarl-sock/docker.sock", "--storage-driver",
                 "overlay2", "--cgroup-parent", f"/{self.names[k]}", "--pidfile", "/run/docker.pid"])

    def _wait_engine(self, k: int) -> None:
        _wait(lambda: run_cmd([*self.cli(k), "info"], check=False).returncode == 0, 60, f"engine {k}")

    def _load(self, image: str, k: int) -> None:
        """`docker save IMAGE | docker load` into engine k."""
        save = subprocess.Popen(["docker", "save", image], stdout=subprocess.PIPE)
        try:
            load = run_cmd([*self.cli(k), "load", "-q"], BUILD_TIMEOUT, stdin=save.stdout)
        finally:
            save.stdout.close()
            save.wait(BUILD_TIMEOUT)
        assert save.returncode == 0, (save.returncode, load.stdout)

    def _copy_images(self, src: int, dsts: list[int]) -> None:
        """Engine src's image store (its metadata `image/` and the layers' `overlay2/`) into the data roots of
        engines that have not started yet, as hard links: a layer's files are never written after the load (a
        container writes to its own upper directory), so the engines can share them, and linking costs no copy of
        the layers' bytes. Loading into every engine instead unpacks and hashes the image once per engine."""
        root = self.base / f"node-{src}" / "data"
        for k in dsts:
            for sub in ("image", "overlay2"):
                run_cmd(["cp", "-a", "-l", str(root / sub), str(self.base / f"node-{k}" / "data")], BUILD_TIMEOUT)

    def nodes(self) -> dict[str, str]:
        """hostname -> status (ready, down, unknown) as the manager sees it."""
        r = run_cmd([*self.manager, "node", "ls", "--format", "{{.Hostname}} {{.Status}}"])
        return {h: st.lower() for h, st in (ln.split() for ln in r.stdout.splitlines() if ln.strip())}

    def node_ids(self) -> dict[str, str]:
        r = run_cmd([*self.manager, "node", "ls", "-q"])
        ids = r.stdout.split()
        out = run_cmd([*self.manager, "node", "inspect", "-f", "{{.ID}} {{.Description.Hostname}}", *ids]).stdout
        return {h: i for i, h in (ln.split() for ln in out.splitlines() if ln.strip())}

    def lose(self, k: int) -> None:
        """The node's engine ends with everything it runs (its container killed: dockerd, containerd, the tasks)."""
        assert k != MANAGER, "the swarm has one manager"
        run_cmd(["docker", "kill", self.names[k]])
        self.down.add(k)

    def close(self) -> None:
        errors = []
        t0 = time.perf_counter()
        for name in self.names:
            run_cmd(["docker", "rm", "-f", "-v", name], check=False)
        t_nodes = time.perf_counter() - t0
        run_cmd(["docker", "network", "rm", self.network], check=False)
        for k in range(NODES):  # the engines' cgroup folders (their containers are gone with the node's)
            for ctrl in Path("/sys/fs/cgroup").iterdir():
                top = ctrl / self.names[k]
                if top.is_dir():
                    for sub in sorted(top.rglob("*"), key=lambda p: -len(p.parts)):
                        if sub.is_dir():
                            sub.rmdir()
                    top.rmdir()
        shutil.rmtree(self.base, ignore_errors=True)
        print(f"\ncluster removed in {time.perf_counter() - t0:.1f} s (the node containers in {t_nodes:.1f} s)")
        left = run_cmd(["docker", "ps", "-aq", "--filter", f"label={self.prefix}"]).stdout.split()
        left += run_cmd(["docker", "network", "ls", "-q", "--filter", f"label={self.prefix}"]).stdout.split()
        if left:
            errors.append(f"left behind: {left}")
        if self.base.exists():
            errors.append(f"{self.base} is still there")
        assert not errors, errors


@pytest.fixture(scope="module")
def cluster():
    if _REASON is not None:
        pytest.skip(_REASON)
    run_cmd(["bash", str(ROOT / "docker" / "build-base-image.sh")], BUILD_TIMEOUT, cwd=ROOT)
    run_cmd(["bash", str(ROOT / "docker" / "build-image.sh")], BUILD_TIMEOUT, cwd=ROOT, env=image_build_env())
    run_cmd(["bash", str(ROOT / "docker" / "build-node-image.sh")], BUILD_TIMEOUT, cwd=ROOT)
    c = Cluster()
    try:
        c.start(IMAGE)
        yield c
    finally:
        c.close()


def _stack(cluster: Cluster, name: str, iterations: int, extra: list[str]) -> Stack:
    folder = cluster.shared / name
    return Stack(folder, {**SMALL, "iterations": iterations}, {"n_agents": 4},
                 ["--image", IMAGE, "--eval-episodes", "5", *PLACE, *extra], docker=tuple(cluster.manager),
                 engines=cluster.live())


def _running_on(st: Stack) -> dict[str, str]:
    """service -> the node (hostname) of its running task."""
    out = {}
    for t in st.tasks():
        if t["CurrentState"].startswith("Running") and t["DesiredState"] == "Running":
            out[t["Name"].split(".")[0].removeprefix(st.name + "_")] = t["Node"]
    return out


def _container(cluster: Cluster, st: Stack, where: dict[str, str], service: str) -> tuple[int, str]:
    """(node, container ID) of the service's running task (where: _running_on)."""
    k = cluster.hostnames.index(where[service])
    ids = run_cmd([*cluster.cli(k), "ps", "-q", "--filter",
                   f"label=com.docker.swarm.service.name={st.name}_{service}"]).stdout.split()
    assert len(ids) == 1, (service, ids)
    return k, ids[0]


def _placement(st: Stack, cluster: Cluster, n: int) -> dict:
    """placement.json, checked against swarm's own account (`docker stack ps`): the same tasks on the same nodes."""
    placement = json.loads((st.run_dir / "placement.json").read_text())
    ids = cluster.node_ids()
    swarm_tasks = {t["ID"]: t for t in st.tasks()}
    assert {t["service"] for t in placement["tasks"]} == {"prepare", "env-server", "finalize"} | {
        f"agent-{i}" for i in range(n)}, placement
    for rec in placement["tasks"]:
        t = swarm_tasks[rec["task"]]
        assert t["Name"].split(".")[0] == f"{st.name}_{rec['service']}" and t["Node"] == rec["node"], (rec, t)
        assert ids[rec["node"]] == rec["node_id"], (rec, ids)
    assert {x["node"] for x in placement["nodes"]} == {r["node"] for r in placement["tasks"]}
    return placement


def _train_theta(st: Stack, tmp_path: Path) -> np.ndarray:
    """theta of in-process `momarl train` of the stack's config, in the image (dockerutil.train_in_image)."""
    toml = tmp_path / "run.toml"  # (train_in_image mounts tmp_path only)
    shutil.copy(st.toml, toml)
    train_in_image(IMAGE, tmp_path, ["--config", str(toml), "--out", str(tmp_path / "inproc"), "--run-name",
                                     st.name, "--eval-episodes", "5"])
    return np.load(tmp_path / "inproc" / st.name / "policy.npz")["theta"]


def _completed(st: Stack, states: dict[str, list[str]], n: int, iterations: int,
               lost: frozenset[str] = frozenset()) -> None:
    """Every service's task ended Complete (states: Stack.wait_finalized's, without the tasks on the lost nodes)."""
    services = ["prepare", "env-server", "finalize"] + [f"agent-{i}" for i in range(n)]
    if lost and "prepare" not in states:  # its one task ran on a lost node, and ended before the loss
        states = {**states, "prepare": st.states()["prepare"]}
    assert sorted(states) == sorted(services), states
    assert all("Complete" in states[s] for s in services), (states, st.logs("finalize"))
    metrics = [json.loads(x) for x in (st.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["t"] for r in metrics] == list(range(1, iterations + 1))
    assert json.loads((st.run_dir / "summary.json").read_text())["iterations"] == iterations
    assert "final J: J1 = " in st.logs("finalize")


def test_run_across_engines_tls_equals_train_and_overlay_isolation(cluster, tmp_path):
    """Ring of 4, lockstep, --tls, on 4 engines: the agents on two nodes, the env server on a third; from agent
    0's container, its neighbours and the env server answer through the overlay networks (VXLAN between engines),
    agent 2 (a non-neighbour, on another engine or the same) neither resolves nor answers at any of its task's
    addresses or its service address; every task Complete, placement.json == swarm's account, theta == `momarl
    train` bit for bit.

    The probe needs the run's tasks alive, however fast the machine: the run starts with a delay on every link
    just under the round deadline (lockstep waits for it, so theta is unchanged), which makes an iteration take
    seconds, and `momarl fault --clear` after the probe lets it end at full speed."""
    n, iterations = 4, 60
    slow = ["--delay", str(SLOW_DELAY_MS)]
    with _stack(cluster, "tls", iterations, ["--tls", *slow]) as st:
        st.deploy()
        st.wait_iterations(1, timeout=180)
        where = _running_on(st)
        agents = {where[f"agent-{i}"] for i in range(n)}
        assert agents == {cluster.hostnames[MANAGER], cluster.hostnames[AGENT_WORKER]}, where
        assert where["env-server"] in {cluster.hostnames[k] for k in ENV_NODES}, where
        # the probe, from agent 0's container on its engine
        def task_ips(service: str) -> list[str]:
            k, cid = _container(cluster, st, where, service)
            return run_cmd([*cluster.cli(k), "inspect", "-f",
                            "{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}", cid]).stdout.split()

        k0, a0 = _container(cluster, st, where, "agent-0")
        ips = {s: task_ips(s) for s in ("agent-1", "agent-3", "env-server", "agent-2")}
        def service_vips(service: str) -> list[str]:
            out = run_cmd([*cluster.manager, "service", "inspect", "-f",
                           "{{range .Endpoint.VirtualIPs}}{{.Addr}} {{end}}", f"{st.name}_{service}"]).stdout.split()
            return [v.split("/")[0] for v in out]

        all_vips = {s: service_vips(s) for s in ips}
        vips = all_vips["agent-2"]
        assert len(ips["agent-2"]) == 3 and len(vips) == 3, (ips, vips)  # two edges and its env link
        targets = [["agent-1", 7447], ["agent-3", 7447], ["env-server", 7447], ["agent-2", 7447]]
        targets += [[ip, 7447] for s in ips for ip in ips[s] + all_vips[s]]
        r = run_cmd([*cluster.cli(k0), "exec", "-e", RES_OPTIONS, a0, "python", "-c", _probe_script(targets)])
        seen = json.loads(r.stdout.strip().splitlines()[-1])
        # Swarm's service addresses (VIPs) are IPVS rules in the containers' namespaces: a kernel without IPVS (no
        # /proc/net/ip_vs; dockerd logs "Could not get ipvs family information from the kernel") forwards nothing to
        # them. A name resolves to its service's VIP and to its task's address (the network alias each task gets),
        # and the processes' links reach the task address.
        ipvs = Path("/proc/net/ip_vs").exists()
        vip_answers = {}
        for host in ("agent-1", "agent-3", "env-server"):
            assert seen[host]["resolve"], (host, seen)
            # its task's address on the network it shares with agent 0 answers (across engines for some)
            assert any(seen[ip]["connect"] for ip in ips[host]), (host, ips[host], seen)
            shared_vip = [v for v in all_vips[host] if v in seen[host]["ips"]]
            assert len(shared_vip) == 1 and set(seen[host]["ips"]) - set(shared_vip) <= set(ips[host]), (host, seen)
            vip_answers[host] = seen[shared_vip[0]]["connect"]
        if not ipvs:
            assert not any(vip_answers.values()), f"a VIP answered without IPVS in the kernel: {vip_answers}"
        assert not seen["agent-2"]["resolve"], seen
        for ip in ips["agent-2"] + vips:
            assert not seen[ip]["connect"], (ip, seen)
        crossing = {where[h] for h in ("agent-1", "agent-3", "env-server")} - {where["agent-0"]}
        assert crossing, f"no probe crossed engines: {where}"
        assert st.run_dir.joinpath("env_metrics.jsonl").read_bytes().count(b"\n") < iterations, \
            "the run ended before the probe; raise iterations"
        assert cli_main(["fault", str(st.run_dir), "--clear"]) == 0
        states = st.wait_finalized()
        _completed(st, states, n, iterations)
        placement = _placement(st, cluster, n)
        assert placement["restarts"] == {}, placement
        assert sorted(k.stem for k in (st.run_dir / "tls").glob("*.key")) == ["agent-0", "agent-1", "agent-2",
                                                                              "agent-3", "env"]
    assert np.array_equal(np.load(st.run_dir / "policy.npz")["theta"], _train_theta(st, tmp_path))
    print(f"\nplacement: {where}; IPVS in the kernel: {ipvs}; a TCP connect to the neighbours' service addresses "
          f"(VIPs): {vip_answers}")


def _lose_node_mid_run(cluster: Cluster, st: Stack, k: int, at: int) -> tuple[dict, int, float]:
    """(Deploy unless deployed,) wait for iteration `at`, lose node k; -> (where the processes ran before, t at the
    loss, s until the manager marked it down)."""
    if not st.deployed:
        st.deploy()
    st.wait_iterations(at, timeout=180)
    before = _running_on(st)
    t_loss = st.run_dir.joinpath("env_metrics.jsonl").read_bytes().count(b"\n")
    t0 = time.monotonic()
    cluster.lose(k)
    st.engines = [list(e) for e in cluster.live()]  # (the exit check asks the engines that are left)
    _wait(lambda: cluster.nodes()[cluster.hostnames[k]] == "down", 60, f"node {k} marked down", 0.5)
    return before, t_loss, time.monotonic() - t0


def _reports(st: Stack, i: int) -> list[dict]:
    path = st.run_dir / "agents" / f"agent_{i}.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _took_part_again(recs: list[dict]) -> bool:
    """A restarted agent's report: iterations it sat out ("skipped"), then one it took part in."""
    sat_out = [r["t"] for r in recs if r.get("skipped")]
    return bool(sat_out) and any(not r.get("skipped") and r["t"] > max(sat_out) for r in recs)


def test_a_worker_running_agents_lost_mid_run(cluster, tmp_path):
    """The worker that runs agents is lost at t >= 3 of 80: swarm starts those agents' tasks on the other agents'
    node, each restores its checkpoint from the shared run directory, sits out the iterations it missed and takes
    part again; the run completes (every iteration reported once by every agent).

    The run does not wait for a dead agent, and a new task on a loaded engine takes tens of seconds to start, so at
    the run starts with a delay on every link just under the round deadline (`--delay`): agents 0 and 1 stay on the
    manager (pinned there), are neighbours, and so wait for each other's delayed messages every round, which slows
    each iteration to seconds until the moved agents have taken part again; then `momarl fault --clear` and the run
    ends at full speed. Checked from the run
    directory: each moved agent's summary names the checkpoint it restored and the iteration it rejoined at (after
    the loss); its report sits out exactly the iterations before that and takes part in every one from it on; the
    env server had every agent's actions in each iteration from the last rejoin on (missing_actions 0) and missed
    some between the loss and the rejoin; placement.json (== `docker stack ps`) has each moved agent's second task
    on the manager."""
    n, iterations = 4, 80
    lost = cluster.hostnames[AGENT_WORKER]
    pin = ["--constraint", "agent-0=node.role==manager", "--constraint", "agent-1=node.role==manager"]
    # slow from the start: the run must not race ahead while the node is being marked down
    slow = ["--delay", str(SLOW_DELAY_MS)]
    with _stack(cluster, "worker", iterations, LOSS_ARGS + pin + slow) as st:
        before, t_loss, t_down = _lose_node_mid_run(cluster, st, AGENT_WORKER, 3)
        t0 = time.monotonic()
        moved = sorted(int(s.removeprefix("agent-")) for s, node in before.items()
                       if node == lost and s.startswith("agent-"))
        assert moved and before["env-server"] != lost, before
        assert {0, 1}.isdisjoint(moved), before
        _wait(lambda: all(_took_part_again(_reports(st, i)) for i in moved), RUN_TIMEOUT,
              f"agents {moved} taking part again", 1.0)
        t_rejoin, t_back = st.run_dir.joinpath("env_metrics.jsonl").read_bytes().count(b"\n"), time.monotonic() - t0
        assert t_rejoin < iterations, f"the run ended at t={t_rejoin} before the moved agents were back"
        assert cli_main(["fault", str(st.run_dir), "--clear"]) == 0
        states = st.wait_finalized(ignore_nodes=frozenset({lost}))
        _completed(st, states, n, iterations, lost=frozenset({lost}))
        placement = _placement(st, cluster, n)
        assert placement["restarts"] == {f"agent-{i}": 1 for i in moved}, (placement, moved)
        rejoined = {}
        for i in moved:
            s = f"agent-{i}"
            runs = [t["node"] for t in placement["tasks"] if t["service"] == s]
            assert runs == [lost, cluster.hostnames[MANAGER]], (s, runs)
            summary = json.loads((st.run_dir / "agents" / f"agent_{i}.summary.json").read_text())
            c, r = summary["restored_from"], summary["rejoined_at"]
            assert c is not None and r is not None and 1 <= c < r <= iterations and r > t_loss, (s, summary, t_loss)
            assert f"restarted: restored the checkpoint of iteration {c}" in st.logs(s, 400), (s, st.logs(s, 50))
            recs = _reports(st, i)
            assert [x["t"] for x in recs] == list(range(1, iterations + 1)), s
            sat_out = [x["t"] for x in recs if x.get("skipped")]
            assert sat_out == summary["skipped"] == list(range(sat_out[0], r)) and sat_out[0] > c, (s, sat_out, c)
            assert all(not x.get("skipped") for x in recs if x["t"] >= r), s
            rejoined[s] = (c, r)
        env = [json.loads(x) for x in (st.run_dir / "env_metrics.jsonl").read_text().splitlines()]
        last_rejoin = max(r for _, r in rejoined.values())
        assert all(x["missing_actions"] == 0 for x in env if x["t"] >= last_rejoin), env[last_rejoin - 1:]
        assert any(x["missing_actions"] > 0 for x in env if t_loss < x["t"] < last_rejoin), env[t_loss:last_rejoin]
        assert t_loss < iterations - 15, "the run was nearly over at the loss; raise iterations"
    print(f"\nnode {lost} lost at t={t_loss} of {iterations} (marked down after {t_down:.1f} s); the moved agents "
          f"(restored checkpoint, rejoined at): {rejoined}, all back {t_back:.1f} s after the loss, at t={t_rejoin}")


def test_the_env_servers_node_lost_mid_run_theta_equals_train(cluster, tmp_path):
    """The node that runs the env server (and no agent) is lost at t >= 5 of 40: swarm starts the env server on
    the standby node, which restores its checkpoint from the shared run directory; every agent redoes the
    interrupted iteration, and theta == `momarl train` bit for bit (lockstep)."""
    n, iterations = 4, 40
    with _stack(cluster, "env", iterations, LOSS_ARGS) as st:
        st.deploy()
        st.wait_iterations(1, timeout=180)
        lost = _running_on(st)["env-server"]
        k = cluster.hostnames.index(lost)
        standby = cluster.hostnames[next(j for j in ENV_NODES if j != k)]
        before, t_loss, t_down = _lose_node_mid_run(cluster, st, k, 5)
        assert before["env-server"] == lost and all(v != lost for s, v in before.items() if s != "env-server")
        states = st.wait_finalized(ignore_nodes=frozenset({lost}))
        _completed(st, states, n, iterations, lost=frozenset({lost}))
        placement = _placement(st, cluster, n)
        assert placement["restarts"] == {"env-server": 1}, placement
        runs = [t["node"] for t in placement["tasks"] if t["service"] == "env-server"]
        assert runs == [lost, standby], runs
        assert "restart 1: restored the checkpoint before iteration" in st.logs("env-server", 400)
        assert t_loss < iterations - 15, "the run was nearly over at the loss; raise iterations"
    assert np.array_equal(np.load(st.run_dir / "policy.npz")["theta"], _train_theta(st, tmp_path))
    print(f"\nnode {lost} lost at t={t_loss} of {iterations} (marked down after {t_down:.1f} s)")

