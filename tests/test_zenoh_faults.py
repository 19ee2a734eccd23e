"""Faults in the multi-process runtime: injected on real Zenoh links, changed live, crash and restart.

Every launched run is a `momarl launch` child process group (conftest.LaunchedRun, ended by process
group on exit); loopback only; waits poll files with deadlines, no fixed sleeps for readiness.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import SMALL, LaunchedRun, pid_alive, wait_for

from momarl.agent_node.checkpoint import Persister, encode_checkpoint, load_checkpoint
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.faults import FaultConfig, LinkFaults, OverrideWatcher, changed_faults, write_override
from momarl.agent_node.runtime.linkfaults import DelayedSender
from momarl.agent_node.runtime.links import LivelinessChange
from momarl.agent_node.runtime.protocol import LiveToken, live_key, parse_live_key
from momarl.agent_node.runtime.receive import LOGGED_DEPARTURES, MAX_TOKENS_PER_PROCESS, Peers
from momarl.agent_node.runtime.rundir import JsonlWriter, RunDir, read_jsonl
from momarl.launch.run import train

SMALL_2EP = {**SMALL, "actor_episodes": 2, "critic_episodes": 2}  # 2 + 2 episodes: the fault runs are long


def _toml(path, tables: dict) -> str:
    def fmt(v):
        return str(v).lower() if isinstance(v, bool) else json.dumps(v)

    lines = []
    for name, body in tables.items():
        if isinstance(body, list):  # array of tables
            for item in body:
                lines += [f"[[{name}]]"] + [f"{k} = {fmt(v)}" for k, v in item.items()]
        elif isinstance(body, dict):
            lines += [f"[{name}]"] + [f"{k} = {fmt(v)}" for k, v in body.items()]
    top = [f"{k} = {fmt(v)}" for k, v in tables.items() if not isinstance(v, list | dict)]
    path.write_text("\n".join(top + lines) + "\n")
    return str(path)


def _args(tmp_path, name, agents, params, faults, *extra):
    out = tmp_path / "runs"
    cfg = _toml(tmp_path / f"{name}.toml", {"params": params})
    sched = _toml(tmp_path / f"{name}.faults.toml", faults)
    return ["--config", cfg, "--fault-schedule", sched, "--agents", str(agents), "--out", str(out), "--run-name",
            name, "--no-progress", "--eval-episodes", "5", "--startup-timeout", "60", *extra], out / name


def _lines(path):
    return read_jsonl(path)


def _assert_gone(pids: dict) -> None:
    wait_for(lambda: not any(pid_alive(p) for p in pids.values()), 10, "every process of the run to be gone")


def _tallies(run_dir):
    return [r for r in _lines(run_dir / "faults.jsonl") if "event" not in r]


def _total(r, kind):
    return sum(n for _, _, n in r[kind])


# ----------------------------------------------------------------------------- units (no processes)
def test_jsonl_writer_whole_lines_and_torn_tail(tmp_path):
    p = tmp_path / "m.jsonl"
    w = JsonlWriter(p)
    w.write({"t": 1})
    w.close()
    with open(p, "ab") as f:
        f.write(b'{"t": 2, "x"')  # a torn line (e.g. a power loss)
    w = JsonlWriter(p)
    w.write({"t": 3})
    w.close()
    assert p.read_bytes() == b'{"t": 1}\n{"t": 3}\n'
    assert read_jsonl(p) == [{"t": 1}, {"t": 3}]


def test_checkpoint_file_restores_bit_for_bit(tmp_path):
    from momarl.coordinator_free.params import AlgorithmParams
    from momarl.env_server.path_network import PathNetworkEnv
    from momarl.launch.engine import DistributedEngine

    params = AlgorithmParams(iterations=4, **SMALL_2EP)
    env = PathNetworkEnv(n_agents=3)
    ref = DistributedEngine(env, params, 5)
    for t in range(1, 5):
        ref.run_iteration(t)
    eng = DistributedEngine(env, params, 5)
    for t in (1, 2):
        eng.run_iteration(t)
    per = Persister()
    for a in eng.agents:
        per.checkpoint(tmp_path / f"ckpt_{a.id}.msgpack", encode_checkpoint("run", a.id, 2, a.checkpoint(), {"t": 2},
                                                                            None, 0))
    per.close()
    fresh = DistributedEngine(env, params, 5)
    for a in fresh.agents:
        ck = load_checkpoint(tmp_path / f"ckpt_{a.id}.msgpack", "run", a.id)
        assert ck["t"] == 2 and ck["report"] == {"t": 2}
        a.restore(ck["state"])
    fresh.server = eng.server  # the env server lives on (it is another process)
    for t in (3, 4):
        fresh.run_iteration(t)
    assert np.array_equal(fresh.theta(), ref.theta())
    with pytest.raises(ValueError, match="belongs to run"):
        load_checkpoint(tmp_path / "ckpt_0.msgpack", "other", 0)


def test_persister_close_has_a_deadline_for_a_hung_writer():
    """A write that never returns (a hung disk) does not make close() wait for ever: it raises within its
    timeout, and again at once when called a second time (the agent's finally)."""
    release = threading.Event()

    class _Hung:
        def write(self, _rec):
            release.wait(30)

    per = Persister()
    per.line(_Hung(), {})
    with pytest.raises(RuntimeError, match="did not finish within 0.2 s"):
        per.close(timeout_s=0.2)
    with pytest.raises(RuntimeError, match="did not finish"):
        per.close(timeout_s=0.2)
    assert not release.is_set()  # both returned while the write still hung (it waits for release, up to 30 s)
    release.set()


def test_delayed_sender_order_and_no_blocking():
    out = []
    s = DelayedSender()
    t0 = time.monotonic()
    for d in (0.9, 0.3, 0.6):
        s.schedule(t0 + d, lambda d: out.append((d, time.monotonic() - t0)), d)
    assert out == []  # scheduling returns before the first send is due (0.3 s: far above a loaded host's stalls)
    s.close(flush_timeout_s=30.0)  # runs what is due within the timeout: all three
    assert [d for d, _ in out] == [0.3, 0.6, 0.9]
    assert all(at >= d for d, at in out)  # none before its time


def test_liveliness_tokens_and_participation():
    run = "r1"
    for tok in (LiveToken("alive", 3), LiveToken("alive", 3, 17), LiveToken("alive", None), LiveToken("ready", 3),
                LiveToken("done", None), LiveToken("done", 0), LiveToken("alive", None, 12, 2)):
        assert parse_live_key(live_key(run, tok.state, tok.agent, tok.t_from, tok.restart), run) == tok
    assert live_key(run, "alive", None, 12, 2) == "momarl/r1/alive/env/from/12/restart/2"
    assert live_key(run, "alive", 3) == "momarl/r1/alive/agent/3"
    assert live_key(run, "alive", 3, 17) == "momarl/r1/alive/agent/3/from/17"
    for bad in ("momarl/r2/alive/agent/3", "momarl/r1/ready/env", "momarl/r1/alive/agent/x",
                "momarl/r1/alive/env/from/3/restart/0", "momarl/r1/done/env/from/3/restart/1",
                "momarl/r1/done/agent/3/from/2", "momarl/r1/link/0/1/nb", "other"):
        assert parse_live_key(bad, run) is None, bad
    p = Peers(run)
    p.update(LivelinessChange(live_key(run, "alive", 2), True))
    assert p.takes_part(2, 1) and p.alive(2)
    p.update(LivelinessChange(live_key(run, "alive", 2), False))  # crashed
    assert not p.alive(2)
    p.update(LivelinessChange(live_key(run, "alive", 2, 9), True))  # restarted, takes part from iteration 9
    assert p.alive(2) and not p.takes_part(2, 8) and p.takes_part(2, 9) and p.joining(2, 9)
    assert not p.env_alive and not p.env_done_seen
    p.update(LivelinessChange(live_key(run, "done"), True))
    assert p.env_done_seen and p.has("done", None)
    # the env server restarted: its new token names the iteration to redo; the old one may linger a moment
    p.update(LivelinessChange(live_key(run, "alive"), True))
    p.update(LivelinessChange(live_key(run, "alive", None, 7, 1), True))
    assert p.env_alive and p.env_newest() == LiveToken("alive", None, 7, 1)
    p.update(LivelinessChange(live_key(run, "alive"), False))
    assert p.env_newest() == LiveToken("alive", None, 7, 1)



def test_peers_forget_tokens_that_are_gone_and_bound_those_of_one_process():
    """A neighbour churning ever new tokens (alive/agent/j/from/<t>), holding many at once, or naming agents that
    are not in the run grows neither Peers nor the work of its views."""
    run = "r1"
    p = Peers(run, n_agents=4)
    for t in range(2, 5000):  # churn: each declared and gone again
        p.update(LivelinessChange(live_key(run, "alive", 1, t), True))
        p.update(LivelinessChange(live_key(run, "alive", 1, t), False))
    assert p.held == 0 and not p.alive(1)
    p.update(LivelinessChange(live_key(run, "alive", 1), True))
    p.update(LivelinessChange(live_key(run, "alive", 1), True))  # two declarations of one token (two sessions)
    p.update(LivelinessChange(live_key(run, "alive", 1), False))
    assert p.alive(1) and p.held == 1  # one declaration is still there
    for t in range(2, 200):  # held at once: only MAX_TOKENS_PER_PROCESS of agent 1's
        p.update(LivelinessChange(live_key(run, "alive", 1, t), True))
    assert p.held == MAX_TOKENS_PER_PROCESS and p.ignored == 200 - 2 - (MAX_TOKENS_PER_PROCESS - 1)
    p.update(LivelinessChange(live_key(run, "alive", 2), True))  # another process's token still counts
    p.update(LivelinessChange(live_key(run, "ready", None), True))  # (not a token: the env server has no ready)
    p.update(LivelinessChange(live_key(run, "alive"), True))
    assert p.alive(2) and p.env_alive and p.held == MAX_TOKENS_PER_PROCESS + 2
    p.update(LivelinessChange(live_key(run, "alive", 1, 199), False))  # an ignored token going: no effect
    assert p.held == MAX_TOKENS_PER_PROCESS + 2
    p.update(LivelinessChange(live_key(run, "alive", 1, 2), False))  # one of agent 1's goes: a new one fits
    p.update(LivelinessChange(live_key(run, "alive", 1, 500), True))
    assert p.takes_part(1, 1) and p.held == MAX_TOKENS_PER_PROCESS + 2
    logged = []

    class Log:
        def info(self, *a):
            logged.append(a)

        warning = info

    q = Peers(run, Log(), n_agents=4)
    for _ in range(1000):  # a peer toggling its own token: the log does not grow with it
        q.update(LivelinessChange(live_key(run, "alive", 3), True))
        q.update(LivelinessChange(live_key(run, "alive", 3), False))
    assert len(logged) == LOGGED_DEPARTURES and not q.alive(3)
    p.update(LivelinessChange(live_key(run, "done", 4), True))  # agents 0..3 only
    p.update(LivelinessChange(live_key(run, "alive", 10**6), True))
    assert not p.done(4) and not p.alive(10**6) and p.held == MAX_TOKENS_PER_PROCESS + 2

def test_override_versions_and_from_iteration(tmp_path):
    base = FaultConfig(round_timeout_ms=50)
    path = RunDir(tmp_path).faults_override
    w = OverrideWatcher(path)
    assert w.poll(1) is None
    ov = write_override(path, lambda c: changed_faults(c, drop=0.5), base, from_iteration=4)
    assert ov.version == 1 and ov.faults.links.drop == 0.5 and ov.faults.round_timeout_ms == 50
    assert w.poll(3) is None  # pending until iteration 4
    assert w.poll(4).version == 1
    assert w.poll(5) is None
    ov2 = write_override(path, lambda c: changed_faults(c, clear=True, partition_halves=(6, 8)), base)
    assert ov2.version == 2 and ov2.faults.links == LinkFaults() and len(ov2.faults.partitions) == 1
    assert w.poll(6).faults.partitions[0].halves


def test_train_picks_up_a_live_fault_change(tmp_path):
    """The in-process engine applies `momarl fault` at the next iteration boundary and logs it."""
    cfg = load_config(None, {"env": {"n_agents": 4}, "params": {**SMALL_2EP, "iterations": 8}, "out": tmp_path,
                             "run_name": "live", "progress": False})
    run_dir = tmp_path / "live"

    def on_iteration(rec):
        if rec.t == 3:
            write_override(RunDir(run_dir).faults_override, lambda c: changed_faults(c, drop=0.5), cfg.faults)
        if rec.t == 5:
            write_override(RunDir(run_dir).faults_override, lambda c: changed_faults(c, clear=True), cfg.faults)

    train(cfg, on_iteration=on_iteration, eval_episodes=5, log=lambda *a: None)
    lines = _lines(run_dir / "faults.jsonl")
    events = [(r["t"], r["version"]) for r in lines if r.get("event") == "fault_override"]
    assert events == [(4, 1), (6, 2)]
    assert [(r["t"], _total(r, "dropped") > 0) for r in lines if "event" not in r] == [(4, True), (5, True)]
    from momarl.launch.cli import main

    assert main(["fault", str(run_dir), "--drop", "0.1", "--delay", "5ms", "--at", "2"]) == 0
    assert main(["fault", str(run_dir), "--drop", "1.5"]) == 2
    assert main(["fault", str(tmp_path / "nowhere"), "--clear"]) == 2


# ----------------------------------------------------------------------------- launched runs
@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_launched_n10_with_drops_and_delays_completes(tmp_path):
    """N = 10 ring, every agent-agent link: 20 % drops and 20 +/- 10 ms delays (10 ms + uniform [0, 20] ms)."""
    args, run_dir = _args(tmp_path, "n10", 10, {**SMALL_2EP, "iterations": 3},
                          {"round_timeout_ms": 100, "links": {"drop": 0.2, "delay_ms": 10, "jitter_ms": 20}})
    with LaunchedRun(args, run_dir) as run:
        rc = run.wait(timeout=100)
        assert rc == 0, run.output()
        pids = run.pids()
    _assert_gone(pids)
    metrics = _lines(run_dir / "metrics.jsonl")
    assert [m["t"] for m in metrics] == [1, 2, 3]
    dis = [m["lam_disagreement"] for m in metrics]
    print(f"\nlambda disagreement per iteration (max_i ||lambda_hat_i - mean||_1): {dis}; "
          f"consensus disagreement {[m['consensus_disagreement'] for m in metrics]}")
    assert all(np.isfinite(dis))
    rounds = 2 + SMALL["k_lambda"] * SMALL["consensus_rounds"]
    assert all(m["wall_time"] >= rounds * 0.010 for m in metrics)  # the delays were real: >= 10 ms per round
    tallies = _tallies(run_dir)
    assert [r["t"] for r in tallies] == [1, 2, 3]
    n_links = 20 * rounds  # 20 directed links, one message per round each
    dropped = sum(_total(r, "dropped") for r in tallies)
    assert 0.1 * 3 * n_links < dropped < 0.3 * 3 * n_links  # ~20 %
    assert all(m["messages_lost"] > 0 and m["values_missing"] > 0 for m in metrics)
    for net in _lines(run_dir / "net_metrics.jsonl"):  # why: the receivers' reading of the same fault model
        by = net["missing_by_reason"]
        assert sum(by.values()) == net["missing_messages"] and by["drop"] > 0 and by["gone"] == 0, net
    summaries = [json.loads((run_dir / "agents" / f"agent_{i}.summary.json").read_text()) for i in range(10)]
    assert all(s["delayed_sends"] > 0 for s in summaries)


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_adaptive_rounds_learn_a_fixed_delay_above_the_first_deadline_and_miss_nothing(tmp_path):
    """A fixed 100 ms delay on every agent-agent message, adaptive rounds. A link's first deadline is RFC 6298's
    initial RTO (1 s), above the delay, so the first messages make their rounds and the deadlines learn the delay.
    With a first deadline of 50 ms both ends of every link waited alike for the first messages, the samples less
    the senders' lag taught deadlines far below the delay, which a 2x back-off cannot leave: values went missing in
    every round. A drop probability of 1e-9
    (no message of this run is dropped) makes every link one the fault model can drop, so the deadlines are the
    RTO ones: a link that cannot drop waits for its message up to the crash bound instead."""
    params = {**SMALL_2EP, "iterations": 1, "k_lambda": 3, "consensus_rounds": 20}
    args, run_dir = _args(tmp_path, "d100", 4, params, {"links": {"delay_ms": 100, "drop": 1e-9}},
                          "--round-schedule", "adaptive")
    with LaunchedRun(args, run_dir) as run:
        rc = run.wait(timeout=100)
        assert rc == 0, run.output()
    (m,) = _lines(run_dir / "metrics.jsonl")
    rounds = 2 + params["k_lambda"] * params["consensus_rounds"]  # kappa = 1: 2 relay rounds
    assert m["wall_time"] >= rounds * 0.100  # the delay was real
    assert m["values_missing"] <= 10, m  # of 8 messages per round (4 agents, 2 neighbours each)
    assert m["lam_disagreement"] < 1e-9, m


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_launch_equals_train_under_the_same_faults(tmp_path):
    """Delays below the round deadline: the same seeded drops, duplicates and partition cuts in both engines,
    so the same theta, metrics and fault history."""
    faults = {"seed": 5, "round_timeout_ms": 150, "links": {"drop": 0.3, "delay_ms": 2, "jitter_ms": 8,
                                                            "duplicate": 0.2},
              "partitions": [{"start": 2, "end": 3, "links": [[0, 1]]}]}
    args, run_dir = _args(tmp_path, "zen", 4, {**SMALL_2EP, "iterations": 4}, faults, "--seed", "3")
    cfg = load_config(tmp_path / "zen.toml", {"env": {"n_agents": 4}, "seed": 3, "out": tmp_path / "runs",
                                              "run_name": "inproc", "progress": False,
                                              "faults": FaultConfig.model_validate(faults).model_dump()})
    train(cfg, eval_episodes=5, log=lambda *a: None)
    with LaunchedRun(args, run_dir) as run:
        rc = run.wait(timeout=100)
        assert rc == 0, run.output()
    a, b = tmp_path / "runs" / "inproc", run_dir
    assert np.array_equal(np.load(a / "policy.npz")["theta"], np.load(b / "policy.npz")["theta"])
    assert _lines(a / "faults.jsonl") == _lines(b / "faults.jsonl")
    ta = _tallies(a)
    assert sum(_total(r, "dropped") for r in ta) > 0 and sum(_total(r, "duplicated") for r in ta) > 0
    assert sum(_total(r, "partitioned") for r in ta) > 0
    for ra, rb in zip(_lines(a / "metrics.jsonl"), _lines(b / "metrics.jsonl"), strict=True):
        for k in ra:
            if k not in ("wall_time", "bytes_per_agent"):
                assert ra[k] == pytest.approx(rb[k], abs=1e-12), (ra["t"], k)


@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_kill_9_of_an_agent_mid_run_then_restart_completes(tmp_path):
    """The test SIGKILLs agent 2; `--restart-agents 1` starts it again with the same command; it restores its
    checkpoint, sits out the iterations it missed and takes part again; the run completes. (A 3 ms link delay
    makes every iteration last >= 30 ms, so the run outlasts the restart of a Python process.)"""
    T = 150
    args, run_dir = _args(tmp_path, "kill", 4, {**SMALL_2EP, "iterations": T},
                          {"round_timeout_ms": 100, "links": {"delay_ms": 3}}, "--restart-agents", "1")
    with LaunchedRun(args, run_dir) as run:
        run.wait_ready(60)
        run.wait_iterations(5, 60)
        victim = run.pids()["agent_2"]
        os.killpg(victim, signal.SIGKILL)
        rc = run.wait(timeout=130)
        assert rc == 0, run.output()
        pids = run.pids()
    _assert_gone(pids)
    assert pids["agent_2"] != victim  # restarted
    events = [r for r in _lines(run_dir / "faults.jsonl") if "event" in r]
    assert [(e["event"], e["agent"]) for e in events] == [("crash", 2), ("restart", 2)]
    assert events[0]["scheduled"] is False and events[0]["exit"] == -signal.SIGKILL
    s2 = json.loads((run_dir / "agents" / "agent_2.summary.json").read_text())
    assert s2["restored_from"] >= 4 and s2["rejoined_at"] is not None and s2["rejoined_at"] <= T, s2  # back in
    reports = _lines(run_dir / "agents" / "agent_2.jsonl")  # whole lines only, every iteration exactly once
    assert sorted(r["t"] for r in reports) == list(range(1, T + 1))
    assert {r["t"] for r in reports if r.get("skipped")} == set(range(s2["restored_from"] + 1, s2["rejoined_at"]))
    metrics = _lines(run_dir / "metrics.jsonl")
    assert [m["t"] for m in metrics] == list(range(1, T + 1))
    net = _lines(run_dir / "net_metrics.jsonl")
    assert any(2 in r["agents_absent"] for r in net) and net[-1]["agents_absent"] == []


@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_crash_schedule_restart_and_an_agent_lost_for_good(tmp_path):
    """faults.crashes: agent 3 is killed at iteration 4 and never restarted: the run completes without it, with
    its last checkpoint's theta. Agent 2 (a neighbour of 3) is killed at iteration 6 and restarted 0.2 s later:
    it waits in vain (3 s) for its dead neighbour's link while the env server's messages overflow its buffer,
    and still rejoins at an iteration the run has not passed (3 ms link delays keep iterations >= 30 ms)."""
    T = 150
    crashes = [{"agent": 3, "at_iteration": 4, "restart_after_s": "never"},
               {"agent": 2, "at_iteration": 6, "restart_after_s": 0.2}]
    args, run_dir = _args(tmp_path, "sched", 5, {**SMALL_2EP, "iterations": T},
                          {"round_timeout_ms": 100, "links": {"delay_ms": 3}, "crashes": crashes})
    with LaunchedRun(args, run_dir) as run:
        rc = run.wait(timeout=130)
        assert rc == 0, run.output()
        pids = run.pids()
    _assert_gone(pids)
    events = [r for r in _lines(run_dir / "faults.jsonl") if "event" in r]
    assert sorted((e["event"], e["agent"]) for e in events) == [("crash", 2), ("crash", 3), ("restart", 2)]
    crash3 = next(e for e in events if e["event"] == "crash" and e["agent"] == 3)
    assert crash3["t"] >= 4 and crash3["restart_after_s"] is None
    r3 = _lines(run_dir / "agents" / "agent_3.jsonl")
    last3 = max(r["t"] for r in r3)
    assert last3 < T
    net = _lines(run_dir / "net_metrics.jsonl")
    assert len(net) == T and all(3 in r["agents_absent"] for r in net[last3:])
    s3 = json.loads((run_dir / "agents" / "agent_3.summary.json").read_text())
    assert s3["lost"] is True
    run_id = json.loads((run_dir / "run_config.json").read_text())["network"]["run_id"]
    ck = load_checkpoint(run_dir / "agents" / "ckpt_3.msgpack", run_id, 3)
    assert ck["t"] == last3
    assert np.array_equal(np.load(run_dir / "policy.npz")["theta"][3], ck["state"]["theta"])
    s2 = json.loads((run_dir / "agents" / "agent_2.summary.json").read_text())
    assert s2["restored_from"] >= 5 and s2["rejoined_at"] is not None and s2["rejoined_at"] <= T, s2
    assert s2["counters"].get("overflow", 0) > 0  # the path this test is for
    assert net[-1]["agents_absent"] == [3]


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_launched_partition_into_halves_then_heal(tmp_path):
    """Ring of 6 cut into halves for iterations 3 and 4: each half agrees on its own Gram matrix (lambda-hat
    differs between the halves); healed, the agents agree again."""
    params = {"horizon": 4, "actor_episodes": 3, "critic_episodes": 3, "consensus_rounds": 40, "consensus": "gram",
              "gram_solver": "exact", "iterations": 7}
    args, run_dir = _args(tmp_path, "part", 6, params, {"round_timeout_ms": 30,
                                                       "partitions": [{"start": 3, "end": 5, "halves": True}]},
                          "--seed", "2")
    with LaunchedRun(args, run_dir) as run:
        rc = run.wait(timeout=100)
        assert rc == 0, run.output()
    m = {r["t"]: r for r in _lines(run_dir / "metrics.jsonl")}
    assert min(m[t]["consensus_disagreement"] for t in (3, 4)) > 1e-2
    assert max(m[t]["lam_disagreement"] for t in (3, 4)) > 0.1
    assert max(m[t]["consensus_disagreement"] for t in (5, 6, 7)) < 1e-6
    assert max(m[t]["lam_disagreement"] for t in (5, 6, 7)) < 1e-3
    cut = {t: r["partitioned"] for t, r in ((r["t"], r) for r in _tallies(run_dir))}
    crossing = {(2, 3), (3, 2), (0, 5), (5, 0)}
    assert all({(a, b) for a, b, _ in cut[t]} == crossing for t in (3, 4))
    assert all(cut[t] == [] for t in (1, 2, 5, 6, 7))


@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_live_fault_change_with_momarl_fault(tmp_path):
    """`momarl fault RUN_DIR --drop 0.5` during a launched run: every agent switches at the same iteration and
    drops appear from there; `--clear` ends every fault again. (A 3 ms link delay from the start makes every
    iteration last >= 30 ms, so the run outlasts two `momarl fault` commands.)"""
    args, run_dir = _args(tmp_path, "live", 4, {**SMALL_2EP, "iterations": 120},
                          {"round_timeout_ms": 100, "links": {"delay_ms": 3}})

    def fault(*flags):
        out = subprocess.run([sys.executable, "-m", "momarl.launch.cli", "fault", str(run_dir), *flags],
                             capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        return json.loads((run_dir / "faults_override.json").read_text())

    def applied(version):
        return any(r.get("event") == "fault_override" and r["version"] == version
                   for r in _lines(run_dir / "faults.jsonl"))

    with LaunchedRun(args, run_dir) as run:
        run.wait_ready(60)
        run.wait_iterations(10, 60)
        v1 = fault("--drop", "0.5")
        wait_for(lambda: applied(1), 60, "the override to be applied", check=run._check_running)
        run.wait_iterations(v1["from_iteration"] + 3, 60)
        v2 = fault("--clear")
        rc = run.wait(timeout=120)
        assert rc == 0, run.output()
    lines = _lines(run_dir / "faults.jsonl")
    events = [r for r in lines if r.get("event") == "fault_override"]
    assert [(e["t"], e["version"], e["agents"]) for e in events] == [
        (v1["from_iteration"], 1, [0, 1, 2, 3]), (v2["from_iteration"], 2, [0, 1, 2, 3])]
    drops = {r["t"]: _total(r, "dropped") for r in lines if "event" not in r}
    assert set(drops) == set(range(1, v2["from_iteration"]))  # after --clear no fault is active: no tally lines
    assert all((drops[t] > 0) == (t >= v1["from_iteration"]) for t in drops)  # drops exactly from the change on
    # what the receivers missed follows (outside the change only the odd copy late from scheduling noise)
    net = {r["t"]: r["missing_messages"] for r in _lines(run_dir / "net_metrics.jsonl")}
    during = [net[t] for t in range(v1["from_iteration"], v2["from_iteration"])]
    outside = [net[t] for t in net if not v1["from_iteration"] <= t < v2["from_iteration"]]
    assert min(during) > 10 and np.mean(outside) < 1


@pytest.mark.zenoh
@pytest.mark.timeout(90)
def test_agents_stop_with_a_clear_error_when_the_env_server_dies(tmp_path):
    """No launcher: the env server and two agents by hand; SIGKILL the env server; each agent waits
    env_return_timeout_s (2 s here) for a restarted one, then exits by itself (status 3) naming the env server, well
    before any long deadline."""
    from momarl.agent_node.runtime.netmodels import Deadlines
    from momarl.agent_node.runtime.runconfig import default_network, write_run_config
    from momarl.env_server.factory import build_env, env_spec_of

    cfg = load_config(None, {"env": {"n_agents": 2, "graph": "line"}, "params": {**SMALL_2EP, "iterations": 100000},
                             "out": tmp_path, "run_name": "envdeath", "progress": False})
    run_dir = tmp_path / "envdeath"
    run_dir.mkdir()
    rc_file = run_dir / "run_config.json"
    write_run_config(rc_file, cfg, default_network(2, deadlines=Deadlines(env_return_timeout_s=2.0)),
                     env_spec_of(build_env(cfg.env)))
    procs = {}
    try:
        for name, argv in [("env", ["momarl.env_server.process", "--run-config", str(rc_file)])] + [
                (f"agent_{i}",
                 ["momarl.agent_node", "--run-config", str(rc_file), "--agent", str(i)]) for i in range(2)]:
            procs[name] = subprocess.Popen([sys.executable, "-m", *argv], stdin=subprocess.DEVNULL,
                                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        wait_for(lambda: len(_lines(run_dir / "env_metrics.jsonl")) >= 3, 60, "3 iterations")
        os.killpg(procs["env"].pid, signal.SIGKILL)
        for i in range(2):
            out, _ = procs[f"agent_{i}"].communicate(timeout=30)  # a bound on a hang only
            assert procs[f"agent_{i}"].returncode == 3, out
            assert b"env server left" in out and b"no restarted one came within 2.0 s" in out, out
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
