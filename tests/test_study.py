"""`momarl study`: the study file parser (every bad input: one line naming the place, exit 2, nothing started),
cell naming, the aggregation against hand-computed values, resume after a killed study, a failed cell, and a
launched two-cell study end to end."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from momarl.agent_node.runtime.config import UserError
from momarl.agent_node.runtime.rundir import RunDir, atomic_write_json
from momarl.launch.cli import main
from momarl.launch.study import Runner, RunnerOptions, StudyDir, cells_of, load_study, parse_study, study_lock
from momarl.launch.study_report import aggregate, collect, csv_text, summary_md, write_report

TINY = ("[base.env]\nn_agents = 3\n[base.params]\niterations = 2\nhorizon = 5\nactor_episodes = 2\n"
        "critic_episodes = 2\nconsensus_rounds = 3\nk_lambda = 2\n")


def _study(tmp_path: Path, body: str, head: str = 'name = "t"\nseeds = [0]\neval_episodes = 20\n') -> Path:
    p = tmp_path / "s.toml"
    p.write_text(head + TINY + body)
    return p


@pytest.mark.parametrize("head,body,place,what", [
    ('name = "t"\nseeds = [0]\nseed = 1\n', '[[condition]]\nname = "a"\n', "s.toml", "unknown field 'seed'"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\ncolour = 1\n', "[[condition]] 1 ('a')", "unknown field 'colour'"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\nparams = { kappaa = 2 }\n', "[[condition]] 1 ('a')", "kappaa"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\n[[condition]]\nname = "b"\nfaults = { links = { drop = 2.0 } }\n',
     "[[condition]] 2 ('b')", "faults.links.drop"),
    ('seeds = [0]\nbaseline = "c"\n', '[[condition]]\nname = "a"\n', "s.toml", "baseline 'c' is not a condition"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\n[[condition]]\nname = "a"\n', "s.toml", "'a' is given twice"),
    ('seeds = [0]\n', '[[condition]]\nname = "k"\nparams = { kappa = [1, 1] }\n', "s.toml", "'k-1' is given twice"),
    ('seeds = [0, 0]\n', '[[condition]]\nname = "a"\n', "s.toml", "twice"),
    ('seeds = 3\n', '[[condition]]\nname = "a"\n', "s.toml", "list of seeds"),
    ('seeds = [0]\n', '', "s.toml", "no [[condition]]"),
    ('seeds = [0]\n', '[[condition]]\nparams = { kappa = 2 }\n', "[[condition]] 1", "needs a name"),
    ('seeds = [0]\n', '[[condition]]\nname = "a b"\n', "[[condition]] 1 ('a b')", "letters, digits"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\nlaunch = { round_schedul = "lockstep" }\n', "[[condition]] 1",
     "unknown launch option 'round_schedul'"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\nlaunch = { round_schedule = "fast" }\n', "[[condition]] 1",
     "launch.round_schedule"),
    ('seeds = [0]\nengine = "launch"\n', '[[condition]]\nname = "a"\nalgorithm = "centralized"\n', "[[condition]] 1",
     "distributed only"),
    ('seeds = [0]\nengine = "docker"\n', '[[condition]]\nname = "a"\n', "s.toml", "engine must be one of"),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\nfaults = { crashes = [{ agent = 0, at_iteration = 1 }] }\n',
     "[[condition]] 1", "engine = \"launch\""),
    ('seeds = [0]\n', '[[condition]]\nname = "a"\nenv = { graph = "edges", edges_file = "nope.txt" }\n',
     "[[condition]] 1", "edges_file"),
    ('seeds = [0]\nengine = "launch"\n', '[[condition]]\nname = "a"\nfaults = { crashes = [{ at_iteration = 2 }] }\n',
     "[[condition]] 1", "needs agent"),
    ('seeds = [0]\nengine = "launch"\n', '[[condition]]\nname = "a"\nfaults = { crashes = [{ process = "env_server", '
     'at_iteration = 2, restart_after_s = "never" }] }\n', "[[condition]] 1", "must be restarted"),
])
def test_bad_study_files_are_one_line_naming_the_place(tmp_path, capsys, head, body, place, what):
    path = _study(tmp_path, body, head)
    with pytest.raises(UserError) as e:
        load_study(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(path)) and place in msg and what in msg, msg
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    if "unknown field 'seed'" in what:  # once: --report-only of a folder without a study
        good = _study(tmp_path, '[[condition]]\nname = "a"\n')
        assert main(["study", str(good), "--out", str(out), "--report-only"]) == 2 and not out.exists()
    assert err.count("\n") == 0 and what in err and not out.exists()  # before any cell starts: nothing written


def test_lists_expand_into_named_conditions_and_cells_are_run_directories(tmp_path):
    path = _study(tmp_path, '[[condition]]\nname = "free"\n[[condition]]\nname = "drop"\n'
                            'faults = { links = { drop = [0.1, 0.3] } }\n[[condition]]\nname = "grid"\n'
                            'params = { kappa = [1, 2] }\nengine = ["train", "launch"]\n'
                            '[[condition]]\nname = "lam"\n'
                            'params = { lambda_init = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] }\n'
                            '[[condition]]\nname = "bon"\nenv = { bonuses = [1.0, 1.0, 1.0] }\n',
                  head='name = "t"\nseeds = [3, 4]\n')
    study = load_study(path)
    names = [c.name for c in study.conditions]
    assert names == ["free", "drop-0.1", "drop-0.3", "grid-kappa1-enginetrain", "grid-kappa1-enginelaunch",
                     "grid-kappa2-enginetrain", "grid-kappa2-enginelaunch", "lam-1_0_0", "lam-0_1_0", "bon"]
    assert study.baseline == "free" and study.condition("grid-kappa2-enginelaunch").engine == "launch"
    cells = cells_of(study, tmp_path / "out")
    assert [c.name for c in cells[:3]] == ["free-s3", "drop-0.1-s3", "drop-0.3-s3"]  # seed by seed, baseline first
    assert [c.name for c in cells[10:12]] == ["free-s4", "drop-0.1-s4"] and len(cells) == 20
    c = cells[1]
    assert c.config.run_dir() == tmp_path / "out" / "runs" / "drop-0.1-s3"
    assert c.config.seed == 3 and c.config.faults.seed == 3 and c.config.faults.links.drop == 0.1  # follows the seed
    assert c.cost == 1 and next(x for x in cells if x.engine == "launch").cost == 4  # N + 1 processes
    assert c.config.env.n_agents == 3 and c.config.params.horizon == 5  # the base tables, merged field by field


def _fake_cell(root: Path, name: str, j: list[float], lam: float = 0.01, lost: int = 0, wall: float = 1.0) -> None:
    files = RunDir(root / "runs" / name)
    files.root.mkdir(parents=True)
    atomic_write_json(files.summary, {"final_J": j, "final_J_se": [0.01] * len(j), "wall_time_s": 2 * wall,
                                      "wall_time_per_iteration_s": wall})
    recs = [{"t": t, "j_mean": j, "j_se": [0.0] * 3, "g_norm": 1.0, "lam_disagreement": lam,
             "lam_spread": lam * t / 100, "messages_lost": lost, "values_missing": lost + 1} for t in (1, 2)]
    files.metrics.write_text("".join(json.dumps(r) + "\n" for r in recs))


def test_aggregation_against_hand_computed_values(tmp_path):
    """Three seeds, two conditions, numbers chosen by hand; t_{0.975, 2} = 4.302652729911275 from a table."""
    study = parse_study({"name": "h", "seeds": [0, 1, 2], "base": {"env": {"n_agents": 5}},
                         "condition": [{"name": "base"}, {"name": "other", "params": {"kappa": 2}}]}, "h.toml")
    base = {0: [-1.0, -2.0, -3.0], 1: [-1.2, -2.2, -3.2], 2: [-0.8, -1.8, -2.8]}
    other = {0: [-1.1, -2.0, -2.9], 1: [-1.0, -2.4, -3.2]}  # seed 2 missing: a failed cell
    for s, j in base.items():
        _fake_cell(tmp_path, f"base-s{s}", j, lost=s)
    for s, j in other.items():
        _fake_cell(tmp_path, f"other-s{s}", j)
    rows = collect(study, tmp_path, exact=False)
    assert [r["status"] for r in rows] == ["done"] * 5 + ["pending"]
    assert [(r["condition"], r["seed"]) for r in rows] == [("base", 0), ("base", 1), ("base", 2), ("other", 0),
                                                           ("other", 1), ("other", 2)]  # condition by condition
    rep = aggregate(study, rows)
    b, o = rep["conditions"]["base"], rep["conditions"]["other"]
    t2 = 4.302652729911275
    assert b["seeds"] == [0, 1, 2] and o["seeds"] == [0, 1]
    assert np.allclose(b["J_mean"], [-1.0, -2.0, -3.0])
    assert np.allclose(b["J_ci95"], [t2 * 0.2 / math.sqrt(3)] * 3)  # sd of (-1, -1.2, -0.8) = 0.2
    assert math.isclose(b["mean_objective"]["mean"], -2.0) and math.isclose(b["worst_objective"]["mean"], -3.0)
    assert math.isclose(b["messages_lost"]["mean"], 2 * 1.0) and math.isclose(b["values_missing"]["mean"], 2 * 2.0)
    assert math.isclose(b["lam_disagreement"]["mean"], 0.01) and math.isclose(b["s_per_iteration"]["mean"], 1.0)
    assert math.isclose(b["lam_spread"]["mean"], 0.0002)  # of the last line (t = 2): 0.01 * 2 / 100
    # the end points of `base`: (-0.8, -1.8, -2.8) dominates the others; reference = stay forever (-5, -5, -5)
    ref = np.array(b["reference_point"])
    assert np.allclose(ref, [-5.0, -5.0, -5.0])
    assert math.isclose(b["hypervolume"], float(np.prod(np.array([-0.8, -1.8, -2.8]) - ref)))
    v = o["vs_baseline"]
    assert v["paired_seeds"] == [0, 1]
    d1 = np.array([-1.1 - -1.0, -1.0 - -1.2])  # J1 differences on the paired seeds: -0.1, +0.2
    t1 = 12.706204736174707  # t_{0.975, 1}
    assert math.isclose(v["J_diff"][0], d1.mean()) and math.isclose(v["J_diff_ci95"][0], t1 * d1.std(ddof=1) / 2 ** .5)
    assert math.isclose(v["J_diff_pct"][0], 100 * d1.mean() / 1.1)  # baseline mean on seeds 0, 1: -1.1
    mo = np.array([np.mean(other[s]) - np.mean(base[s]) for s in (0, 1)])
    assert math.isclose(v["mean_objective_diff"], mo.mean())
    assert math.isclose(v["mean_objective_diff_ci95"], t1 * mo.std(ddof=1) / 2 ** .5)
    # paired seeds for 5 %: ((1.96 + 0.8416) sd / (0.05 |mean of the baseline|))^2
    need = math.ceil((2.8015852185 * d1.std(ddof=1) / (0.05 * 1.1)) ** 2)
    assert v["J_seeds_for_5pct"][0] == need and v["J_resolved"][0] is False
    text = csv_text(rows)
    head = text.splitlines()[0].split(",")
    assert head[:7] == ["condition", "seed", "status", "run_dir", "J1", "J2", "J3"]
    assert "J1_exact" not in head and head[-2:] == ["messages_lost", "values_missing"]
    assert text.splitlines()[1].split(",")[4] == "-1.0" and text.splitlines()[-1].split(",")[2] == "pending"


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _alive(pid: int) -> bool:
    """pid exists and is not a zombie (a zombie of a dead fork server is reaped by init)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@pytest.mark.slow
