"""Crash and restart of the env server, and resuming a run after every process was killed (issue 12, items 4, 5):
the run ends with the theta of the uninterrupted `momarl train`, bit for bit, and every metrics file holds each
iteration exactly once. A damaged run directory gets a one-line error (exit 2) and is left as it was."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from conftest import SMALL, LaunchedRun, pid_alive, wait_for

from momarl.agent_node.runtime import wire
from momarl.agent_node.runtime.config import load_config
from momarl.launch.run import train

SEED = 3


def _toml(tmp_path, iterations: int, n: int = 4):
    p = tmp_path / "cfg.toml"
    p.write_text(f"[env]\nn_agents = {n}\n[params]\n" + "".join(f"{k} = {v}\n" for k, v in SMALL.items())
                 + f"iterations = {iterations}\n")
    return p


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _train(tmp_path, toml):
    cfg = load_config(toml, {"seed": SEED, "out": tmp_path / "runs", "run_name": "train", "progress": False})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    return tmp_path / "runs" / "train"


def _launch_args(tmp_path, toml, name, *extra):
    return ["--config", str(toml), "--seed", str(SEED), "--out", str(tmp_path / "runs"), "--run-name", name,
            "--no-progress", "--eval-episodes", "5", *extra]


def _assert_same_as_train(ref, run, iterations):
    ta, tb = np.load(ref / "policy.npz")["theta"], np.load(run / "policy.npz")["theta"]
    assert np.array_equal(ta, tb), np.abs(ta - tb).max()
    ma, mb = _lines(ref / "metrics.jsonl"), _lines(run / "metrics.jsonl")
    assert [r["t"] for r in mb] == list(range(1, iterations + 1))
    for ra, rb in zip(ma, mb, strict=True):
        for k in ra:
            # network counters: a redone iteration also counts what its interrupted first attempt sent
            if k not in ("wall_time", "bytes_per_agent", "messages_per_agent"):
                assert ra[k] == rb[k], (ra["t"], k)
    for name in ("net_metrics.jsonl", "env_metrics.jsonl"):
        assert [r["t"] for r in _lines(run / name)] == list(range(1, iterations + 1)), name
    for i in range(len(ta)):
        assert [r["t"] for r in _lines(run / "agents" / f"agent_{i}.jsonl")] == list(range(1, iterations + 1))
    csv_rows = (run / "progress.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in csv_rows] == list(range(1, iterations + 1))
    assert _tensorboard_steps(run) == list(range(1, iterations + 1))


def _tensorboard_steps(run_dir) -> list[int]:
    """The global steps of charts/grad_norm in every event file of run_dir (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2

    steps = []
    for path in sorted(run_dir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            n = int.from_bytes(data[pos:pos + 8], "little")
            ev = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
            pos += 12 + n + 4
            steps += [ev.step for v in ev.summary.value if v.tag == "charts/grad_norm"]
    return sorted(steps)


def _assert_gone(pids: dict) -> None:
    wait_for(lambda: not any(pid_alive(p) for p in pids.values()), 15, f"every process to end: {pids}")


@pytest.mark.zenoh
@pytest.mark.timeout(240)
def test_env_server_killed_mid_run_is_restarted_and_theta_equals_train(tmp_path):
    """SIGKILL the env server twice during a launched run with --restarts 2: the launcher starts it again, it
    restores its checkpoint, every agent rolls back and redoes the interrupted iteration; theta == train."""
    T = 120
    toml = _toml(tmp_path, T)
    ref = _train(tmp_path, toml)
    run_dir = tmp_path / "runs" / "envkill"
    with LaunchedRun(_launch_args(tmp_path, toml, "envkill", "--restarts", "2"), run_dir) as run:
        run.wait_ready(60)
        victims = []
        for k in (10, 40):
            run.wait_iterations(k, 90)
            victim = run.pids()["env_server"]
            os.killpg(victim, signal.SIGKILL)
            victims.append(victim)
            wait_for(lambda v=victim: run.pids().get("env_server") not in (None, v), 30, "the env server's restart",
                     check=run._check_running)
        rc = run.wait(timeout=180)
        assert rc == 0, run.output()
        pids = run.pids()
    _assert_gone(pids)
    events = [(e["event"], e.get("process")) for e in _lines(run_dir / "faults.jsonl") if "event" in e]
    assert events == [("crash", "env_server"), ("restart", "env_server")] * 2
    log = (run_dir / "logs" / "env_server.log").read_text()
    assert "restart 1: restored the checkpoint" in log and "restart 2: restored the checkpoint" in log
    redone = [ln for i in range(4) for ln in (run_dir / "logs" / f"agent_{i}.log").read_text().splitlines()
              if "redoing iteration" in ln]
    assert len(redone) >= 8, redone  # every agent rolled back at both restarts
    _assert_same_as_train(ref, run_dir, T)


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "momarl.launch.cli", *args], capture_output=True, text=True,
                          timeout=timeout, start_new_session=True)


