"""The dashboard's data model (launch.dashboard.RunReader / RunCollection) on run directories written line by line,
its HTTP layer on a loopback port, and `main`'s user errors."""

from __future__ import annotations

import json
import math
import re
import socket
import urllib.error
import urllib.request

import numpy as np
import pytest
from dashboard_synth import LaunchRun, TrainRun, append

from momarl.agent_node.runtime.rundir import JsonlTail
from momarl.launch.dashboard import DashboardConfig, RunCollection, RunReader, layout, main, start_in_thread


def snap(reader: RunReader) -> dict:
    reader.poll()
    return json.loads(json.dumps(reader.snapshot(), allow_nan=False))  # what the page gets


# ----------------------------------------------------------------------------- reading files incrementally
def test_jsonlines_reads_whole_lines_only_and_restarts_on_a_replaced_file(tmp_path):
    p = tmp_path / "x.jsonl"
    tail = JsonlTail(p)
    assert tail.read() == [] and not tail.reset  # not there yet
    p.write_text('{"t": 1}\n{"t": 2')
    assert tail.read() == [{"t": 1}] and not tail.reset  # the second line is still being written
    with open(p, "a") as f:
        f.write(', "x": 5}\nnot json\n')
    assert tail.read() == [{"t": 2, "x": 5}]
    assert tail.bad_lines == 1
    assert tail.read() == []
    tmp = tmp_path / "y.jsonl"
    tmp.write_text('{"t": 9}\n')
    tmp.replace(p)  # as `momarl finalize` replaces metrics.jsonl / faults.jsonl
    assert tail.read() == [{"t": 9}] and tail.reset
    assert tail.read() == [] and not tail.reset


# ----------------------------------------------------------------------------- train runs
def test_train_run_series_grow_with_metrics_and_link_losses_add_up(tmp_path):
    run = TrainRun(tmp_path / "r", n=4, iterations=5, drop=0.2)
    reader = RunReader(run.dir)
    s = snap(reader)
    assert s["kind"] == "train" and s["status"] == "starting"
    assert [a["state"] for a in s["agents"]] == ["running"] * 4 and s["agents"][0]["t"] == 0  # in iteration 1
    drops = {}
    for t in range(1, 4):
        d = {(a, b): int(10 * t + a + 3 * b) for a in range(4) for b in ((a + 1) % 4, (a - 1) % 4)}
        for k, c in d.items():
            drops[k] = drops.get(k, 0) + c
        line = run.iteration(t, d)
        s = snap(reader)
        assert s["series"]["j"]["t"] == list(range(1, t + 1))
        assert s["series"]["j"]["mean"][-1] == line["j_mean"] and s["series"]["j"]["se"][-1] == line["j_se"]
        assert s["series"]["g"]["g_norm"][-1] == line["g_norm"]
        assert s["series"]["g"]["lam_disagreement"][-1] == line["lam_disagreement"]
        assert [a["state"] for a in s["agents"]] == ["running"] * 4 and s["agents"][0]["t"] == t
    links = {(lk["src"], lk["dst"]): lk for lk in s["links"]}
    assert set(links) == set(drops)  # both directions of the 4 ring edges
    for k, c in drops.items():
        assert links[k]["dropped"] == c and links[k]["lost"] == c
        assert links[k]["sent"] == pytest.approx(3 * 804.0 * 4 / 8)  # messages_per_agent * N / directed links
    assert dict(map(tuple, s["lost_per_t"])) == {t: sum(10 * t + a + 3 * b for (a, b) in drops) for t in (1, 2, 3)}
    assert s["graph"]["edges"] == [[0, 1], [0, 3], [1, 2], [2, 3]]
    run.finish()
    s = snap(reader)
    assert s["status"] == "finished" and [a["state"] for a in s["agents"]] == ["done"] * 4
    assert s["summary"]["final_J"] == [-2.0] * 3


