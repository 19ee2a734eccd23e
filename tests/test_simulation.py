"""Whole runs in virtual time (agent_node.runtime.links.VirtualClock): the env-server host and every agent host on one
MemoryNetwork, taking turns, with time moving only when all of them wait. A run under the adaptive round schedule
with a seeded fault model (drops, delays, jitter, a partition) waits for nothing real, and replays exactly: the
same config and seeds give the same theta, the same fault tallies and the same per-iteration misses, deadline
state included (the FoundationDB way: one seed reproduces a faulty run)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SMALL
from test_agent_host import _engine_theta, run_in_memory

from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.links import Endpoint, MemoryNetwork, VirtualClock
from momarl.agent_node.runtime.netmodels import Deadlines
from momarl.agent_node.runtime.rundir import read_jsonl

N, ITERATIONS = 4, 4
# delays far above the adaptive floor, a partition of the ring's halves in iteration 2, drops everywhere
FAULTS = {"seed": 4, "links": {"drop": 0.2, "delay_ms": 30, "jitter_ms": 60},
          "partitions": [{"start": 2, "end": 3, "halves": True}]}
REAL_TIME_FIELDS = ("wall_time", "cpu_s", "main_thread_cpu_s")  # per-iteration costs measured on the real clock


def _simulate(run_dir, faults=FAULTS, schedule="adaptive", sched_seed=None):
    cfg = load_config(None, {"env": {"n_agents": N}, "params": {**SMALL, "iterations": ITERATIONS},
                             "out": run_dir, "progress": False, "faults": faults})
    clock = VirtualClock(seed=sched_seed)
    theta = run_in_memory(cfg, run_dir, Deadlines(startup_timeout_s=20, round_schedule=schedule), clock=clock)
    agents = run_dir / "agents"
    reports = [{k: v for k, v in r.items() if k not in REAL_TIME_FIELDS}
               for i in range(N) for r in read_jsonl(agents / f"agent_{i}.jsonl")]
    faults_text = [(agents / f"faults_{i}.jsonl").read_text() for i in range(N)]
    deadlines = [json.loads((agents / f"agent_{i}.summary.json").read_text())["deadlines"] for i in range(N)]
    return {"cfg": cfg, "theta": theta, "reports": reports, "faults": faults_text, "deadlines": deadlines,
            "end": clock.now()}


def test_virtual_time_moves_only_when_every_thread_waits():
    """Two threads take turns: a delayed copy (call_at) arrives at its due time, an answer at the same instant, and
    a wait with nothing coming ends exactly at its deadline."""
    clock = VirtualClock()
    net = MemoryNetwork(clock)
    a = net.endpoint(Endpoint(subscribe=("s/a",), publish=("s/b",)))
    b = net.endpoint(Endpoint(subscribe=("s/b",), publish=("s/a",)))
    log = []

    def ping():
        for k in range(3):
            clock.call_at(clock.now() + 0.5, a.send, "s/b", bytes([k]))
            item = a.recv(clock.now() + 10.0)
            log.append(("a", clock.now(), item.data))

    def pong():
        while (item := b.recv(clock.now() + 2.0)) is not None:
            log.append(("b", clock.now(), item.data))
            b.send("s/a", item.data)
        log.append(("b: nothing", clock.now()))

    clock.run([ping, pong])
    assert log == [("b", 0.5, b"\0"), ("a", 0.5, b"\0"), ("b", 1.0, b"\1"), ("a", 1.0, b"\1"), ("b", 1.5, b"\2"),
                   ("a", 1.5, b"\2"), ("b: nothing", 3.5)]


def test_a_run_that_cannot_go_on_says_so_instead_of_hanging():
    clock = VirtualClock()
    a = MemoryNetwork(clock).endpoint(Endpoint(subscribe=("s/a",), publish=()))
    errors = []

    def waits_for_ever():
        try:
            a.recv(float("inf"))
        except RuntimeError as e:
            errors.append(str(e))

    clock.run([waits_for_ever])
    assert clock.stuck and len(errors) == 1 and "nothing is due" in errors[0]


def test_a_faulty_adaptive_run_replays_exactly_from_its_seeds(tmp_path):
    a = _simulate(tmp_path / "a")
    b = _simulate(tmp_path / "b")
    # the run completed, and the faults happened: drops, partitioned links, delayed copies, missed messages
    assert sorted((r["agent"], r["t"]) for r in a["reports"]) == [(i, t) for i in range(N)
                                                                   for t in range(1, ITERATIONS + 1)]
    tallies = [json.loads(ln) for text in a["faults"] for ln in text.splitlines()]
    assert sum(len(f["dropped"]) for f in tallies) > 0
    assert {f["t"] for f in tallies if f["partitioned"]} == {2}
    assert sum(r["missing_messages"] for r in a["reports"]) > 0
    assert a["end"] > 1.0  # virtual seconds: delays of 30-90 ms over about 150 rounds, none of them waited for
    # and it replays: theta, the fault tallies, every per-iteration count (misses by link and reason, late
    # messages used, round waits) and what each link's retransmission timer learned
    assert np.array_equal(a["theta"], b["theta"])
    assert a["faults"] == b["faults"]
    assert a["reports"] == b["reports"]
    assert a["deadlines"] == b["deadlines"]
    assert a["end"] == b["end"]


def test_another_fault_seed_is_another_run(tmp_path):
    a = _simulate(tmp_path / "a")
    c = _simulate(tmp_path / "c", faults={**FAULTS, "seed": 5})
    assert a["faults"] != c["faults"]
    assert [r["missing_from"] for r in a["reports"]] != [r["missing_from"] for r in c["reports"]]
    assert not np.array_equal(a["theta"], c["theta"])


def test_an_interleaving_seed_replays_its_interleaving(tmp_path):
    """VirtualClock(seed): which of the hosts that can go on at one instant runs first is drawn from the seed; the
    same seed, the same run."""
    a = _simulate(tmp_path / "a", sched_seed=7)
    b = _simulate(tmp_path / "b", sched_seed=7)
    assert np.array_equal(a["theta"], b["theta"])
    assert a["reports"] == b["reports"]


@pytest.mark.parametrize("sched_seed", [None, 1, 2])
def test_lockstep_in_virtual_time_is_the_engine_whatever_the_interleaving(tmp_path, sched_seed):
    """The lockstep slot model under drops and delays below the slot: the in-process engine's theta, bit for bit,
    for every order in which simultaneous hosts run."""
    faults = {"seed": 2, "round_timeout_ms": 60, "links": {"drop": 0.3, "delay_ms": 2, "jitter_ms": 8}}
    run = _simulate(tmp_path, faults=faults, schedule="lockstep", sched_seed=sched_seed)
    assert np.array_equal(run["theta"], _engine_theta(run["cfg"]))
    assert sum(r["missing_messages"] for r in run["reports"]) > 0