def _digest(run_dir) -> dict[str, str]:
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def _kill_everything(run: LaunchedRun) -> None:
    """SIGKILL the launcher and every process of the run at once (a power loss, as far as the files go)."""
    pids = run.pids()
    for pid in [run.proc.pid, *pids.values()]:
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    run.proc.wait(timeout=10)
    _assert_gone(pids)


@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_launch_resume_after_killing_everything_equals_train(tmp_path):
    """Kill the launcher and all its processes twice at arbitrary moments, `momarl launch --resume` each time:
    theta == train, and metrics.jsonl, net_metrics.jsonl, progress.csv, TensorBoard hold 1..T once each."""
    T = 80  # two kills at t >= 15 and t >= first + 20, then the rest
    toml = _toml(tmp_path, T)
    ref = _train(tmp_path, toml)
    run_dir = tmp_path / "runs" / "resume"
    with LaunchedRun(_launch_args(tmp_path, toml, "resume"), run_dir) as run:
        run.wait_ready(60)
        run.wait_iterations(15, 90)
        _kill_everything(run)
    first = len(_lines(run_dir / "metrics.jsonl"))
    assert 0 < first < T
    with LaunchedRun(["--resume", str(run_dir), "--no-progress"], run_dir,
                     tmp_path / "resume2.log") as run:
        wait_for(lambda: len(_lines(run_dir / "env_metrics.jsonl")) >= first + 20, 90, "progress after the resume",
                 check=run._check_running)
        _kill_everything(run)
    with LaunchedRun(["--resume", str(run_dir), "--no-progress", "--eval-episodes", "5"], run_dir,
                     tmp_path / "resume3.log") as run:
        rc = run.wait(timeout=200)
        assert rc == 0, run.output()
        assert "resuming: metrics.jsonl holds iterations 1.." in run.output()
        pids = run.pids()
    _assert_gone(pids)
    _assert_same_as_train(ref, run_dir, T)
    # complete now: a further resume is refused in one line and changes nothing
    before = _digest(run_dir)
    out = _cli("launch", "--resume", str(run_dir))
    assert out.returncode == 2 and "is complete" in out.stderr and len(out.stderr.strip().splitlines()) == 1, out
    assert _digest(run_dir) == before


@pytest.mark.timeout(120)
def test_train_resume_after_sigkill_equals_train(tmp_path):
    """`momarl train` SIGKILLed mid-run, `momarl train --resume`: theta and every metrics line == uninterrupted."""
    T = 60
    toml = _toml(tmp_path, T)
    ref = _train(tmp_path, toml)
    run_dir = tmp_path / "runs" / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "momarl.launch.cli", "train", "--config", str(toml), "--seed",
                             str(SEED),
                             "--out", str(tmp_path / "runs"), "--run-name", "killed", "--no-progress",
                             "--eval-episodes", "5"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        wait_for(lambda: len(_lines(run_dir / "metrics.jsonl")) >= 20, 60, "20 iterations",
                 check=lambda: proc.poll() is None or pytest.fail("train ended before it was killed"))
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert len(_lines(run_dir / "metrics.jsonl")) < T
    out = _cli("train", "--resume", str(run_dir), "--eval-episodes", "5", timeout=100)
    assert out.returncode == 0, out.stderr
    _assert_same_as_train_inproc(ref, run_dir, T)