def test_nan_in_a_metrics_line_is_sent_as_null(tmp_path):
    run = TrainRun(tmp_path / "r")
    append(run.dir / "metrics.jsonl", {"t": 1, "j_mean": [float("nan"), 1.0, 2.0], "j_se": [0, 0, 0],
                                       "g_norm": float("inf"), "lam_mean": [0.3, 0.3, 0.4], "lam_disagreement": 0})
    s = snap(RunReader(run.dir))
    assert s["series"]["j"]["mean"] == [[None, 1.0, 2.0]] and s["series"]["g"]["g_norm"] == [None]


# ----------------------------------------------------------------------------- multi-process runs
def test_launch_aggregates_equal_the_launchers_merge(tmp_path):
    """g_norm, lam_mean and lam_disagreement per iteration, as launch.record.merge_iteration computes them for
    metrics.jsonl (here from the same synthetic reports, one agent sitting out iteration 3)."""
    from momarl.launch.record import merge_iteration

    run = LaunchRun(tmp_path / "r", n=5, iterations=4)
    run.ready()
    reader = RunReader(run.dir)
    envs = {}
    for t in range(1, 5):
        envs[t] = run.env(t)
        for i in range(5):
            if t == 3 and i == 4:
                run.skipped(i, t, restored_from=2)
            else:
                run.report(i, t)
    s = snap(reader)
    g = s["series"]["g"]
    assert g["t"] == [1, 2, 3, 4]
    for k, t in enumerate(g["t"]):
        rec, _ = merge_iteration(envs[t], [run.reports[t][i] for i in sorted(run.reports[t])])
        assert g["g_norm"][k] == pytest.approx(rec.g_norm, rel=1e-12)
        assert g["lam_mean"][k] == pytest.approx(rec.lam_mean, rel=1e-12)
        assert g["lam_disagreement"][k] == pytest.approx(rec.lam_disagreement, rel=1e-12, abs=1e-15)
    assert g["absent"][2] == [4]
    assert s["series"]["j"]["mean"] == [envs[t]["j_mean"] for t in range(1, 5)]
    assert [a["lam"] for a in s["agents"]] == [run.reports[4][i]["lam"] for i in range(5)]


def test_missed_messages_by_reason_per_iteration_and_zero_for_a_fault_free_run(tmp_path):
    """The agents' missing_by_reason: per iteration [t, drop, late, gone] summed over the agents, the run's totals,
    and per agent; a run whose reports miss nothing shows 0 (and the page's table stays empty)."""
    run = LaunchRun(tmp_path / "r", n=3, iterations=3, graph="line")
    run.ready()
    for t in (1, 2, 3):
        run.env(t)
        for i in range(3):
            run.report(i, t, missing_by={"drop": 2, "late": 1} if (t, i) == (2, 1) else
                       {"gone": 1} if (t, i) == (3, 0) else {})
    s = snap(RunReader(run.dir))
    assert s["missed_per_t"] == [[1, 0, 0, 0], [2, 2, 1, 0], [3, 0, 0, 1]]
    assert s["missed_total"] == {"drop": 2, "late": 1, "gone": 1}
    assert [a["missing_by_reason"] for a in s["agents"]] == [{"drop": 0, "late": 0, "gone": 1},
                                                             {"drop": 2, "late": 1, "gone": 0},
                                                             {"drop": 0, "late": 0, "gone": 0}]
    assert [a["missing_messages"] for a in s["agents"]] == [1, 3, 0]
    clean = LaunchRun(tmp_path / "c", n=3, iterations=2, graph="line")
    for t in (1, 2):
        clean.env(t)
        for i in range(3):
            clean.report(i, t, missing_by={})
    s = snap(RunReader(clean.dir))
    assert s["missed_total"] == {"drop": 0, "late": 0, "gone": 0} and all(a["missing_messages"] == 0
                                                                           for a in s["agents"])