def test_resume_after_a_killed_study(tmp_path):
    """Killed while cell b runs: a done is not run again, b continues from its checkpoint to the theta of an
    uninterrupted run; a changed study file is refused, a new condition just runs."""
    body = '[[condition]]\nname = "a"\n[[condition]]\nname = "b"\nparams = { iterations = 40 }\n'
    path = _study(tmp_path, body)
    out = tmp_path / "out"
    d = StudyDir(out)
    proc = subprocess.Popen([sys.executable, "-m", "momarl.launch.cli", "study", str(path), "--out", str(out),
                             "--workers",
                             "1", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        _wait(lambda: RunDir(d.run_dir("b-s0")).progress() >= 3, 120, "cell b's third iteration")
        assert RunDir(d.run_dir("a-s0")).summary.exists() and not RunDir(d.run_dir("b-s0")).summary.exists()
        with pytest.raises(UserError, match="being run by another momarl study"), study_lock(d):
            pass  # one runner per folder (what `momarl study` takes first)
        cell_pid = json.loads(d.state.read_text())["cells"]["b-s0"]["pid"]
        assert os.getpgid(cell_pid) == cell_pid != proc.pid  # the cell runs in its own session
        os.killpg(proc.pid, signal.SIGTERM)  # as Ctrl-C: the runner ends its cells
        proc.wait(timeout=60)
        _wait(lambda: not _alive(cell_pid), 30, "the cell's process to end")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130
    assert json.loads(d.state.read_text())["cells"]["b-s0"]["state"] == "interrupted"
    a_summary = RunDir(d.run_dir("a-s0")).summary.read_bytes()
    assert main(["study", str(path), "--out", str(out), "--no-progress"]) == 0
    assert RunDir(d.run_dir("a-s0")).summary.read_bytes() == a_summary  # not run again
    state = json.loads(d.state.read_text())["cells"]
    assert state["b-s0"]["state"] == "done" and state["b-s0"]["resumed"] is True
    # the uninterrupted reference: the same cell config through `momarl train`
    from momarl.launch.run import train

    cell = next(c for c in cells_of(load_study(path), out) if c.name == "b-s0")
    ref = train(cell.config.model_copy(update={"out": tmp_path / "ref"}), eval_episodes=20, log=lambda *a: None)
    with np.load(RunDir(d.run_dir("b-s0")).policy) as x, np.load(Path(ref["run_dir"]) / "policy.npz") as y:
        assert np.array_equal(x["theta"], y["theta"])
    rep = json.loads((out / "study.json").read_text())
    assert rep["conditions"]["b"]["seeds"] == [0] and rep["cells"]["done"] == 2
    # a changed study file: refused in one line, nothing run
    path.write_text(path.read_text().replace("iterations = 40", "iterations = 41"))
    assert main(["study", str(path), "--out", str(out), "--no-progress"]) == 2
    path.write_text(path.read_text().replace("iterations = 41", "iterations = 40") + '[[condition]]\nname = "c"\n')
    assert main(["study", str(path), "--out", str(out), "--no-progress"]) == 0
    assert RunDir(d.run_dir("c-s0")).summary.exists() and RunDir(d.run_dir("a-s0")).summary.read_bytes() == a_summary


def test_a_failed_cell_is_recorded_and_the_others_go_on(tmp_path, capsys):
    edges = tmp_path / "edges.txt"
    edges.write_text("0 1\n1 2\n")
    path = _study(tmp_path, f'[[condition]]\nname = "ok"\n[[condition]]\nname = "bad"\n'
                            f'env = {{ graph = "edges", edges_file = "{edges}" }}\n')
    study = load_study(path)
    edges.unlink()  # gone after the check: the cell fails at its start
    out = tmp_path / "out"
    counts = Runner(study, RunnerOptions(out=out, workers=2, progress=False, log=lambda s: None)).run()
    assert counts["done"] == 1 and counts["failed"] == 1
    st = json.loads(StudyDir(out).state.read_text())["cells"]["bad-s0"]
    assert st["state"] == "failed" and "edges_file" in st["log_tail"]
    rep = write_report(study, out)
    assert rep["cells"] == {"done": 1, "failed": 1, "running": 0, "pending": 0, "interrupted": 0}
    assert "edges_file" in (out / "summary.md").read_text()
    # the dashboard of the study folder: its cells with their state, the runs, the report's plots
    import urllib.request

    from momarl.launch.dashboard import DashboardServer, RunCollection

    server = DashboardServer(RunCollection([out]), port=0).start()
    try:
        with urllib.request.urlopen(server.url + "api/state", timeout=10) as r:
            state = json.loads(r.read())
        with urllib.request.urlopen(server.url + "study/0/comparison.png", timeout=10) as r:
            assert r.read()[:8] == b"\x89PNG\r\n\x1a\n"
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(server.url + "study/0/state.json", timeout=10)
    finally:
        server.close()
    cells = {c["name"]: c for c in state["studies"][0]["cells"]}
    assert cells["ok-s0"]["state"] == "done" and cells["bad-s0"]["state"] == "failed"
    assert "edges_file" in cells["bad-s0"]["log_tail"] and [r["name"] for r in state["runs"]] == ["ok-s0"]


@pytest.mark.zenoh
def test_a_launched_study_end_to_end(tmp_path):
    """train vs launch --round-schedule lockstep of one seed, and launched with the env server killed (SIGKILL) at
    iteration 2 and restarted: the same theta, so every paired difference is 0."""
    path = _study(tmp_path, '[[condition]]\nname = "train"\n[[condition]]\nname = "launched"\nengine = "launch"\n'
                            'launch = { round_schedule = "lockstep" }\n[[condition]]\nname = "env-crash"\n'
                            'engine = "launch"\nlaunch = { round_schedule = "lockstep" }\nfaults = { crashes = '
                            '[{ process = "env_server", at_iteration = 2, restart_after_s = 0.2 }] }\n',
                  head='name = "l"\nseeds = [1]\neval_episodes = 20\n')
    out = tmp_path / "out"
    assert main(["study", str(path), "--out", str(out), "--no-progress"]) == 0
    d = StudyDir(out)
    assert RunDir(d.run_dir("launched-s1")).run_config.exists()  # a launched run directory
    for name in ("launched-s1", "env-crash-s1"):
        with np.load(RunDir(d.run_dir(name)).policy) as x, np.load(RunDir(d.run_dir("train-s1")).policy) as y:
            assert np.array_equal(x["theta"], y["theta"]), name
    events = [json.loads(x) for x in RunDir(d.run_dir("env-crash-s1")).faults.read_text().splitlines()]
    assert any(e.get("event") == "crash" and e.get("process") == "env_server" and e["scheduled"] for e in events)
    rep = json.loads((out / "study.json").read_text())
    for name in ("launched", "env-crash"):
        v = rep["conditions"][name]["vs_baseline"]
        assert v["J_diff"] == [0.0, 0.0, 0.0] and rep["conditions"][name]["engine"] == "launch"
    rows = (out / "study.csv").read_text().splitlines()
    assert len(rows) == 4 and "J1_exact" in rows[0]  # N = 3: exact J^m too
    assert (out / "comparison.png").exists() and (out / "curves.png").exists()


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[1] / "studies").glob("*.toml")),
                         ids=lambda p: p.name)
