"""The agents' fault files read once (launch.rundata.AgentFaultFiles) by both of their users: the launcher's
faults.jsonl (launch.supervise.FaultHistory) and the dashboard's model (launch.rundata.RunData)."""

from __future__ import annotations

import json

from momarl.agent_node.runtime.rundir import RunDir
from momarl.launch.rundata import AgentFaultFiles, RunData
from momarl.launch.supervise import KINDS, FaultHistory, write_fault_history


def _tally(t: int, agent: int, dropped: int) -> dict:
    return {"t": t, "agent": agent, "dropped": [[agent, 1 - agent, dropped]]}


def _override(t: int, agent: int, version: int) -> dict:
    return {"t": t, "agent": agent, "event": "fault_override", "version": version, "faults": {"links": {"drop": 0.5}}}


def _append(path, *recs) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        for r in recs:
            f.write(json.dumps(r) + "\n")


def _lines(path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_one_line_per_iteration_and_override_with_the_agents_that_applied_it(tmp_path):
    files = RunDir(tmp_path)
    # agent 0 applied override 1 at t = 2, agent 1 at t = 3 (its t = 2 had passed): two events, one per iteration
    _append(files.agent_faults(0), _tally(1, 0, 3), _override(2, 0, 1), _tally(2, 0, 5))
    _append(files.agent_faults(1), _tally(1, 1, 4), _tally(2, 1, 6), _override(3, 1, 1), _tally(3, 1, 7))
    reader = AgentFaultFiles(files, 2)
    assert reader.poll() and not reader.poll()
    assert reader.iterations() == {1, 2, 3}
    assert sorted(reader.overrides) == [(2, 1), (3, 1)]
    h = FaultHistory(tmp_path, 2)
    h.iterations_done([1, 2])
    _append(files.agent_faults(0), _override(2, 0, 1))  # a repeated line changes nothing
    h.close()
    lines = _lines(files.faults)
    assert lines == [
        {"t": 1, **_merged([[0, 1, 3], [1, 0, 4]])},
        {"t": 2, "event": "fault_override", "version": 1, "faults": {"links": {"drop": 0.5}}, "agents": [0]},
        {"t": 2, **_merged([[0, 1, 5], [1, 0, 6]])},
        {"t": 3, "event": "fault_override", "version": 1, "faults": {"links": {"drop": 0.5}}, "agents": [1]},
        {"t": 3, **_merged([[1, 0, 7]])},
    ]


def _merged(dropped: list[list[int]]) -> dict:
    return {k: (sorted(dropped) if k == "dropped" else []) for k in KINDS}


def test_a_late_line_is_written_at_the_end_and_a_resumed_run_skips_what_it_has(tmp_path):
    files = RunDir(tmp_path)
    _append(files.agent_faults(0), _tally(1, 0, 1), _tally(2, 0, 2), _tally(3, 0, 3))
    h = FaultHistory(tmp_path, 2, resumed_through=1)
    h.iterations_done([1, 2])
    _append(files.agent_faults(1), _tally(2, 1, 9))  # agent 1's line of t = 2 after t = 2 was written
    h.close()
    assert [(r["t"], r["dropped"]) for r in _lines(files.faults)] == [(2, [[0, 1, 2]]), (2, [[1, 0, 9]]),
                                                                      (3, [[0, 1, 3]])]


def test_finalize_and_the_dashboard_read_the_same_events(tmp_path):
    files = RunDir(tmp_path)
    files.run_config.write_text(json.dumps({"env": {"n_agents": 2, "graph": "ring"}, "params": {"iterations": 3}}))
    _append(files.agent_faults(0), _override(2, 0, 1), _tally(2, 0, 1))
    _append(files.agent_faults(1), _override(2, 1, 1), _tally(2, 1, 1))
    data = RunData(tmp_path)
    data.poll()
    assert data.events() == [{"t": 2, "event": "fault_override", "version": 1, "faults": {"links": {"drop": 0.5}},
                              "agents": [0, 1]}]
    assert sorted(data.tallies()) == [2] and len(data.tallies()[2]) == 2
    assert write_fault_history(tmp_path, 2)
    assert [r for r in _lines(files.faults) if "event" in r] == data.events()