def test_spread_of_the_agents_own_lambda(tmp_path):
    """lam_spread = max_i ||lambda_i - mean_j lambda_j||_1, by hand: lambda = (1, 0, 0), (0, 1, 0), (0, 1, 0)
    -> mean (1/3, 2/3, 0) -> distances 4/3, 2/3, 2/3."""
    run = LaunchRun(tmp_path / "r", n=3, iterations=2, graph="line")
    run.env(1)
    for i, lam in enumerate([[1.0, 0, 0], [0, 1.0, 0], [0, 1.0, 0]]):
        append(run.dir / "agents" / f"agent_{i}.jsonl", {"t": 1, "lam": lam, "lambda_hat": [0.2, 0.3, 0.5],
                                                         "g_sq_norm": 1.0, "messages_sent": 0})
    g = snap(RunReader(run.dir))["series"]["g"]
    assert g["lam_spread"] == [pytest.approx(4 / 3)] and g["lam_disagreement"] == [pytest.approx(0.0, abs=1e-15)]
    assert g["g_norm"] == [pytest.approx(math.sqrt(3))]


def test_agent_states_through_a_crash_and_a_restart(tmp_path):
    run = LaunchRun(tmp_path / "r", n=4, iterations=6, drop=0.1,
                    crashes=[{"agent": 2, "at_iteration": 3, "restart_after_s": 2.0}])
    reader = RunReader(run.dir)

    def states():
        return [a["state"] for a in snap(reader)["agents"]]

    assert states() == ["starting"] * 4
    (run.dir / "logs" / "agent_1.log").write_text("2026 agent-1 INFO ready after 0.04 s (neighbours [0, 2])\n")
    assert states() == ["starting", "ready", "starting", "starting"]
    run.ready()  # every agent is ready: the run is in iteration 1
    assert states() == ["running"] * 4 and [a["t"] for a in snap(reader)["agents"]] == [0] * 4
    run.full_iteration(1, {(0, 1): 5, (1, 0): 7})
    run.full_iteration(2, {(0, 1): 4})
    s = snap(reader)
    assert states() == ["running"] * 4 and [a["t"] for a in s["agents"]] == [2] * 4
    run.crash(2, 3)
    s = snap(reader)
    assert s["agents"][2]["state"] == "crashed" and s["agents"][2]["crashes"] == 1
    assert [e["kind"] for e in s["timeline"]] == ["crash"] and s["timeline"][0]["agent"] == 2
    run.full_iteration(3, absent=(2,))
    run.env(4)
    run.restart(2, 5)
    assert states()[2] == "restarted"
    run.skipped(2, 3, restored_from=2)
    run.skipped(2, 4, restored_from=2)
    s = snap(reader)
    assert s["agents"][2]["state"] == "sitting_out" and s["agents"][2]["restarts"] == 1
    assert s["agents"][2]["sat_out"] == [3, 4]
    assert any(e["kind"] == "sat_out" and (e["t"], e["t_end"]) == (3, 4) for e in s["timeline"])
    assert s["series"]["g"]["t"] == [1, 2, 3]  # iteration 3 without agent 2 (crashed); 4 waits for the others
    for i in (0, 1, 3):
        run.report(i, 4)
    for t in (5, 6):
        run.full_iteration(t)
    s = snap(reader)
    assert s["agents"][2]["state"] == "running" and s["agents"][2]["t"] == 6
    assert s["series"]["g"]["t"] == list(range(1, 7)) and s["series"]["g"]["absent"][3] == [2]
    links = {(lk["src"], lk["dst"]): lk for lk in s["links"]}
    assert links[(0, 1)]["dropped"] == 9 and links[(1, 0)]["dropped"] == 7 and links[(2, 3)]["lost"] == 0
    assert links[(0, 1)]["sent"] == pytest.approx(6 * 804 / 2)  # the sender's reports / its degree
    assert links[(2, 1)]["sent"] == pytest.approx(4 * 804 / 2)  # agent 2 took part in 4 iterations
    run.env_done()
    assert snap(reader)["status"] == "running"  # the agents still run the consensus of the last iteration
    for i in range(4):
        run.agent_done(i)
    s = snap(reader)
    assert s["status"] == "finalizing" and states() == ["done"] * 4
    run.finish()
    assert snap(reader)["status"] == "finished"