def test_every_shipped_study_file_is_valid(tmp_path, path):
    """The study files users run as they are: each parses, names its baseline, and every cell is a valid run config."""
    study = load_study(path)
    cells = cells_of(study, tmp_path)
    assert study.baseline in {c.name for c in study.conditions}
    assert len(cells) == len(study.conditions) * len(study.seeds) >= 2
    assert len({(c.condition, c.seed) for c in cells}) == len(cells)


BENCH_STUDIES = Path(__file__).resolve().parents[1] / "benchmarks" / "studies"


@pytest.mark.parametrize("path", sorted(BENCH_STUDIES.glob("*.toml")), ids=lambda p: p.name)
def test_every_benchmark_study_file_is_valid_and_its_derived_studies_parse(tmp_path, path):
    """The grids of the benchmarks on the study runner (benchmarks/_study.py): each file is a valid study, and the
    TOML a benchmark writes for it with fewer seeds / iterations is the same study with those replaced."""
    sys.path.insert(0, str(BENCH_STUDIES.parent))
    try:
        import _study
    finally:
        sys.path.remove(str(BENCH_STUDIES.parent))
    study = load_study(path)
    cells = cells_of(study, tmp_path)
    assert study.baseline in {c.name for c in study.conditions}
    assert len({(c.condition, c.seed) for c in cells}) == len(cells) >= 2
    data = _study.read_study(path.stem)
    same = parse_study(tomllib.loads(_study.toml_text(data)), path.name)
    assert [(c.name, c.engine, c.config, c.launch) for c in same.conditions] == \
        [(c.name, c.engine, c.config, c.launch) for c in study.conditions] and same.seeds == study.seeds
    short = parse_study(tomllib.loads(_study.toml_text(_study.with_overrides(data, seeds=[7],
                                                                                           iterations=3))), "x")
    assert short.seeds == (7,) and [c.name for c in short.conditions] == [c.name for c in study.conditions]
    base_t = data.get("base", {}).get("params", {}).get("iterations", 300)
    old_t = {c.condition: c.config.params.iterations for c in cells}
    for cell in cells_of(short, tmp_path / "x"):
        own = old_t[cell.condition] != base_t  # a condition with its own T keeps it
        assert cell.config.params.iterations == (old_t[cell.condition] if own else 3), cell.name


def test_a_condition_with_no_cell_done_keeps_the_tables_columns(tmp_path):
    """summary.md while a study runs: a condition none of whose cells has finished yet has a row of dashes, as
    wide as the header, in both tables."""
    study = parse_study({"name": "w", "seeds": [0, 1], "base": {"env": {"n_agents": 5}},
                         "condition": [{"name": "base"}, {"name": "later", "params": {"kappa": 2}}]}, "w.toml")
    for s in (0, 1):
        _fake_cell(tmp_path, f"base-s{s}", [-1.0 - s / 10, -2.0, -3.0])
    text = summary_md(aggregate(study, collect(study, tmp_path, exact=False)), study)
    tables = [ln for ln in text.splitlines() if ln.startswith("|")]
    head_main, head_vs = tables[0], next(ln for ln in tables if ln.startswith("| condition | paired seeds"))
    later = [ln for ln in tables if ln.startswith("| later |")]
    assert len(later) == 2
    assert later[0].count("|") == head_main.count("|") and later[1].count("|") == head_vs.count("|"), later
