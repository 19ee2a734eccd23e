"""`momarl compose`: the generated compose file, and the distributed run as containers on a real Docker Engine."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL, wait_for
from dockerutil import (
    CMD_TIMEOUT,
    IMAGE,
    docker_unusable_reason,
    image_build_env,
    recording_bin,
    run_cmd,
    train_in_image,
)

from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.netmodels import Deadlines, NetworkConfig
from momarl.agent_node.runtime.sessions import agent_session_config, env_session_config
from momarl.launch.cli import main as cli_main
from momarl.launch.compose import ComposeOptions, build_compose
from momarl.launch.engine import IterationRecord
from momarl.launch.launch import LaunchOptions, finalize_run, launch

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
    launch(LaunchOptions(run=cfg, eval_episodes=10, deadlines=Deadlines(round_schedule="lockstep")),
           log=lambda *a: None)
    run, copy = tmp_path / "L", tmp_path / "copy"
    # a normal finish: progress lines from the env server, no WARNING from any process (a peer that declared done
    # and then left is the normal end: tests/test_run_output.py)
    logs = {p.name: p.read_text() for p in (run / "logs").glob("*.log")}
    assert len(logs) == 4 and not [ln for text in logs.values() for ln in text.splitlines() if " WARNING " in ln]
    assert "env-server INFO iteration 2/2: J estimate (horizon 3) " in logs["env_server.log"]
    launched_logs = _tensorboard_and_csv(run)  # launch's run directory: TensorBoard events + progress.csv
    assert [s for s, _ in launched_logs["charts/J1"]] == [1, 2]
    assert {"charts/J2", "charts/J3", "charts/grad_norm", "charts/lambda_disagreement"} <= set(launched_logs)
    assert "|env.n_agents|3|" in launched_logs["hyperparameters"][0][1]
    shutil.copytree(run, copy)
    for name in ("metrics.jsonl", "net_metrics.jsonl", "summary.json", "policy.npz", "config.json", "progress.csv"):
        (copy / name).unlink()
    for events in copy.glob("events.out.tfevents.*"):
        events.unlink()
    assert cli_main(["finalize", str(copy), "--eval-episodes", "10", "--host-path", "./runs/L"]) == 0
    out = capsys.readouterr().out
    assert "final J: J1 = " in out
    assert f"run directory ./runs/L (on the host, relative to the folder of the compose file; {copy} in the" in out
    for name in ("metrics.jsonl", "net_metrics.jsonl", "config.json", "progress.csv"):
        assert (copy / name).read_text() == (run / name).read_text(), name
    # compose's finalize writes the same scalars; its hyper-parameter text is run_config.json's (no config.json yet)
    finalized_logs = _tensorboard_and_csv(copy)
    assert "|env.n_agents|3|" in finalized_logs.pop("hyperparameters")[0][1]
    assert finalized_logs == {k: v for k, v in launched_logs.items() if k != "hyperparameters"}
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


def _tensorboard_and_csv(run_dir: Path) -> dict[str, list[tuple[int, object]]]:
    """tag -> [(step, value)] over the event files of run_dir (text tags: their string), read back record by record;
    progress.csv must be there too."""
    from tensorboardX.proto import event_pb2

    assert (run_dir / "progress.csv").exists() and (run_dir / "metrics.jsonl").exists()
    files = sorted(run_dir.glob("events.out.tfevents.*"))
    assert files, f"no TensorBoard event file in {run_dir}"
    out: dict[str, list] = {}
    for path in files:
        data, pos = path.read_bytes(), 0
        while pos + 12 <= len(data):
            n = int.from_bytes(data[pos:pos + 8], "little")
            ev = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
            pos += 16 + n
            for v in ev.summary.value:
                if v.tag.startswith("hyperparameters"):
                    out.setdefault("hyperparameters", []).append((ev.step, v.tensor.string_val[0].decode()))
                elif v.HasField("simple_value"):
                    out.setdefault(v.tag, []).append((ev.step, v.simple_value))
        assert pos == len(data)
    return out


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
    from momarl.agent_node.runtime.config import build_graph_from_config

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
    assert net.agents[3] == "tcp/agent-3:7447" and net.agent_listen(3) == "tcp/0.0.0.0:7447"
    assert net.auth_on and net.auth.passwords == {}  # secure by default; the prepare service generates them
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
    # usrpwd on, the passwords generated at `up` by the prepare service: the written file holds no secret
    assert rc["network"]["auth"] == {"enabled": True, "passwords": {}}
    assert "python -m momarl.agent_node.provision" in text
    assert (tmp_path / "big" / "run_config.json").stat().st_mode & 0o777 == 0o644
    cfg = load_config(None, {"env": {"n_agents": 16}})
    compose, *_ = build_compose(ComposeOptions(run=cfg))
    assert all(v == {"momarl"} for k, v in _services_networks(compose).items() if k not in ("prepare", "finalize"))
    assert cli_main(["compose", "--agents", "16", "--network-mode", "per-link", "--output", str(out)]) == 2
    assert "needs 32 networks" in capsys.readouterr().err
    assert cli_main(["compose", "--agents", "4", "--network-mode", "shared", "--no-auth", "--output", str(out)]) == 0
    assert "nothing restricts links to graph neighbours" in capsys.readouterr().err
    # an engine with bigger address pools: say so
    assert build_compose(ComposeOptions(run=cfg, max_networks=32))[3].network_mode == "per-link"
    assert build_compose(ComposeOptions(run=load_config(None, {"env": {"n_agents": 15}})))[3].networks == 30


def test_compose_usage_errors(tmp_path, capsys):
    out = str(tmp_path / "x.yml")
    crash = tmp_path / "crash.toml"
    crash.write_text("[[crashes]]\nagent = 1\nat_iteration = 3\n")
    for argv, msg in [(["--algorithm", "centralized"], "distributed only"),
                      (["--fault-schedule", str(crash)], "faults.crashes (scheduled SIGKILL + restart) needs"),
                      (["--run-name", "a b"], "--run-name must match"), (["--restart", "sometimes"], "--restart"),
                      (["--neighbour-timeout", "0"], "--neighbour-round-timeout must be > 0"),
                      (["--out", "a", "--runs-dir", "b"], "--out and --runs-dir")]:
        assert cli_main(["compose", "--output", out, *argv]) == 2, argv
        assert msg in capsys.readouterr().err, argv
    assert not Path(out).exists()


def _local(script: str, tmp_path: Path) -> str:
    """A service's shell script with the container paths moved under tmp_path (compose's $$ back to $)."""
    from momarl.launch.compose import CONTAINER_CONFIG, CONTAINER_RUNS

    return (script.replace("$$", "$").replace(CONTAINER_RUNS, str(tmp_path / "runs"))
            .replace(CONTAINER_CONFIG, str(tmp_path / "compose")))


@pytest.mark.skipif(os.geteuid() != 0, reason="the prepare script chowns the run directory (it runs as root)")
def test_prepare_and_guards_refuse_a_second_up_and_say_why(tmp_path):
    """The generated prepare script and service entrypoints, run by sh outside Docker (paths moved under tmp_path,
    `momarl` a stub that records its arguments): a first `up` prepares the run directory and starts the processes;
    a second one, with a run in the directory, starts nothing, and every service prints the reason (prepare and the
    processes exit 0, finalize 2: docker-compose v1 shows the output of `up` only when every dependency succeeded).
    The runs folder keeps its owner; one the engine created (root's) gets the config folder's; the run directory
    and every process belong to the runs folder's owner."""
    cfg = load_config(None, {"env": {"n_agents": 3}, "run_name": "r1"})
    compose, *_ = build_compose(ComposeOptions(run=cfg))
    svc = compose["services"]
    env = recording_bin(tmp_path)
    # the config folder as a checkout by uid 4321; the runs folder as the engine makes it for a bind mount (root's)
    assert cli_main(["compose", "--agents", "3", "--run-name", "r1", "--output", str(tmp_path / "dc.yml")]) == 0
    os.chown(tmp_path / "compose", 4321, 4321)
    (tmp_path / "runs").mkdir()

    def sh(argv: list[str]) -> subprocess.CompletedProcess:
        return subprocess.run(argv, capture_output=True, text=True, timeout=60, env=env)

    def prepare() -> subprocess.CompletedProcess:
        return sh(["sh", "-c", _local(svc["prepare"]["command"][0], tmp_path)])

    def service(name: str) -> subprocess.CompletedProcess:
        entry = svc[name]["entrypoint"]
        return sh([*entry[:2], *(_local(x, tmp_path) for x in entry[2:]), *svc[name]["command"]])

    run = tmp_path / "runs" / "r1"
    r = prepare()
    assert r.returncode == 0 and f"prepare: {tmp_path}/runs/r1 ready" in r.stdout, r.stderr
    assert (tmp_path / "runs").stat().st_uid == 4321
    assert {(p.stat().st_uid, p.stat().st_gid) for p in [run, *run.rglob("*")]} == {(4321, 4321)}
    assert [service(s).returncode for s in ("env-server", "agent-1", "finalize")] == [0, 0, 0]
    assert (tmp_path / "owners").read_text().splitlines() == ["--reuid=4321 --regid=4321"] * 3
    started = (tmp_path / "started").read_text().splitlines()
    assert [ln.split()[0] for ln in started] == ["env-server", "agent", "finalize"]
    assert started[2].endswith("--host-path ./runs/r1")
    # a second up: the directory holds a run now
    (tmp_path / "started").unlink()
    r = prepare()
    assert r.returncode == 0 and "prepare: the run directory ./runs/r1 already holds a run" in r.stderr
    assert "started nothing): move it away, or generate the compose file with another --run-name" in r.stderr
    a, f = service("agent-1"), service("finalize")
    assert a.returncode == 0 and a.stdout.startswith("not started: the run directory ./runs/r1 already holds a run")
    assert f.returncode == 2 and f.stderr.startswith("not finalized: the run directory ./runs/r1 already holds")
    assert not (tmp_path / "started").exists()
    assert (run / "up_refused.txt").stat().st_uid == 4321
    # a runs folder of the user's keeps its owner, and the run is the user's
    shutil.rmtree(run)
    os.chown(tmp_path / "runs", 1234, 1234)
    assert prepare().returncode == 0 and (tmp_path / "runs").stat().st_uid == 1234
    assert (run / "run_config.json").stat().st_uid == 1234
    # a runs folder of root's: the run is the image's user's (no process runs as root)
    shutil.rmtree(run)
    os.chown(tmp_path / "runs", 0, 0)
    os.chown(tmp_path / "compose", 0, 0)
    (tmp_path / "owners").unlink()
    assert prepare().returncode == 0 and (run / "run_config.json").stat().st_uid == 1000
    assert service("agent-1").returncode == 0
    assert (tmp_path / "owners").read_text().splitlines() == ["--reuid=1000 --regid=1000"]
    assert not (run / "up_refused.txt").exists()


def test_fault_changes_a_compose_run(tmp_path):
    """`momarl fault` on a compose (or swarm) run directory, which holds run_config.json and no config.json."""
    assert cli_main(["compose", "--agents", "3", "--run-name", "r1", "--output", str(tmp_path / "dc.yml")]) == 0
    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    shutil.copy(tmp_path / "compose" / "run_config.json", run / "run_config.json")
    assert cli_main(["fault", str(run), "--delay", "5", "--at", "2"]) == 0
    ov = json.loads((run / "faults_override.json").read_text())
    assert ov["version"] == 1 and ov["from_iteration"] == 2 and ov["faults"]["links"]["delay_ms"] == 5.0
    assert cli_main(["fault", str(tmp_path / "runs"), "--clear"]) == 2


def test_edges_file_travels_with_the_run_config(tmp_path):
    edges = tmp_path / "e.txt"
    edges.write_text("0 1\n1 2\n")
    assert cli_main(["compose", "--agents", "3", "--graph", "edges", "--edges-file", str(edges),
                     "--output", str(tmp_path / "c.yml")]) == 0
    rc = json.loads((tmp_path / "compose" / "run_config.json").read_text())
    assert rc["env"]["edges_file"] == "/home/momarl/runs/compose-N3-edges-k1-T300-s0/edges.txt"
    assert (tmp_path / "compose" / "edges.txt").read_text() == "0 1\n1 2\n"
    assert "edges.txt" in (tmp_path / "c.yml").read_text()


# ============================================================================= on the real Docker Engine
BASE_SCRIPT = ROOT / "docker" / "build-base-image.sh"
IMAGE_SCRIPT = ROOT / "docker" / "build-image.sh"
ZENOH_TOOLS = ROOT / "tests" / "zenoh_tools.py"  # the intruder, mounted into a container of the image
BUILD_TIMEOUT = 1800  # s, per build script (cold: ~3 min here)
RUN_TIMEOUT = 300  # s, a whole `docker-compose up`


_REASON = docker_unusable_reason(("docker", "docker-compose"))


def on_docker(f):
    """Marked docker; skipped, with the reason, only when there is no usable engine."""
    return pytest.mark.docker(pytest.mark.skipif(_REASON is not None, reason=_REASON or "")(f))




@pytest.fixture(scope="module")
def image() -> str:
    """python:3.11-slim (debootstrap, offline) and momarl:latest (host wheelhouse), both cached."""
    run_cmd(["bash", str(BASE_SCRIPT)], BUILD_TIMEOUT, cwd=ROOT)
    run_cmd(["bash", str(IMAGE_SCRIPT)], BUILD_TIMEOUT, cwd=ROOT, env=image_build_env())
    return IMAGE


class ComposeProject:
    """A generated compose file in its own folder under a unique project name; always taken down on exit
    (containers, networks, and the throwaway containers the test started)."""

    def __init__(self, folder: Path, compose_args: list[str], params: dict | None = None, env: dict | None = None,
                 default_schedule: bool = False):
        """default_schedule: the generator's own round schedule (else lockstep unless compose_args name one)."""
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.project = f"momarltest{uuid.uuid4().hex[:10]}"
        toml = self.folder / "run.toml"
        lines = ["[env]"] + [f"{k} = {json.dumps(v)}" for k, v in (env or {}).items()]
        lines += ["[params]"] + [f"{k} = {json.dumps(v)}" for k, v in (params or {}).items()]
        toml.write_text("\n".join(lines) + "\n")
        self.toml = toml
        self.file = self.folder / "docker-compose.yml"
        if "--round-schedule" not in compose_args and not default_schedule:  # == train also under faults
            compose_args = [*compose_args, "--round-schedule", "lockstep"]
        if "--image" not in compose_args:  # the image this checkout's tests built (MOMARL_TEST_IMAGE)
            compose_args = [*compose_args, "--image", IMAGE]
        assert cli_main(["compose", "--config", str(toml), "--output", str(self.file), *compose_args]) == 0
        self.compose = (self.folder / "compose" / "run_config.json")
        rc = json.loads(self.compose.read_text())
        self.run_dir = self.folder / "runs" / rc["run_name"]
        self.throwaway: list[str] = []
        self.up_proc: subprocess.Popen | None = None

    def dc(self, *args: str, timeout: float = CMD_TIMEOUT, check: bool = True) -> subprocess.CompletedProcess:
        return run_cmd(["docker-compose", "-p", self.project, "-f", str(self.file), *args], timeout, check,
                    cwd=self.folder)

    def up(self, timeout: float = RUN_TIMEOUT) -> subprocess.CompletedProcess:
        """`docker-compose up`, attached, until every service has exited."""
        return self.dc("up", "--no-color", timeout=timeout, check=False)

    def start_up(self) -> None:
        """`docker-compose up` in the background (see wait_up)."""
        self._up_log = open(self.folder / "up.log", "wb")
        cmd = ["docker-compose", "-p", self.project, "-f", str(self.file), "up", "--no-color"]
        self.up_proc = subprocess.Popen(cmd, cwd=self.folder, stdin=subprocess.DEVNULL, stdout=self._up_log,
                                        stderr=subprocess.STDOUT, start_new_session=True)

    def wait_up(self, timeout: float = RUN_TIMEOUT) -> int:
        try:
            return self.up_proc.wait(timeout=timeout)
        finally:
            self._up_log.close()

    def up_output(self) -> str:
        return (self.folder / "up.log").read_text(errors="replace")

    def _ids(self, service: str | None = None) -> list[str]:
        """The project's service containers (not `run` one-offs), by compose's labels: the docker CLI is much
        faster than docker-compose ps."""
        cmd = ["docker", "ps", "-aq", "--no-trunc", "--filter", f"label=com.docker.compose.project={self.project}",
               "--filter", "label=com.docker.compose.oneoff=False"]
        if service:
            cmd += ["--filter", f"label=com.docker.compose.service={service}"]
        return run_cmd(cmd).stdout.split()

    def container(self, service: str) -> str:
        ids = self._ids(service)
        assert len(ids) == 1, f"containers of {service}: {ids}"
        return ids[0]

    def exit_codes(self) -> dict[str, int | str]:
        """service -> exit code, or its state while it has not exited."""
        ids = self._ids()
        if not ids:
            return {}
        fmt = '{{index .Config.Labels "com.docker.compose.service"}} {{.State.Status}} {{.State.ExitCode}}'
        out = {}
        for line in run_cmd(["docker", "inspect", "-f", fmt, *ids]).stdout.splitlines():
            svc, status, code = line.split()
            out[svc] = int(code) if status == "exited" else status
        return out

    def wait_iterations(self, k: int, timeout: float = 120.0) -> None:
        path = self.run_dir / "env_metrics.jsonl"
        deadline = time.monotonic() + timeout
        while not (path.exists() and path.read_bytes().count(b"\n") >= k):
            if self.up_proc is not None and self.up_proc.poll() is not None:
                raise AssertionError(f"docker-compose up ended early:\n{self.up_output()[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {k} iterations within {timeout} s:\n{self.logs()}")
            time.sleep(0.1)

    def network(self, name: str) -> str:
        return f"{self.project}_{name}"

    def logs(self) -> str:
        return self.dc("logs", "--no-color", "--tail", "30", check=False).stdout[-6000:]

    def docker_run(self, network: str, script: str, timeout: float = 60) -> dict:
        """A throwaway container of the image on one of the project's networks runs python -c script."""
        name = f"{self.project}-probe-{uuid.uuid4().hex[:6]}"
        self.throwaway.append(name)
        r = run_cmd(["docker", "run", "--rm", "--name", name, "--network", network, "-e", RES_OPTIONS,
                  "--entrypoint", "python", IMAGE, "-c", script], timeout)
        return json.loads(r.stdout.strip().splitlines()[-1])

    def __enter__(self) -> ComposeProject:
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self.up_proc is not None and self.up_proc.poll() is None:
                os.killpg(self.up_proc.pid, signal.SIGKILL)
                self.up_proc.wait(timeout=10)
            for name in self.throwaway:
                run_cmd(["docker", "rm", "-f", name], check=False)
        finally:
            self.dc("down", "-v", "--remove-orphans", "-t", "2", timeout=180, check=False)
        left = run_cmd(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={self.project}"]).stdout
        nets = run_cmd(["docker", "network", "ls", "-q", "--filter", f"name={self.project}"]).stdout
        assert not left.strip() and not nets.strip(), f"left behind: containers {left.split()}, networks {nets.split()}"


def _inproc_theta(p: ComposeProject, tmp_path: Path, *args: str) -> np.ndarray:
    """theta of in-process `momarl train` of the project's config (and ARGS), run in the image (train_in_image)."""
    train_in_image(IMAGE, tmp_path, ["--config", str(p.toml), "--out", str(tmp_path / "inproc"), "--run-name",
                                     p.project, "--eval-episodes", "5", *args])
    return np.load(tmp_path / "inproc" / p.project / "policy.npz")["theta"]


def _check_run_dir(p: ComposeProject, n: int, iterations: int) -> dict:
    d = p.run_dir
    theta = np.load(d / "policy.npz")["theta"]
    assert theta.shape == (n, 18, 4)
    lines = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
    assert [r["t"] for r in lines] == list(range(1, iterations + 1))
    assert set(lines[0]) == set(IterationRecord.__dataclass_fields__)
    summary = json.loads((d / "summary.json").read_text())
    assert summary["iterations"] == iterations and len(summary["final_J"]) == 3 and summary["runtime"] == "zenoh"
    return summary


# A probe run inside a container: resolve each host, connect to each (host, port), all at once, each step bounded
# (Docker's DNS forwards an unknown name and, on an internal network, gets no answer: a timeout is "no address").
PROBE = """
import json, socket, sys, threading

out = {}

def probe(host, port):
    try:
        ips = sorted({a[4][0] for a in socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_STREAM)})
    except OSError as e:
        out[host] = {"resolve": False, "error": type(e).__name__}
        return
    try:
        socket.create_connection((ips[0], port), timeout=3).close()
        out[host] = {"resolve": True, "ips": ips, "connect": True}
    except OSError as e:
        out[host] = {"resolve": True, "ips": ips, "connect": False, "error": type(e).__name__}

threads = [threading.Thread(target=probe, args=tuple(t), daemon=True) for t in json.loads(sys.argv[1])]
for t in threads:
    t.start()
for t in threads:
    t.join(8)
for host, _ in json.loads(sys.argv[1]):
    out.setdefault(host, {"resolve": False, "error": "no answer within 8 s"})
print(json.dumps(out), flush=True)
"""


# glibc's resolver: one try, 1 s (Docker's DNS forwards an unknown name and gets no answer on an internal network)
RES_OPTIONS = "RES_OPTIONS=timeout:1 attempts:1"


def _probe_script(targets: list[tuple[str, int]]) -> str:
    return f"import sys; sys.argv[1:] = [{json.dumps(json.dumps(targets))}]\n" + PROBE


def _ips(cid: str) -> list[str]:
    r = run_cmd(["docker", "inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}", cid])
    return r.stdout.split()


@pytest.mark.parametrize("n", [10])
@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_compose_up_equals_train(image, tmp_path, n):
    """The default layout (N = 10 ring, 20 networks, the default round schedule) with a small budget, fault-free:
    `docker-compose up` runs to completion, every service exits 0, the run directory holds the assembled results,
    no message was missing, and theta == in-process `momarl train` bit for bit."""
    iterations = 3
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "20"], {**SMALL, "iterations": iterations},
                        {"n_agents": n}, default_schedule=True) as p:
        assert json.loads(p.compose.read_text())["network"]["deadlines"]["round_schedule"] == "adaptive"
        # the compose folder as a checkout by uid 4321 (neither root nor the image's user)
        os.chown(p.folder / "compose", 4321, 4321)
        t0 = time.perf_counter()
        r = p.up()
        wall = time.perf_counter() - t0
        assert r.returncode == 0, f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}\nservice logs:\n{p.logs()}"
        codes = p.exit_codes()
        assert codes == {s: 0 for s in ["prepare", "env-server", "finalize"] + [f"agent-{i}" for i in range(n)]}
        summary = _check_run_dir(p, n, iterations)
        assert summary["network"]["round_deadline_misses"] == 0 and summary["network"]["rejected_by_reason"] == {}
        assert summary["network"]["missing_by_reason"] == {"drop": 0, "late": 0, "gone": 0}
        metrics = [json.loads(x) for x in (p.run_dir / "metrics.jsonl").read_text().splitlines()]
        assert [m["values_missing"] for m in metrics] == [0] * iterations
        assert "final J: J1 = " in r.stdout
        assert f"run directory ./runs/{p.run_dir.name} (on the host, relative to the folder of the compose" in r.stdout
        assert "env-server INFO iteration 3/3: J estimate (horizon 4) " in r.stdout and " WARNING " not in r.stdout
        # ./runs, which the engine created for the bind mount, has the owner of the compose folder, and every file
        # of the run (the processes' and finalize's) is that owner's; the run config is private
        assert p.run_dir.parent.stat().st_uid == 4321
        owners = {(q.stat().st_uid, q.stat().st_gid) for q in [p.run_dir, *p.run_dir.rglob("*")]}
        assert owners == {(4321, 4321)}, owners
        assert (p.run_dir / "run_config.json").stat().st_mode & 0o777 == 0o600
        # a second `up` refuses to mix runs in one run directory, and its own output says why
        before = (p.run_dir / "metrics.jsonl").read_bytes()
        again = p.up()
        codes = p.exit_codes()
        assert codes.pop("finalize") == 2 and set(codes.values()) == {0}, codes
        refusal = f"the run directory ./runs/{p.run_dir.name} already holds a run"
        assert f"prepare: {refusal}" in again.stdout and "not finalized: " + refusal in again.stdout
        assert sum(f"not started: {refusal}" in ln for ln in again.stdout.splitlines()) == n + 1
        assert (p.run_dir / "metrics.jsonl").read_bytes() == before
    theta = np.load(p.run_dir / "policy.npz")["theta"]
    assert np.array_equal(theta, _inproc_theta(p, tmp_path))
    print(f"\ncompose up, N={n}, T={iterations}: {wall:.1f} s")