def test_agent_crashed_for_good_is_lost_at_the_end(tmp_path):
    run = LaunchRun(tmp_path / "r", n=3, iterations=3)
    run.ready()
    run.full_iteration(1)
    run.crash(1, 2, restart_after_s=None)
    s = snap(RunReader(run.dir))
    assert s["agents"][1]["state"] == "crashed"
    assert "not restarted" in s["timeline"][0]["text"]
    run.agent_done(1, lost=True)
    assert snap(RunReader(run.dir))["agents"][1]["state"] == "lost"


def test_compose_run_restart_and_a_silent_agent_without_launcher_events(tmp_path):
    run = LaunchRun(tmp_path / "r", n=4, iterations=8, compose=True)
    reader = RunReader(run.dir)
    assert snap(reader)["kind"] == "compose"
    run.ready()
    for t in (1, 2):
        run.full_iteration(t)
    run.skipped(3, 3, restored_from=2)  # a container restarted by docker: its own lines say so
    for t in (3, 4, 5):
        run.full_iteration(t, absent=(1, 3))
    s = snap(reader)
    a1, a3 = s["agents"][1], s["agents"][3]
    assert a3["state"] == "sitting_out" and a3["restarts"] == 1
    assert a1["state"] == "silent"  # the env server went on 3 iterations without its report
    # iteration 3 is complete (agent 1 silent, agent 3 sat it out); 4 waits for agent 3 until the env is at 6
    assert s["series"]["g"]["t"] == [1, 2, 3]
    run.env(6)
    assert snap(reader)["series"]["g"]["t"] == [1, 2, 3, 4]


def test_fault_override_events_from_the_agents_files_once(tmp_path):
    run = LaunchRun(tmp_path / "r", n=3, iterations=4, compose=True)
    for i in range(3):
        append(run.dir / "agents" / f"faults_{i}.jsonl", {"t": 3, "agent": i, "event": "fault_override",
                                                          "version": 1, "faults": {"links": {"drop": 0.5}}})
    s = snap(RunReader(run.dir))
    ovs = [e for e in s["timeline"] if e["kind"] == "fault_override"]
    assert len(ovs) == 1 and ovs[0]["t"] == 3 and "0.5" in ovs[0]["text"]


# ----------------------------------------------------------------------------- graph drawing
@pytest.mark.parametrize("kind,n", [("ring", 7), ("grid", 10), ("line", 5), ("complete", 4)])
def test_graph_from_the_config_matches_coordinator_free(tmp_path, kind, n):
    from momarl.coordinator_free.graph import build_graph

    run = LaunchRun(tmp_path / "r", n=n, graph=kind)
    s = snap(RunReader(run.dir))
    assert s["graph"]["edges"] == [list(e) for e in build_graph(kind, n).edges]
    assert len(s["graph"]["nodes"]) == n and len(s["agents"]) == n
    pos = [(p["x"], p["y"]) for p in s["graph"]["nodes"]]
    assert len(set(pos)) == n and all(0 <= x <= 1 and 0 <= y <= 1 for x, y in pos)


def test_random_geometric_layout_is_the_graphs_own_points():
    """Edges of coordinator_free's random geometric graph are exactly the pairs within radius in the drawing."""
    from momarl.coordinator_free.graph import random_geometric

    g = random_geometric(30, 0.35, seed=4)
    pos = np.array(layout("random_geometric", 30, g.edges, {"graph_seed": 4}))
    d = np.linalg.norm(pos[:, None] - pos[None, :], axis=2)
    near = {(i, j) for i in range(30) for j in range(i + 1, 30) if d[i, j] <= 0.35}
    assert near == set(g.edges)


