"""What a run prints while it goes and at its end: the env server's progress line (env_server.progress), no WARNING
at a normal finish (agent_node.runtime.receive.Peers: a process that declared done and then left is the normal end)."""

from __future__ import annotations

import logging
import re

import pytest
from conftest import SMALL
from test_agent_host import run_in_memory

from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.links import LivelinessChange
from momarl.agent_node.runtime.receive import Peers
from momarl.env_server.progress import ProgressLog


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_progress_line_every_iteration_when_slow_else_every_few_seconds(caplog):
    log = logging.getLogger("progress-test")
    clock = FakeClock()
    p = ProgressLog(log, iterations=10, horizon=20, clock=clock, every_s=2.0)
    logged = []
    with caplog.at_level(logging.INFO, logger="progress-test"):
        for t in range(1, 11):
            clock.t += 3.0 if t <= 4 else 0.5  # iterations 1..4 slow (3 s), then fast (0.5 s)
            if p.iteration(t, [-1.0, -2.5, 0.25]):
                logged.append(t)
    # slow: every iteration; fast: one line per >= 2 s (every 4th iteration); the last one always
    assert logged == [1, 2, 3, 4, 8, 10]
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "iteration 1/10: J estimate (horizon 20) -1.000 -2.500 0.250"
    assert lines[1] == "iteration 2/10: J estimate (horizon 20) -1.000 -2.500 0.250; 3.00 s/iteration, ~24 s left"
    assert lines[4].startswith("iteration 8/10: ") and "0.50 s/iteration, ~1 s left" in lines[4]
    assert lines[5].endswith("; 0.50 s/iteration")  # the last: no time left to show
    assert all(r.levelno == logging.INFO for r in caplog.records)


def _change(state: str, agent: int | None, present: bool) -> LivelinessChange:
    return LivelinessChange(P.live_key("r", state, agent), present)


def test_a_process_that_declared_done_leaves_without_a_warning(caplog):
    peers = Peers("r", logging.getLogger("peers-test"))
    with caplog.at_level(logging.INFO, logger="peers-test"):
        for who in (3, None, 5):
            peers.update(_change("alive", who, True))
        # agent 3 and the env server finish: done, then their tokens go (done may go first)
        for who in (3, None):
            peers.update(_change("done", who, True))
            peers.update(_change("done", who, False))
            peers.update(_change("alive", who, False))
        peers.update(_change("alive", 5, False))  # agent 5 dies mid-run
    got = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert got == [("INFO", "agent/3 finished and left"), ("INFO", "env finished and left"),
                   ("WARNING", "agent/5 left (liveliness token gone)")]
    assert peers.env_done_seen and not peers.alive(3) and not peers.env_alive


@pytest.mark.timeout(120)
def test_a_normal_in_memory_run_logs_progress_and_no_warning(tmp_path, caplog):
    """The env-server host and 3 agent hosts on one MemoryNetwork (a thread each), to the end: the env server logs
    its progress line for the first and the last iteration, and nobody logs a WARNING."""
    iterations = 3
    cfg = load_config(None, {"env": {"n_agents": 3}, "params": {**SMALL, "iterations": iterations}})
    with caplog.at_level(logging.INFO, logger="t"):
        run_in_memory(cfg, tmp_path, log_for=lambda name: logging.getLogger(f"t.{name}"), timeout=100)
    warnings = [f"{r.name}: {r.getMessage()}" for r in caplog.records if r.levelno >= logging.WARNING]
    assert warnings == []
    progress = [r.getMessage() for r in caplog.records if r.name == "t.env" and r.getMessage().startswith("iter")]
    assert progress[0].startswith("iteration 1/3: J estimate (horizon 4) ")
    assert progress[-1].startswith("iteration 3/3: J estimate (horizon 4) ")
    assert all(re.fullmatch(r"iteration \d/3: J estimate \(horizon 4\)( -?\d+\.\d{3}){3}(;.*)?", m) for m in progress)