@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_compose_tls_up_equals_train(image, tmp_path):
    """`momarl compose --tls`: the prepare service generates the passwords, the run CA and one certificate per
    service (SAN = the service name) in the run directory; the run over tls/ links equals `momarl train`."""
    from momarl.agent_node.runtime.tls import describe

    n, iterations = 4, 2
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5", "--tls"], {**SMALL, "iterations": iterations},
                        {"n_agents": n}) as p:
        written = json.loads(p.compose.read_text())["network"]
        assert written["auth"]["passwords"] == {} and written["agents"][2] == "tls/agent-2:7447"
        r = p.up()
        assert r.returncode == 0, f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}\nservice logs:\n{p.logs()}"
        assert set(p.exit_codes().values()) == {0}
        _check_run_dir(p, n, iterations)
        net = json.loads((p.run_dir / "run_config.json").read_text())["network"]
        assert len(net["auth"]["passwords"]) == n + 1
        tls = p.run_dir / "tls"
        assert describe(tls, "agent-2")["san"] == ["agent-2"] and describe(tls, "env")["san"] == ["env-server"]
        keys = sorted(tls.glob("*.key"))
        assert [k.name for k in keys] == [f"agent-{i}.key" for i in range(n)] + ["env.key"]
        for key in keys:
            st = key.stat()
            assert st.st_uid == 1000 and st.st_mode & 0o777 == 0o600
        assert np.array_equal(np.load(p.run_dir / "policy.npz")["theta"], _inproc_theta(p, tmp_path))