def test_edges_file_graph_is_read_from_the_run_directory(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "edges.txt").write_text("0 1\n1 2\n2 3\n1 3\n")
    run = LaunchRun(tmp_path / "r", n=4, graph="edges", edges_file="/elsewhere/edges.txt", compose=True)
    s = snap(RunReader(run.dir))
    assert s["graph"]["edges"] == [[0, 1], [1, 2], [1, 3], [2, 3]]


# ----------------------------------------------------------------------------- a folder of runs
def test_folder_of_runs_follows_runs_that_start_later(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    coll = RunCollection([runs])
    assert coll.state()["run"]["config"] is None  # nothing yet: the folder itself, waiting
    TrainRun(runs / "a")
    coll.poll(force=True)
    LaunchRun(runs / "b")
    coll.poll(force=True)
    st = coll.state(1)
    assert [r["name"] for r in st["runs"]] == ["a", "b"] and st["run"]["kind"] == "launch"


# ----------------------------------------------------------------------------- HTTP layer and main
def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, b""


def test_http_serves_the_page_and_the_state_on_loopback(tmp_path):
    run = TrainRun(tmp_path / "r", n=4, iterations=3)
    run.iteration(1)
    srv = start_in_thread(DashboardConfig(run_dirs=[run.dir], port=0))
    try:
        assert srv.url.startswith("http://127.0.0.1:")
        code, page = _get(srv.url)
        assert code == 200 and b"<svg" in page
        text = page.decode()
        # offline: no external script, style sheet or font; the only URL is the SVG namespace
        assert "<script src" not in text and "<link" not in text and "@import" not in text
        assert {u for u in re.findall(r"https?://[^\"' )]+", text)} == {"http://www.w3.org/2000/svg"}
        code, body = _get(srv.url + "api/state?run=0")
        st = json.loads(body)
        assert code == 200 and st["run"]["series"]["j"]["t"] == [1] and len(st["run"]["agents"]) == 4
        run.iteration(2)
        srv.collection.poll(force=True)
        assert json.loads(_get(srv.url + "api/state")[1])["run"]["series"]["j"]["t"] == [1, 2]
        assert _get(srv.url + "run/config.json")[0] == 404  # no file from the run directories is served
    finally:
        srv.close()


def test_main_missing_run_directory_is_one_line_exit_2(tmp_path, capsys):
    assert main(DashboardConfig(run_dirs=[tmp_path / "nope"], port=0)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no run directory" in err and "Traceback" not in err


def test_main_busy_port_is_one_line_exit_2(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(DashboardConfig(run_dirs=[tmp_path], port=port)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"port {port}" in err and "in use" in err


def test_add_flags_defaults_bind_loopback(tmp_path):
    import argparse

    from momarl.launch.dashboard import add_flags, config_from_args

    p = argparse.ArgumentParser()
    add_flags(p)
    cfg = config_from_args(p.parse_args([str(tmp_path), str(tmp_path / "x"), "--port", "0"]))
    assert cfg.host == "127.0.0.1" and cfg.port == 0 and len(cfg.run_dirs) == 2


def test_start_before_the_run_directory_exists_then_add_it(tmp_path):
    """`momarl launch --dashboard`: bind first (a busy port fails before any file is written), add the run later."""
    srv = start_in_thread(DashboardConfig(run_dirs=[], port=0))
    try:
        st = json.loads(_get(srv.url + "api/state")[1])
        assert st["runs"] == [] and st["run"] is None
        run = LaunchRun(tmp_path / "r", n=3, iterations=2)
        srv.add_run(run.dir)
        run.ready()
        run.full_iteration(1)
        st = json.loads(_get(srv.url + "api/state")[1])
        assert [r["name"] for r in st["runs"]] == ["r"] and st["run"]["series"]["j"]["t"] == [1]
    finally:
        srv.close()
