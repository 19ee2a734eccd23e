"""A process of a `momarl launch` run dies: the launcher ends the others, names it, exits non-zero."""

from __future__ import annotations

import os
import re
import signal

import pytest
from conftest import LaunchedRun, pid_alive, wait_for

pytestmark = [pytest.mark.zenoh, pytest.mark.timeout(120)]

LONG = ["--agents", "4", "--iterations", "400", "--no-progress", "--eval-episodes", "5"]


def small_toml(tmp_path):
    p = tmp_path / "small.toml"
    p.write_text("[params]\nhorizon = 4\nactor_episodes = 3\ncritic_episodes = 3\nconsensus_rounds = 10\n"
                 "k_lambda = 3\n")
    return p


def start(tmp_path, name):
    out = tmp_path / "runs"
    return LaunchedRun([*LONG, "--config", str(small_toml(tmp_path)), "--out", str(out), "--run-name", name],
                       out / name)


def assert_all_gone(pids: dict, within: float = 10.0) -> None:
    wait_for(lambda: not any(pid_alive(p) for p in pids.values()), within,
             "every process of the run to be gone: " + str({n: p for n, p in pids.items() if pid_alive(p)}))


@pytest.mark.parametrize("victim", ["agent_2", "env_server"])
def test_killing_a_process_ends_the_run_and_names_it(tmp_path, victim):
    with start(tmp_path, victim) as run:
        run.wait_ready(60)
        run.wait_iterations(2, 60)
        pids = run.pids()
        assert len(pids) == 5 and all(pid_alive(p) for p in pids.values())
        os.kill(pids[victim], signal.SIGKILL)
        rc = run.wait(timeout=20)  # a bound on a hang only: the message below says the launcher saw the kill
        out = run.output()
    assert rc != 0
    assert f"{victim} (pid {pids[victim]}) was killed by SIGKILL" in out, out
    assert_all_gone(pids)


def test_ctrl_c_ends_every_process(tmp_path):
    with start(tmp_path, "sigint") as run:
        run.wait_ready(60)
        run.wait_iterations(1, 60)
        pids = run.pids()
        assert len(pids) == 5 and all(pid_alive(p) for p in pids.values())  # (else "all gone" proves nothing)
        os.kill(run.proc.pid, signal.SIGINT)
        rc = run.wait(timeout=20)
        out = run.output()
    assert rc == 130, out
    assert "interrupted" in out
    assert_all_gone(pids)


def test_children_exit_when_the_launcher_is_killed(tmp_path):
    """Even a SIGKILLed launcher (no clean-up at all) leaves no orphans: each child watches its parent."""
    with start(tmp_path, "orphans") as run:
        run.wait_ready(60)
        pids = run.pids()
        assert len(pids) == 5 and all(pid_alive(p) for p in pids.values())
        os.kill(run.proc.pid, signal.SIGKILL)
        run.wait(timeout=10)
        # do not let LaunchedRun's clean-up do the work: check before leaving the block
        assert_all_gone(pids, within=10.0)


@pytest.mark.parametrize("default_schedule", [False, True], ids=["lockstep", "default"])
def test_frozen_agent_makes_the_others_use_their_deadlines(tmp_path, default_schedule):
    """SIGSTOP an agent for a while: its neighbours close rounds at the deadline (stale values, counted), the
    env server steps with the default action for it, and once resumed it catches up; the run completes. With the
    default (adaptive) schedule and no injected faults, the crash bound (--neighbour-timeout) ends the wait: a
    loss that is not injected is counted as late."""
    out = tmp_path / "runs"
    args = ["--agents", "4", "--iterations", "60", "--no-progress", "--eval-episodes", "5", "--config",
            str(small_toml(tmp_path)), "--out", str(out), "--run-name", "frozen", "--neighbour-timeout", "0.1",
            "--env-step-timeout", "0.3"]
    with LaunchedRun(args, out / "frozen", launcher_default=default_schedule) as run:
        run.wait_ready(60)
        run.wait_iterations(2, 60)
        pid = run.pids()["agent_2"]
        os.kill(pid, signal.SIGSTOP)
        try:
            k = (out / "frozen" / "env_metrics.jsonl").read_bytes().count(b"\n")
            run.wait_iterations(k + 1, 30)  # the others go on without it
        finally:
            os.kill(pid, signal.SIGCONT)
        rc = run.wait(timeout=90)
        assert rc == 0, run.output()
    import json

    net = [json.loads(x) for x in (out / "frozen" / "net_metrics.jsonl").read_text().splitlines()]
    assert sum(r["round_deadline_misses"] for r in net) > 0
    assert sum(r["missing_actions"] for r in net) > 0
    assert sum(r["stale"] for r in net) > 0  # what agent 2 sent late was dropped as stale
    missed = {k: sum(r["missing_by_reason"][k] for r in net) for k in ("drop", "late", "gone")}
    assert missed["late"] > 0 and missed["drop"] == 0, missed
    assert sum(missed.values()) == sum(r["missing_messages"] for r in net)


def test_a_process_that_never_exits_after_the_run_finished_is_stopped_at_the_finish_deadline(tmp_path):
    """An agent stopped for good (SIGSTOP) while the others finish: the launcher does not wait for it forever; once
    the first process has finished, the rest get deadlines.finish_timeout_s, then the launcher names them, ends
    them and fails."""
    out = tmp_path / "runs"
    args = ["--agents", "4", "--iterations", "6", "--no-progress", "--eval-episodes", "5", "--config",
            str(small_toml(tmp_path)), "--out", str(out), "--run-name", "stuck", "--neighbour-timeout", "0.1",
            "--env-step-timeout", "0.3", "--finish-timeout", "2"]
    with LaunchedRun(args, out / "stuck") as run:
        run.wait_ready(60)
        run.wait_iterations(1, 60)
        pids = run.pids()
        assert len(pids) == 5 and all(pid_alive(p) for p in pids.values())
        os.kill(pids["agent_2"], signal.SIGSTOP)
        rc = run.wait(timeout=100)
        text = run.output()
    assert rc != 0, text
    # a neighbour of agent 2 may still be closing its session then (its link to the stopped process takes ~10 s)
    named = re.search(r"error: ([a-z_0-9, ]+) still running 2 s after the first process finished the run "
                      r"\(deadlines.finish_timeout_s\)", text)
    assert named and "agent_2" in named[1].split(", ") and set(named[1].split(", ")) <= {"agent_1", "agent_2",
                                                                                         "agent_3"}, text
    assert (out / "stuck" / "env_metrics.jsonl").read_bytes().count(b"\n") == 6  # the others did finish
    assert_all_gone(pids)