@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_non_neighbour_cannot_reach_an_agent(image, tmp_path):
    """Ring of 4: agent 0's neighbours are 1 and 3. From agent 0's container, agent 2 neither resolves nor answers
    at any of its addresses, while 1, 3 and the env server do; a throwaway container on the edge network of
    agents 0 and 1 reaches exactly those two."""
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5"], {**SMALL, "iterations": 100_000},
                        {"n_agents": 4}) as p:
        p.start_up()
        p.wait_iterations(1)
        a2_ips = _ips(p.container("agent-2"))
        env_ips = _ips(p.container("env-server"))
        assert len(a2_ips) == 3 and len(env_ips) == 4  # two edges + env link; four env links
        targets = [["agent-1", 7447], ["agent-3", 7447], ["env-server", 7447], ["agent-2", 7447]]
        targets += [[ip, 7447] for ip in a2_ips]
        r = run_cmd(["docker", "exec", "-e", RES_OPTIONS, p.container("agent-0"), "python", "-c",
                  _probe_script(targets)])
        seen = json.loads(r.stdout.strip().splitlines()[-1])
        for host in ("agent-1", "agent-3", "env-server"):
            assert seen[host]["connect"], (host, seen)
        assert not seen["agent-2"]["resolve"], seen
        for ip in a2_ips:
            assert not seen[ip]["connect"], (ip, seen)
        # a container that is not a process of the run, attached to the edge network of agents 0 and 1
        targets = [["agent-0", 7447], ["agent-1", 7447], ["agent-2", 7447], ["agent-3", 7447], ["env-server", 7447]]
        targets += [[ip, 7447] for ip in a2_ips + env_ips]
        seen = p.docker_run(p.network("edge-0-1"), _probe_script(targets))
        assert seen["agent-0"]["connect"] and seen["agent-1"]["connect"], seen
        for host in ["agent-2", "agent-3", "env-server"]:
            assert not seen[host]["resolve"], (host, seen)
        for ip in a2_ips + env_ips:
            assert not seen[ip]["connect"], (ip, seen)


