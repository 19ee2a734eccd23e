"""`momarl compose --swarm`: the Docker Swarm stack file, its service entrypoints run by sh, and the run as a stack
on a single-node swarm that the test creates (and leaves) itself (issue 12, item 3b)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL
from dockerutil import IMAGE, docker_unusable_reason, image_build_env, recording_bin, run_cmd, train_in_image

from momarl.agent_node.runtime.config import build_graph_from_config, load_config
from momarl.launch.cli import main as cli_main
from momarl.launch.compose import CONTAINER_CONFIG, CONTAINER_RUNS, TASK_ENV, ComposeOptions, build_compose
from momarl.launch.launch import write_placement

ROOT = Path(__file__).resolve().parents[1]
# keys `docker stack deploy` ignores or refuses (compose-file v3 reference, "Not supported for docker stack deploy",
# and depends_on/restart: "ignored when deploying a stack in swarm mode")
IGNORED_BY_SWARM = {"build", "cgroup_parent", "container_name", "devices", "tmpfs", "external_links", "links",
                    "network_mode", "restart", "security_opt", "userns_mode", "depends_on"}


# ----------------------------------------------------------------------------- the stack file (no Docker)
@pytest.mark.parametrize("graph,n", [("ring", 10), ("grid", 9)])
def test_stack_file_is_the_graph_on_overlay_networks_without_ignored_keys(graph, n):
    cfg = load_config(None, {"env": {"n_agents": n, "graph": graph}})
    compose, *_, res, _ = build_compose(ComposeOptions(run=cfg, swarm=True))
    g = build_graph_from_config(cfg.env)
    assert compose["version"] == "3.8" and res.swarm and Path(ComposeOptions(run=cfg, swarm=True).output).name == \
        "docker-stack.yml"
    svc = compose["services"]
    for name, s in svc.items():
        assert not set(s) & IGNORED_BY_SWARM, (name, set(s) & IGNORED_BY_SWARM)
    assert all(v == {"driver": "overlay", "internal": True} for v in compose["networks"].values())
    # the same per-link layout as the compose file, plus the one-shot services' own network
    plain, *_ = build_compose(ComposeOptions(run=cfg))
    assert set(compose["networks"]) == set(plain["networks"]) | {"oneshot"}
    assert res.network_mode == "per-link" and res.networks == len(g.edges) + n
    nets = {k: set(s["networks"]) for k, s in svc.items()}
    for i in range(n):
        for j in range(n):
            if i != j:
                assert bool(nets[f"agent-{i}"] & nets[f"agent-{j}"]) == (j in g.neighbours(i)), (i, j)
        assert nets[f"agent-{i}"] & nets["env-server"] == {f"env-{i}"}
        assert "oneshot" not in nets[f"agent-{i}"]
    assert nets["prepare"] == nets["finalize"] == {"oneshot"}
    procs = ["env-server"] + [f"agent-{i}" for i in range(n)]
    for name in procs:
        assert svc[name]["deploy"]["restart_policy"] == {"condition": "on-failure", "delay": "1s", "max_attempts": 3}
        assert svc[name]["environment"] == TASK_ENV
    for name in ("prepare", "finalize"):
        assert svc[name]["deploy"]["restart_policy"] == {"condition": "none"}


def test_swarm_flags(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli_main(["compose", "--swarm", "--agents", "4", "--restart", "on-failure:5"]) == 0
    out = capsys.readouterr().out
    assert "wrote docker-stack.yml (7 services, 8 per-link networks + 1 for prepare and finalize)" in out
    assert "docker stack deploy --resolve-image never -c docker-stack.yml momarl" in out
    text = (tmp_path / "docker-stack.yml").read_text()
    body = "\n".join(ln for ln in text.splitlines() if not ln.startswith("#"))
    assert "max_attempts: 5" in body and "depends_on" not in body and "network_mode" not in body
    assert (tmp_path / "runs").is_dir()  # swarm does not create a missing bind-mount source
    assert not (tmp_path / "docker-compose.yml").exists()
    cfg = load_config(None, {"env": {"n_agents": 4}})
    policy = build_compose(ComposeOptions(run=cfg, swarm=True, restart="no"))[0]["services"]["agent-1"]["deploy"]
    assert policy == {"restart_policy": {"condition": "none"}}
    policy = build_compose(ComposeOptions(run=cfg, swarm=True, restart="on-failure"))[0]["services"]["agent-1"]
    assert policy["deploy"]["restart_policy"] == {"condition": "on-failure", "delay": "1s"}
    # swarm's own address pool: per-link far beyond the 30 bridge networks
    big = load_config(None, {"env": {"n_agents": 40}})
    assert build_compose(ComposeOptions(run=big, swarm=True))[3].network_mode == "per-link"
    assert build_compose(ComposeOptions(run=big, swarm=True, max_networks=30))[3].network_mode == "shared"
    for argv, msg in [(["--restart", "always"], "--swarm takes --restart no or on-failure[:N]"),
                      (["--restart", "unless-stopped"], "would start a process again after the run ended"),
                      (["--network-mode", "per-link", "--max-networks", "3"], "swarm's default address pool allows")]:
        assert cli_main(["compose", "--swarm", "--output", str(tmp_path / "x.yml"), *argv]) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, argv
    assert not (tmp_path / "x.yml").exists()


def test_constraint_flag_places_groups_of_services(tmp_path, capsys):
    cfg = load_config(None, {"env": {"n_agents": 3}})
    opts = ComposeOptions(run=cfg, swarm=True, constraints=[("agents", "node.labels.momarl != env"),
                                                            ("env-server", "node.labels.momarl==env"),
                                                            ("all", "node.role==worker"), ("agent-2", "node.id!=x")])
    svc = build_compose(opts)[0]["services"]
    place = {k: s.get("deploy", {}).get("placement", {}).get("constraints") for k, s in svc.items()}
    assert place == {"prepare": ["node.role==worker"], "finalize": ["node.role==worker"],
                     "env-server": ["node.labels.momarl==env", "node.role==worker"],
                     "agent-0": ["node.labels.momarl != env", "node.role==worker"],
                     "agent-1": ["node.labels.momarl != env", "node.role==worker"],
                     "agent-2": ["node.labels.momarl != env", "node.role==worker", "node.id!=x"]}
    assert all(s["deploy"]["restart_policy"] for k, s in svc.items())  # (placement beside the restart policy)
    out = tmp_path / "s.yml"
    assert cli_main(["compose", "--swarm", "--agents", "3", "--output", str(out), "--constraint",
                     "processes=node.labels.momarl==run"]) == 0
    assert out.read_text().count("node.labels.momarl==run") == 4
    for argv, msg in [(["--swarm", "--constraint", "agents"], "--constraint takes GROUP=EXPR"),
                      (["--swarm", "--constraint", "agent-7=node.role==worker"], "no such service or group"),
                      (["--swarm", "--constraint", "agents=node.role"], "is ATTRIBUTE==VALUE or ATTRIBUTE!=VALUE"),
                      (["--constraint", "agents=node.role==worker"], "it needs --swarm")]:
        bad = tmp_path / "bad.yml"
        assert cli_main(["compose", "--agents", "3", "--output", str(bad), *argv]) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and "Traceback" not in err, (argv, err)
        assert not bad.exists()


# ----------------------------------------------------------------------------- the entrypoints, by sh (no Docker)
def _local(script: str, tmp_path: Path) -> str:
    return (script.replace("$$", "$").replace(CONTAINER_RUNS, str(tmp_path / "runs"))
            .replace(CONTAINER_CONFIG, str(tmp_path / "compose")))


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"no {what} within {timeout} s"
        time.sleep(0.05)


@pytest.mark.skipif(os.geteuid() != 0, reason="the prepare script chowns the run directory (it runs as root)")
@pytest.mark.timeout(120)
def test_swarm_entrypoints_wait_for_prepare_claim_and_refuse_another_deployment(tmp_path):
    """The stack file's scripts run by sh with the paths moved under tmp_path (`momarl` a stub that records its
    arguments): a process started before prepare waits for it; a task restarted with the same service ID starts
    again; a process of another deployment (another service ID) on that run directory starts nothing and says why;
    finalize waits until every process has left its results."""
    n = 3
    cfg = load_config(None, {"env": {"n_agents": n}, "run_name": "s1"})
    svc = build_compose(ComposeOptions(run=cfg, swarm=True))[0]["services"]
    assert cli_main(["compose", "--swarm", "--agents", str(n), "--run-name", "s1", "--output",
                     str(tmp_path / "docker-stack.yml")]) == 0
    env = recording_bin(tmp_path)
    started = tmp_path / "started"

    tasks = iter(range(1000))

    def service(name: str, service_id: str) -> subprocess.Popen:
        entry = svc[name]["entrypoint"]
        task = {"MOMARL_TASK_ID": f"t{next(tasks)}", "MOMARL_NODE": "node-a", "MOMARL_NODE_ID": "nid-a"}
        return subprocess.Popen([*entry[:2], *(_local(x, tmp_path) for x in entry[2:]), *svc[name]["command"]],
                                env={**env, **task, "MOMARL_SERVICE_ID": service_id}, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)

    def prepare() -> subprocess.CompletedProcess:
        return subprocess.run(["sh", "-c", _local(svc["prepare"]["command"][0], tmp_path)], capture_output=True,
                              text=True, timeout=60, env=env)

    procs: list[subprocess.Popen] = []
    try:
        agent = service("agent-1", "svcA1")
        fin = service("finalize", "svcF")
        procs += [agent, fin]
        time.sleep(0.5)  # (not a readiness wait: shows that they wait for prepare, which has not run)
        assert agent.poll() is None and fin.poll() is None and not started.exists()
        r = prepare()
        assert r.returncode == 0 and "ready" in r.stdout, r.stderr
        run = tmp_path / "runs" / "s1"
        assert agent.wait(timeout=30) == 0
        assert started.read_text().splitlines() == [f"agent --run-config {CONTAINER_RUNS}/s1/run_config.json "
                                                    "--agent 1"]
        assert (run / ".services" / "agent-1").read_text().strip() == "svcA1"
        # it waited as root and claimed and ran as the run's owner (the runs folder is root's: the image's user)
        assert set((tmp_path / "owners").read_text().splitlines()) == {"--reuid=1000 --regid=1000"}
        # (finalize's task recorded itself once prepared: its record comes before the restarted task's)
        _wait(lambda: (run / ".services" / "tasks" / "t1.json").exists(), 30, "record of finalize's task")
        # swarm restarts the task: same service, same ID -> starts again (and restores its checkpoint)
        again = service("agent-1", "svcA1")
        procs.append(again)
        assert again.wait(timeout=30) == 0 and len(started.read_text().splitlines()) == 2
        # each task that started left its record (service, task, node): finalize's placement.json
        recs = [json.loads(p.read_text()) for p in sorted((run / ".services" / "tasks").glob("*.json"))]
        assert [(r["service"], r["task"], r["node"], r["node_id"], r["service_id"]) for r in recs] == [
            ("agent-1", "t0", "node-a", "nid-a", "svcA1"), ("finalize", "t1", "node-a", "nid-a", "svcF"),
            ("agent-1", "t2", "node-a", "nid-a", "svcA1")], recs
        placement = write_placement(run)
        assert sorted(t["task"] for t in placement["tasks"]) == ["t0", "t1", "t2"]
        assert placement["tasks"][-1]["task"] == "t2" and placement["restarts"] == {"agent-1": 1}
        assert placement["nodes"] == [{"node": "node-a", "node_id": "nid-a", "services": ["agent-1", "finalize"]}]
        assert json.loads((run / "placement.json").read_text()) == placement
        # another deployment on this run directory (its prepare not yet run, so no refusal file yet)
        other = service("agent-1", "svcOTHER")
        procs.append(other)
        assert other.wait(timeout=30) == 0
        err = other.stderr.read()
        assert "not started: the run directory" in err and "holds a run of another deployment (agent-1 was service " \
            "svcA1, this is svcOTHER)" in err, err
        assert len(started.read_text().splitlines()) == 2
        # finalize waits for the results of every process, then runs
        assert fin.poll() is None
        (run / "agents").mkdir(exist_ok=True)
        (run / "env_server.summary.json").write_text("{}")
        for i in range(n):
            (run / "agents" / f"agent_{i}.summary.json").write_text("{}")
            if i < n - 1:
                (run / "agents" / f"theta_{i}.npy").write_bytes(b"")
        time.sleep(1.5)  # (not a readiness wait: finalize polls every second and must still be waiting)
        assert fin.poll() is None, "finalize ran before agent 2's theta was there"
        (run / "agents" / f"theta_{n - 1}.npy").write_bytes(b"")
        assert fin.wait(timeout=30) == 0
        assert started.read_text().splitlines()[-1].startswith(f"finalize {CONTAINER_RUNS}/s1 --eval-episodes 500")
        # its first progress line: how many were done when it started waiting depends on how soon after prepare
        # it looked (3 of 4 once, on a loaded machine), but never all of them
        waited = fin.stdout.read()
        line = r"^finalize: waiting for the run to finish \([0-3] of 4 processes done\)$"
        assert re.search(line, waited, re.M), waited
        # a second deployment's prepare refuses (the directory holds a run); its processes then say why
        r = prepare()
        assert r.returncode == 0 and "already holds a run (this deployment at " in r.stderr
        late = service("agent-2", "svcNEW")
        procs.append(late)
        assert late.wait(timeout=30) == 0 and "not started: the run directory ./runs/s1 already holds" in \
            late.stderr.read()
        f2 = service("finalize", "svcNEWF")
        procs.append(f2)
        assert f2.wait(timeout=30) == 2
        assert len(started.read_text().splitlines()) == 3
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
            for f in (p.stdout, p.stderr):
                f.close()


# ============================================================================= on a single-node Docker Swarm
BUILD_TIMEOUT = 1800  # s, per build script
RUN_TIMEOUT = 240  # s, a whole stack run
_REASON = docker_unusable_reason(("docker",))
TERMINAL = {"Complete", "Failed", "Rejected", "Shutdown", "Orphaned", "Remove"}  # swarm task states




def _networks() -> set[str]:
    return set(run_cmd(["docker", "network", "ls", "--format", "{{.Name}}"]).stdout.split())


def _swarm_state() -> tuple[str, bool]:
    r = run_cmd(["docker", "info", "-f", "{{.Swarm.LocalNodeState}} {{.Swarm.ControlAvailable}}"])
    state, manager = r.stdout.split()
    return state, manager == "true"


@pytest.fixture(scope="module")
def swarm():
    """A single-node swarm: the engine's own if it is a manager already, else one made with `docker swarm init
    --advertise-addr 127.0.0.1` and left (`docker swarm leave --force`) afterwards, with the networks it created
    (ingress; docker_gwbridge stays behind after a leave, so it is removed if it was not there before)."""
    if _REASON is not None:
        pytest.skip(_REASON)
    state, manager = _swarm_state()
    before = _networks()
    created = False
    if state == "active" and not manager:
        pytest.skip("this engine is a swarm worker: stacks are deployed on a manager")
    if state != "active":
        if state != "inactive":
            pytest.skip(f"swarm state {state!r} (neither inactive nor active)")
        r = run_cmd(["docker", "swarm", "init", "--advertise-addr", "127.0.0.1"], check=False)
        if r.returncode != 0:
            pytest.skip(f"docker swarm init failed: {r.stderr.strip()[-300:]}")
        created = True
    try:
        yield created
    finally:
        if created:
            run_cmd(["docker", "swarm", "leave", "--force"], check=False)
            deadline = time.monotonic() + 60
            while _swarm_state()[0] != "inactive" and time.monotonic() < deadline:
                time.sleep(0.2)
            if "docker_gwbridge" not in before:
                run_cmd(["docker", "network", "rm", "docker_gwbridge"], check=False)
            assert _swarm_state()[0] == "inactive"
            # (other networks may come and go meanwhile: other tests on the same engine)
            left = {name for name in _networks() - before if name in ("ingress", "docker_gwbridge")}
            swarm_scoped = run_cmd(["docker", "network", "ls", "-q", "--filter", "scope=swarm"]).stdout.split()
            assert not left and not swarm_scoped, f"networks left behind: {left} {swarm_scoped}"


@pytest.fixture(scope="module")
def image(swarm) -> str:
    """python:3.11-slim (debootstrap, offline) and momarl:latest (host wheelhouse), both cached; no registry: the
    stack uses the local image (--resolve-image never)."""
    run_cmd(["bash", str(ROOT / "docker" / "build-base-image.sh")], BUILD_TIMEOUT, cwd=ROOT)
    run_cmd(["bash", str(ROOT / "docker" / "build-image.sh")], BUILD_TIMEOUT, cwd=ROOT,
         env=image_build_env())
    return IMAGE


class Stack:
    """A generated stack file in its own folder, deployed under a unique stack name; always removed on exit, and
    checked to leave no service, container or network behind."""

    def __init__(self, folder: Path, params: dict, env: dict, compose_args: list[str],
                 docker: tuple[str, ...] = ("docker",), engines: tuple[tuple[str, ...], ...] | None = None):
        """docker: the CLI of a manager (test_multinode: `docker -H <node's socket>`); engines: the CLIs of every
        engine whose containers the exit check looks at (default: the manager's)."""
        self.docker = list(docker)
        self.engines = [list(e) for e in engines] if engines is not None else [self.docker]
        self.folder = Path(folder)
        self.folder.mkdir(parents=True)
        self.name = f"momarlswarm{uuid.uuid4().hex[:8]}"
        self.toml = self.folder / "run.toml"
        lines = ["[env]"] + [f"{k} = {json.dumps(v)}" for k, v in env.items()]
        lines += ["[params]"] + [f"{k} = {json.dumps(v)}" for k, v in params.items()]
        self.toml.write_text("\n".join(lines) + "\n")
        self.file = self.folder / "docker-stack.yml"
        assert cli_main(["compose", "--swarm", "--config", str(self.toml), "--output", str(self.file),
                         "--round-schedule", "lockstep", "--run-name", self.name, *compose_args]) == 0
        self.run_dir = self.folder / "runs" / self.name
        self.deployed = False

    def deploy(self) -> None:
        # from another folder: the stack file's relative bind mounts are resolved against its own folder
        self.deployed = True
        run_cmd([*self.docker, "stack", "deploy", "--resolve-image", "never", "-c", str(self.file), self.name],
                cwd=self.folder.parent)

    def tasks(self) -> list[dict]:
        r = run_cmd([*self.docker, "stack", "ps", self.name, "--no-trunc", "--format", "{{json .}}"], check=False)
        return [json.loads(x) for x in r.stdout.splitlines() if x.strip()]

    def states(self, ignore_nodes: frozenset[str] = frozenset()) -> dict[str, list[str]]:
        """service -> the current states of its tasks (newest first), e.g. ["Complete 2 seconds ago", ...]; tasks
        on ignore_nodes (hostnames: nodes that are down, whose last reported state stays "Running") left out."""
        out: dict[str, list[str]] = {}
        for t in self.tasks():
            if t["Node"] in ignore_nodes:
                continue
            svc = t["Name"].split(".")[0].removeprefix(self.name + "_")
            err = t["Error"].strip('"')
            out.setdefault(svc, []).append(t["CurrentState"].split()[0] + (f" {err}" if err else ""))
        return out

    def logs(self, service: str, tail: int = 30) -> str:
        r = run_cmd([*self.docker, "service", "logs", "--raw", "--tail", str(tail), f"{self.name}_{service}"],
                    check=False)
        return r.stdout + r.stderr

    def container(self, service: str) -> str:
        ids = run_cmd(["docker", "ps", "-q", "--filter", f"label=com.docker.swarm.service.name={self.name}_{service}"]
                   ).stdout.split()
        assert len(ids) == 1, (service, ids)
        return ids[0]

    def wait_iterations(self, k: int, timeout: float = 120) -> None:
        path = self.run_dir / "env_metrics.jsonl"
        deadline = time.monotonic() + timeout
        while not (path.exists() and path.read_bytes().count(b"\n") >= k):
            assert time.monotonic() < deadline, f"no {k} iterations within {timeout} s: {self.states()}"
            time.sleep(0.2)

    def wait_finalized(self, timeout: float = RUN_TIMEOUT, ignore_nodes: frozenset[str] = frozenset()
                       ) -> dict[str, list[str]]:
        """Until finalize's task has ended and every task of the stack has (a process may still be leaving when
        finalize has assembled its results); -> states (see states for ignore_nodes)."""
        deadline = time.monotonic() + timeout
        while True:
            states = self.states(ignore_nodes)
            if "finalize" in states and all(st.split(" ")[0] in TERMINAL for v in states.values() for st in v):
                return states
            if time.monotonic() > deadline:
                raise AssertionError(f"the stack did not finish within {timeout} s: {states}\n"
                                     f"{self.logs('env-server')}\n{self.logs('finalize')}")
            time.sleep(1)

    def _left(self) -> dict[str, list[str]]:
        label = f"label=com.docker.stack.namespace={self.name}"
        left = {what: run_cmd(cmd + ["--filter", label]).stdout.split() for what, cmd in
                [("services", [*self.docker, "service", "ls", "-q"]), ("networks", [*self.docker, "network", "ls",
                                                                                     "-q"])]}
        left["containers"] = [c for e in self.engines for c in run_cmd([*e, "ps", "-aq", "--filter", label]
                                                                       ).stdout.split()]
        return left

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *exc) -> None:
        if not self.deployed:
            return
        run_cmd([*self.docker, "stack", "rm", self.name], check=False)
        deadline = time.monotonic() + 120  # stack rm returns before the containers and networks are gone
        while any(self._left().values()) and time.monotonic() < deadline:
            time.sleep(0.5)
        left = self._left()
        assert not any(left.values()), f"left behind by stack {self.name}: {left}"