def _assert_same_as_train_inproc(ref, run, iterations):
    assert np.array_equal(np.load(ref / "policy.npz")["theta"], np.load(run / "policy.npz")["theta"])
    ma, mb = _lines(ref / "metrics.jsonl"), _lines(run / "metrics.jsonl")
    assert [r["t"] for r in mb] == list(range(1, iterations + 1))
    for ra, rb in zip(ma, mb, strict=True):
        assert {k: v for k, v in ra.items() if k != "wall_time"} == {k: v for k, v in rb.items() if k != "wall_time"}
    csv_rows = (run / "progress.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in csv_rows] == list(range(1, iterations + 1))
    assert _tensorboard_steps(run) == list(range(1, iterations + 1))


@pytest.mark.parametrize("damage", ["complete", "other_version", "corrupt"])
def test_train_resume_refuses_a_damaged_run_dir_and_leaves_it(tmp_path, damage):
    T = 6
    toml = _toml(tmp_path, T)
    run_dir = _train(tmp_path, toml)
    ck_path = run_dir / "checkpoint.msgpack"
    if damage != "complete":
        (run_dir / "summary.json").unlink()
    if damage == "other_version":
        ck = wire.unpack(ck_path.read_bytes())
        ck["version"] = "momarl 0.0.1, protocol 0"
        ck_path.write_bytes(wire.pack(ck))
    elif damage == "corrupt":
        ck_path.write_bytes(b"\x00garbage" * 10)
    before = _digest(run_dir)
    out = _cli("train", "--resume", str(run_dir))
    assert out.returncode == 2, out
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
    assert {"complete": "is complete", "other_version": "written by momarl 0.0.1", "corrupt": "checkpoint"}[damage] \
        in out.stderr, out.stderr
    assert _digest(run_dir) == before


def _fake_launch_run(tmp_path):
    """A launch run directory as a killed run leaves it, built without processes: run_config.json, the env
    server's checkpoint before iteration 3 and agent checkpoints after 2 (prev 1), the lines of 1..2."""
    from momarl.agent_node.checkpoint import encode_checkpoint
    from momarl.agent_node.runtime.checkpoint_format import version_stamp
    from momarl.agent_node.runtime.runconfig import default_network, write_run_config
    from momarl.coordinator_free.agent import DistributedAgent
    from momarl.env_server.checkpoint import write_env_checkpoint
    from momarl.env_server.factory import build_env, env_spec_of, make_env_server

    cfg = load_config(_toml(tmp_path, 6, n=2), {"seed": SEED, "out": tmp_path / "runs", "run_name": "fake",
                                                "env": {"graph": "line"}})
    run_dir = tmp_path / "runs" / "fake"
    (run_dir / "agents").mkdir(parents=True)
    env = build_env(cfg.env)
    spec = env_spec_of(env)
    net = default_network(2)
    write_run_config(run_dir / "run_config.json", cfg, net, spec)
    write_env_checkpoint(run_dir / "env_checkpoint.msgpack", net.run_id, 3, make_env_server(env, cfg.params, 1).rng,
                         None, 0)
    for i in range(2):
        st = DistributedAgent(i, env.graph, spec, cfg.params, SEED).checkpoint()
        prev = {"t": 1, "state": st, "report": {"t": 1}, "fault_line": None}
        (run_dir / "agents" / f"ckpt_{i}.msgpack").write_bytes(encode_checkpoint(
            net.run_id, i, 2, st, {"t": 2}, None, 0, {"prev": prev, "env_restart": 0, "version": version_stamp()}))
        (run_dir / "agents" / f"agent_{i}.jsonl").write_text('{"t": 1}\n{"t": 2}\n')
    (run_dir / "env_metrics.jsonl").write_text('{"t": 1}\n{"t": 2}\n')
    (run_dir / "metrics.jsonl").write_text('{"t": 1}\n')
    return run_dir


@pytest.mark.parametrize("damage", ["complete", "other_version", "corrupt", "missing_state"])
def test_launch_resume_refuses_a_damaged_run_dir_and_leaves_it(tmp_path, damage):
    run_dir = _fake_launch_run(tmp_path)
    if damage == "complete":
        (run_dir / "summary.json").write_text("{}\n")
    elif damage == "other_version":
        p = run_dir / "agents" / "ckpt_1.msgpack"
        ck = wire.unpack(p.read_bytes())
        ck["version"] = "momarl 0.0.1, protocol 0"
        p.write_bytes(wire.pack(ck))
    elif damage == "corrupt":
        (run_dir / "env_checkpoint.msgpack").write_bytes(b"\xc1" * 40)
    elif damage == "missing_state":
        (run_dir / "env_checkpoint.msgpack").unlink()
    before = _digest(run_dir)
    out = _cli("launch", "--resume", str(run_dir))
    assert out.returncode == 2, out
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.startswith("momarl: error: cannot resume"), out.stderr
    want = {"complete": "is complete", "other_version": "written by momarl 0.0.1", "corrupt": "env_checkpoint",
            "missing_state": "no env_checkpoint.msgpack"}[damage]
    assert want in out.stderr, out.stderr
    assert _digest(run_dir) == before
    assert not (run_dir / "logs").exists()  # nothing was started


def test_launch_resume_with_training_flags_is_refused(tmp_path):
    run_dir = _fake_launch_run(tmp_path)
    out = _cli("launch", "--resume", str(run_dir), "--iterations", "9")
    assert out.returncode == 2 and "--iterations" in out.stderr and len(out.stderr.strip().splitlines()) == 1