@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_shared_network_auth_refuses_a_non_neighbour(image, tmp_path):
    """Above the network limit (forced here with --max-networks 0): one shared network, where every container
    reaches every other, and Zenoh usrpwd refuses a link from agent 2's credentials to agent 0 (not a neighbour)
    but accepts agent 1's."""
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5", "--max-networks", "0"],
                        {**SMALL, "iterations": 100_000}, {"n_agents": 4}) as p:
        text = p.file.read_text()
        assert "# WARNING:" in text and 'networks: ["momarl"]' in text
        p.start_up()
        p.wait_iterations(1)
        rc = p.run_dir / "run_config.json"  # the passwords the prepare service generated
        pw = json.loads(rc.read_text())["network"]["auth"]["passwords"]
        seen = {}
        for user in ("agent-1", "agent-2"):  # agent-0 is alive for both: a long run, ended by `down`
            name = f"{p.project}-intruder-{user}"
            p.throwaway.append(name)
            cmd = ["docker", "run", "--rm", "--name", name, "--network", p.network("momarl"), "-v",
                   f"{rc}:/tmp/rc.json:ro", "-v", f"{ZENOH_TOOLS}:/tmp/zenoh_tools.py:ro", "--user", "0",
                   "--entrypoint", "python", IMAGE, "/tmp/zenoh_tools.py", "intruder", "--run-config", "/tmp/rc.json",
                   "--connect", "tcp/agent-0:7447", "--user", user, "--password", pw[user],
                   "--duration", "0.5", "--link-wait", "3"]
            seen[user] = json.loads(run_cmd(cmd, 90).stdout.strip().splitlines()[-1])
        assert seen["agent-2"]["peers"] == 0, seen
        assert seen["agent-1"]["peers"] == 1, seen
        # every container reaches every other on the shared network: the refusal above is Zenoh's
        seen = json.loads(run_cmd(["docker", "exec", "-e", RES_OPTIONS, p.container("agent-0"), "python", "-c",
                                _probe_script([["agent-2", 7447]])]).stdout.strip().splitlines()[-1])
        assert seen["agent-2"]["connect"], seen