def _train_theta(stack: Stack, tmp_path: Path) -> np.ndarray:
    """theta of in-process `momarl train` of the stack's config, run in the image (dockerutil.train_in_image)."""
    train_in_image(IMAGE, tmp_path, ["--config", str(stack.toml), "--out", str(tmp_path / "inproc"), "--run-name",
                                     stack.name, "--eval-episodes", "5"])
    return np.load(tmp_path / "inproc" / stack.name / "policy.npz")["theta"]


def _assert_completed(stack: Stack, states: dict[str, list[str]], n: int, iterations: int) -> None:
    services = ["prepare", "env-server", "finalize"] + [f"agent-{i}" for i in range(n)]
    assert sorted(states) == sorted(services), states
    assert all(states[s][0] == "Complete" for s in services), (states, stack.logs("finalize"))
    metrics = [json.loads(x) for x in (stack.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["t"] for r in metrics] == list(range(1, iterations + 1))
    summary = json.loads((stack.run_dir / "summary.json").read_text())
    assert summary["iterations"] == iterations and summary["runtime"] == "zenoh"
    assert "final J: J1 = " in stack.logs("finalize")


@pytest.mark.docker
@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
def test_stack_deploy_on_a_single_node_swarm_equals_train(image, tmp_path):
    """`docker stack deploy` of `momarl compose --swarm --tls` (ring of 4, 8 overlay networks; mutual TLS, whose
    certificates name the services, through swarm's service addresses): every service's task ends Complete,
    finalize assembles the run, and theta == in-process `momarl train`, bit for bit. (The kill test below runs
    with the default usrpwd.)"""
    n, iterations = 4, 3
    with Stack(tmp_path / "s", {**SMALL, "iterations": iterations}, {"n_agents": n},
               ["--eval-episodes", "5", "--tls"]) as st:
        t0 = time.perf_counter()
        st.deploy()
        states = st.wait_finalized()
        wall = time.perf_counter() - t0
        _assert_completed(st, states, n, iterations)
        assert " WARNING " not in st.logs("env-server", 200)
        assert (st.run_dir / "policy.npz").stat().st_uid == 1000
        assert sorted(k.stem for k in (st.run_dir / "tls").glob("*.key")) == ["agent-0", "agent-1", "agent-2",
                                                                              "agent-3", "env"]
        assert json.loads((st.run_dir / "run_config.json").read_text())["network"]["agents"][1] == "tls/agent-1:7447"
    assert np.array_equal(np.load(st.run_dir / "policy.npz")["theta"], _train_theta(st, tmp_path))
    print(f"\nstack deploy, N={n}, T={iterations}: finalized {wall:.1f} s after deploy")


@pytest.mark.docker
@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
def test_swarm_restarts_a_killed_env_server_and_theta_equals_train(image, tmp_path):
    """`docker kill` the env server's container at t >= 8 of 50: its restart policy (on-failure) starts a new
    task, which restores the env server's checkpoint; every agent redoes the interrupted iteration, and theta ==
    `momarl train`, bit for bit."""
    n, iterations = 4, 50
    with Stack(tmp_path / "s", {**SMALL, "iterations": iterations}, {"n_agents": n}, ["--eval-episodes", "5"]) as st:
        st.deploy()
        st.wait_iterations(8)
        run_cmd(["docker", "kill", st.container("env-server")])
        t_kill = (st.run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        states = st.wait_finalized()
        env_tasks = states.pop("env-server")
        assert sorted(env_tasks) == ["Complete", "Failed task: non-zero exit (137)"], env_tasks
        states["env-server"] = ["Complete"]
        _assert_completed(st, states, n, iterations)
        env_log = st.logs("env-server", 400)
        assert "restart 1: restored the checkpoint before iteration" in env_log, env_log[-3000:]
        assert t_kill < iterations - 20, "the run was nearly over at the kill; raise iterations"
    assert np.array_equal(np.load(st.run_dir / "policy.npz")["theta"], _train_theta(st, tmp_path))
    print(f"\nenv server killed at t={t_kill} of {iterations}; restarted by swarm")