def _agent_reports(run_dir: Path, i: int) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "agents" / f"agent_{i}.jsonl").read_text().splitlines() if x.strip()]


@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_network_disconnect_and_connect_mid_run(image, tmp_path):
    """`docker network disconnect` agent 1 from its edge network with agent 2 for 6 s (less than Zenoh's 10 s
    lease, so the session survives) and connect it again: meanwhile their rounds end at the 1 s neighbour
    deadline with stale values; afterwards the link carries messages again and the run completes."""
    iterations = 100  # the cut lasts 6 s of wall time whatever the speed, a few iterations: 100 leave a margin
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5", "--neighbour-timeout", "1"],
                        {**SMALL, "iterations": iterations}, {"n_agents": 4}) as p:
        p.start_up()
        p.wait_iterations(5)
        a1, net = p.container("agent-1"), p.network("edge-1-2")
        run_cmd(["docker", "network", "disconnect", net, a1])
        t_cut = (p.run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        time.sleep(6)  # the fault's duration (not a wait for a state): several 1 s deadlines, under the 10 s lease
        # compose gave the container its service name as an alias on each network; connect puts it back
        run_cmd(["docker", "network", "connect", "--alias", "agent-1", net, a1])
        t_back = (p.run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        assert t_back < iterations - 20, "the run was nearly over before the link came back; raise iterations"
        assert p.wait_up() == 0, p.up_output()[-3000:]
        assert all(c == 0 for c in p.exit_codes().values()), p.exit_codes()
        summary = _check_run_dir(p, 4, iterations)
    assert summary["network"]["round_deadline_misses"] > 0
    for i in (1, 2):
        reps = _agent_reports(p.run_dir, i)
        missed = [r["t"] for r in reps if r["missing_messages"]]
        assert missed and min(missed) >= t_cut - 1, (i, missed[:10], t_cut)
        assert not [r for r in reps[-10:] if r["missing_messages"]], f"agent {i}: link not back ({missed[-5:]})"
    # (agents 0 and 3 may miss some too: while 1 and 2 wait out their deadlines, their messages to 0 and 3 are late)
    print(f"\ndisconnected at t={t_cut}, connected at t={t_back}; agent 1 missed messages in "
          f"{len([r for r in _agent_reports(p.run_dir, 1) if r['missing_messages']])} iterations")


@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_docker_kill_and_start_an_agent_mid_run(image, tmp_path):
    """`docker kill` agent 2's container (SIGKILL) and `docker start` it again: the process restores its checkpoint,
    sits out the iterations it missed and takes part again; the run completes and finalize assembles it.

    The processes are brought up with `up -d` and finalize run afterwards with `run --no-deps`: compose v1's
    service_completed_successfully gate would see the killed container's exit code 137 and fail the `up`."""
    iterations = 160  # short ones; the restarted agent needs seconds, i.e. tens of iterations, to rejoin
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5", "--env-step-timeout", "5", "--startup-timeout", "30"],
                        {**SMALL, "consensus_rounds": 20, "k_lambda": 5, "iterations": iterations},
                        {"n_agents": 4}) as p:
        procs = ["env-server"] + [f"agent-{i}" for i in range(4)]
        p.dc("up", "-d", "--no-color", *procs, timeout=RUN_TIMEOUT)
        p.wait_iterations(5)
        victim = p.container("agent-2")
        run_cmd(["docker", "kill", victim])
        t_kill = (p.run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        wait_for(lambda: run_cmd(["docker", "inspect", "-f", "{{.State.Running}}", victim]).stdout.strip() == "false",
                 30, "the killed container to stop")  # `docker start` of a container still running does nothing
        run_cmd(["docker", "start", victim])
        deadline = time.monotonic() + RUN_TIMEOUT
        while any(v == "running" for k, v in p.exit_codes().items() if k in procs):
            assert time.monotonic() < deadline, p.logs()
            time.sleep(0.5)
        codes = p.exit_codes()
        victim_log = run_cmd(["docker", "logs", "--tail", "8", victim], check=False)
        assert all(codes[s] == 0 for s in procs + ["prepare"]), (codes, victim_log.stdout + victim_log.stderr)
        assert t_kill < iterations - 50, "the run was nearly over at the kill; raise iterations"
        fin = p.dc("run", "--rm", "--no-deps", "finalize", timeout=RUN_TIMEOUT)
        assert "final J: J1 = " in fin.stdout
        _check_run_dir(p, 4, iterations)
        restarts = run_cmd(["docker", "inspect", "-f", "{{.RestartCount}} {{.State.StartedAt}}", victim]).stdout
    s2 = json.loads((p.run_dir / "agents" / "agent_2.summary.json").read_text())
    # (the checkpoint is written behind the iterations, on a thread of its own: it may be a few iterations old)
    assert 0 <= s2["restored_from"] <= t_kill < s2["rejoined_at"] <= iterations, s2
    reports = _agent_reports(p.run_dir, 2)  # whole lines only, every iteration exactly once
    assert sorted(r["t"] for r in reports) == list(range(1, iterations + 1))
    assert {r["t"] for r in reports if r.get("skipped")} == set(range(s2["restored_from"] + 1, s2["rejoined_at"]))
    net = [json.loads(x) for x in (p.run_dir / "net_metrics.jsonl").read_text().splitlines()]
    assert any(2 in r["agents_absent"] for r in net) and net[-1]["agents_absent"] == []
    print(f"\nkilled at t={t_kill}; restored the checkpoint of t={s2['restored_from']}, took part again from "
          f"t={s2['rejoined_at']} ({restarts.strip()})")


@pytest.mark.skipif(os.geteuid() != 0, reason="SIGKILLs a container's process from the host (needs root)")
@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_restart_on_failure_restarts_a_crashed_env_server_and_theta_equals_train(image, tmp_path):
    """`--restart on-failure:3`: SIGKILL the env server's process (from the host, a crash: Docker does not restart
    a container stopped with `docker kill`, which it counts as a manual stop) at t >= 8 of 50; Docker restarts the
    container, the env server restores its checkpoint, every agent redoes the interrupted iteration, and the run
    ends with theta == in-process `momarl train`, bit for bit. Processes with `up -d`, finalize with `run --no-deps`
    as in the kill test (v1's completion gate would see the exit code 137)."""
    iterations = 50
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5", "--restart", "on-failure:3"],
                        {**SMALL, "iterations": iterations}, {"n_agents": 4}) as p:
        assert p.file.read_text().count('restart: "on-failure:3"') == 5
        procs = ["env-server"] + [f"agent-{i}" for i in range(4)]
        p.dc("up", "-d", "--no-color", *procs, timeout=RUN_TIMEOUT)
        p.wait_iterations(8)
        env = p.container("env-server")
        pid = int(run_cmd(["docker", "inspect", "-f", "{{.State.Pid}}", env]).stdout)
        os.kill(pid, signal.SIGKILL)
        t_kill = (p.run_dir / "env_metrics.jsonl").read_bytes().count(b"\n")
        deadline = time.monotonic() + RUN_TIMEOUT
        while any(v == "running" or v == "restarting" for k, v in p.exit_codes().items() if k in procs) \
                or run_cmd(["docker", "inspect", "-f", "{{.RestartCount}}", env]).stdout.strip() == "0":
            assert time.monotonic() < deadline, p.logs()
            time.sleep(0.5)
        codes = p.exit_codes()
        assert all(codes[s] == 0 for s in procs + ["prepare"]), (codes, p.logs())
        assert run_cmd(["docker", "inspect", "-f", "{{.RestartCount}}", env]).stdout.strip() == "1"
        env_log = run_cmd(["docker", "logs", env], check=False)
        assert "restart 1: restored the checkpoint before iteration" in env_log.stdout + env_log.stderr
        assert t_kill < iterations - 20, "the run was nearly over at the kill; raise iterations"
        fin = p.dc("run", "--rm", "--no-deps", "finalize", timeout=RUN_TIMEOUT)
        assert "final J: J1 = " in fin.stdout
        _check_run_dir(p, 4, iterations)
    assert np.array_equal(np.load(p.run_dir / "policy.npz")["theta"], _inproc_theta(p, tmp_path))
    print(f"\nenv server SIGKILLed at t={t_kill} of {iterations}; restarted by Docker (on-failure)")


@pytest.mark.timeout(BUILD_TIMEOUT * 2 + RUN_TIMEOUT)
@on_docker
def test_compose_with_injected_faults_equals_train(image, tmp_path):
    """The fault settings travel in the run config: seeded drops, duplicates and a partition of link 0-1, injected
    by the agents in their containers, give the same theta and fault history as `momarl train` (no delays, and a
    round deadline well above a round's time, so the outcome does not depend on timing; each drop costs a
    deadline: a dropped message is waited for until then)."""
    iterations = 4
    sched = tmp_path / "faults.toml"
    sched.write_text("seed = 5\nround_timeout_ms = 300\n[links]\ndrop = 0.3\nduplicate = 0.2\n"
                     "[[partitions]]\nstart = 2\nend = 3\nlinks = [[0, 1]]\n")
    with ComposeProject(tmp_path / "c", ["--eval-episodes", "5", "--fault-schedule", str(sched)],
                        {**SMALL, "iterations": iterations}, {"n_agents": 4}) as p:
        r = p.up()
        assert r.returncode == 0 and all(c == 0 for c in p.exit_codes().values()), (p.exit_codes(), r.stdout[-3000:])
        _check_run_dir(p, 4, iterations)
    _inproc_theta(p, tmp_path, "--fault-schedule", str(sched))
    a, b = tmp_path / "inproc" / p.project, p.run_dir
    assert np.abs(np.load(a / "policy.npz")["theta"] - np.load(b / "policy.npz")["theta"]).max() <= 1e-9
    fa = [json.loads(x) for x in (a / "faults.jsonl").read_text().splitlines()]
    fb = [json.loads(x) for x in (b / "faults.jsonl").read_text().splitlines()]
    assert fa == fb and fa, "fault histories differ"
    for kind in ("dropped", "duplicated", "partitioned"):  # each injected fault fired (else "equal" is vacuous)
        assert sum(n for r in fa if kind in r for _, _, n in r[kind]) > 0, kind

