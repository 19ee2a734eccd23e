"""`momarl train` end to end, config validation and its error messages."""

from __future__ import annotations

import json

import numpy as np
import pytest

from momarl.agent_node.runtime.config import RunConfig, UserError, load_config
from momarl.launch.cli import main

TINY = ["--iterations", "2", "--no-progress", "--eval-episodes", "20"]


def _tiny_toml(tmp_path, extra: str = "") -> str:
    p = tmp_path / "tiny.toml"
    p.write_text(
        "[env]\nn_agents = 4\n[params]\nhorizon = 5\nactor_episodes = 2\ncritic_episodes = 2\n"
        "consensus_rounds = 3\nk_lambda = 2\n" + extra
    )
    return str(p)


def test_defaults_are_the_papers_setting():
    cfg = RunConfig()
    assert (cfg.env.n_agents, cfg.env.graph, cfg.params.kappa, len(cfg.env.gamma)) == (10, "ring", 1, 3)
    assert cfg.algorithm == "distributed"


def test_train_writes_the_run_directory(tmp_path, capsys):
    rc = main(["train", "--config", _tiny_toml(tmp_path), "--out", str(tmp_path), "--seed", "3", *TINY])
    assert rc == 0
    run = tmp_path / "distributed-N4-ring-k1-T2-s3"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"]["n_agents"] == 4 and cfg["seed"] == 3
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["t"] for x in lines] == [1, 2]
    for key in ("j_mean", "j_se", "g_norm", "lam_mean", "wall_time", "samples", "messages_per_agent",
                "bytes_per_agent"):
        assert key in lines[0]
    assert len(lines[0]["j_mean"]) == 3 and lines[0]["samples"] == 4 * 5
    pol = np.load(run / "policy.npz")
    assert pol["theta"].shape == (4, 18, 4) and pol["theta"].dtype == np.float64
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations"] == 2 and len(summary["final_J"]) == 3 and len(summary["final_J_se"]) == 3
    assert "final J" in capsys.readouterr().out
    # the same run directory again is refused, nothing is overwritten
    before = (run / "metrics.jsonl").read_text()
    assert main(["train", "--config", _tiny_toml(tmp_path), "--out", str(tmp_path), "--seed", "3", *TINY]) == 2
    assert (run / "metrics.jsonl").read_text() == before


def test_train_centralized_and_same_seed_same_policy(tmp_path):
    for name in ("a", "b"):
        assert main(["train", "--config", _tiny_toml(tmp_path), "--out", str(tmp_path), "--run-name", name,
                     "--algorithm", "centralized", *TINY]) == 0
    a, b = (np.load(tmp_path / n / "policy.npz")["theta"] for n in ("a", "b"))
    assert np.array_equal(a, b)


@pytest.mark.parametrize(
    "argv,fragment",
    [
        (["--agents", "0"], "n_agents"),
        (["--graph", "star"], "unknown graph 'star'"),
        (["--kappa", "-1"], "kappa must be >= 0"),
        (["--iterations", "0"], "iterations must be >= 1"),
        (["--algorithm", "magic"], "--algorithm: invalid choice: 'magic'"),
        (["--consensus", "vote"], "--consensus: invalid choice: 'vote'"),
        (["--kappa", "two"], "--kappa: invalid int value: 'two'"),
        (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
        (["--graph", "random_geometric"], "needs graph_radius"),
        (["--graph", "random_geometric", "--graph-radius", "0.01", "--agents", "30"], "not connected"),
        (["--graph", "edges"], "needs edges_file"),
        (["--graph", "edges", "--edges-file", "/nonexistent/edges.txt"], "cannot read edges_file"),
        (["--config", "/nonexistent/cfg.toml"], "config file not found"),
        (["--drop", "1.5"], "faults.links.drop"),
        (["--delay", "soon"], "cannot read a duration"),
        (["--algorithm", "centralized", "--drop", "0.1"], "centralized baseline has none"),
    ],
)
def test_bad_input_is_one_clear_line(argv, fragment, tmp_path, capsys):
    rc = main(["train", "--out", str(tmp_path), *TINY, *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("momarl: error:") and "\n" not in err and "Traceback" not in err
    assert fragment in err


@pytest.mark.parametrize("command", [["train"], ["launch"], ["compose", "--output"]])
def test_an_output_folder_that_cannot_be_made_is_one_clear_line(command, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # a folder cannot be made under a file
    target = blocker / "sub"
    argv = [*command, str(target / "dc.yml")] if command[0] == "compose" else [*command, "--out", str(target), *TINY]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("momarl: error: cannot create") and "\n" not in err, err
    assert "Not a directory" in err


def test_toml_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[env\nn_agents = 3\n")
    assert main(["train", "--config", str(bad), *TINY]) == 2
    assert "invalid TOML" in capsys.readouterr().err
    typo = tmp_path / "typo.toml"
    typo.write_text("[params]\nkapa = 2\n")
    with pytest.raises(UserError, match="kapa"):
        load_config(typo)


def test_edges_file_graph(tmp_path):
    edges = tmp_path / "e.txt"
    edges.write_text("# a path\n0 1\n1 2\n2 3\n")
    cfg = load_config(None, {"env": {"n_agents": 4, "graph": "edges", "edges_file": str(edges)}})
    from momarl.env_server.factory import build_env

    env = build_env(cfg.env)
    assert env.graph.neighbours(0) == (1,) and env.graph.neighbours(1) == (0, 2)


@pytest.mark.parametrize("how", [["-m", "momarl.launch.cli"],
                                 ["-c", "import sys; from momarl.launch.cli import main; sys.exit(main())"]])
@pytest.mark.parametrize("argv", [["evaluate", "/nonexistent/policy.npz"], ["plot", "/nonexistent/run"],
                                  ["train", "--agents", "0"], ["train", "--kappa", "x"]])
def test_user_errors_are_one_line_however_the_cli_starts(how, argv, tmp_path):
    """`python -m momarl.launch.cli` runs cli.py as __main__: a user mistake raised in another module must still be
    caught (one error type, agent_node.runtime.config.UserError), print one line and exit 2."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, *how, *argv], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip()
    assert err.startswith("momarl") and "\n" not in err and "Traceback" not in err, err


def test_paper_preset_resolves_in_config_json_and_outputs_theta_t_hat(tmp_path):
    """--preset paper: the resolved values in config.json, explicit flags win over the preset, and policy.npz's
    theta is Algorithm 3's output theta_T-hat (the last iterate kept as theta_last), which final_J scores."""
    assert main(["train", "--preset", "paper", "--eta-w-schedule", "visit_harmonic", "--agents", "3",
                 "--iterations", "3", "--horizon", "3", "--actor-episodes", "2", "--critic-episodes", "2",
                 "--out", str(tmp_path), "--run-name", "p", "--no-progress", "--eval-episodes", "5"]) == 0
    cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    assert cfg["preset"] == "paper"
    p = cfg["params"]
    assert (p["critic_warm_start"], p["consensus_protocol"], p["max_policy_kl"], p["output_iterate"]) == \
        (False, "metropolis", "off", "uniform")
    assert p["eta_w_schedule"] == "visit_harmonic"  # the flag, not the preset's "constant"
    z = np.load(tmp_path / "p" / "policy.npz")
    assert np.array_equal(z["theta"], z["theta_t_hat"]) and "theta_last" in z.files
    assert json.loads((tmp_path / "p" / "summary.json").read_text())["final_policy"] == "uniform"
    assert load_config(None, {}).params.output_iterate == "last"  # the default preset keeps the last iterate


def test_train_prints_a_readable_config_and_what_final_j_measures(tmp_path, capsys):
    """The start: a few short lines (the whole config goes to config.json), not one long JSON line; the end: the
    final J and what it measures next to the progress bar's per-iteration estimate."""
    assert main(["train", "--config", _tiny_toml(tmp_path), "--out", str(tmp_path), "--seed", "3", "--drop", "0.1",
                 "--delay", "5ms", *TINY]) == 0
    out = capsys.readouterr().out.splitlines()
    assert all(len(ln.replace(str(tmp_path), "")) <= 100 and "{" not in ln for ln in out), out
    name = "distributed-N4-ring-k1-T2-drop0.1-delay5ms-s3"  # the faults in the default name
    assert out[0] == f"run directory: {tmp_path}/{name} (config.json there: the whole config)"
    assert out[1] == "config: distributed, N = 4 agents on a ring graph, kappa = 1, T = 2 iterations, seed 3"
    assert out[2].startswith("  per iteration: H = 5 steps, 2 actor + 2 critic episodes; eta_theta = 20")
    assert out[3] == "  consensus: algorithm2 (ratio, L = 3 rounds, K_lambda = 2)"
    assert out[4] == "  faults: drop 0.1, delay 5 ms on every link (fault seed 3, round timeout 200 ms)"
    summary = json.loads((tmp_path / name / "summary.json").read_text())
    j = ", ".join(f"J{m + 1} = {a:.4f} +/- {b:.4f}"
                  for m, (a, b) in enumerate(zip(summary["final_J"], summary["final_J_se"], strict=True)))
    i = out.index(f"final J: {j}")
    steps = summary["final_eval"]["steps"]
    assert out[i + 1] == ("  = Monte Carlo of the final policy: 20 episodes, run until every agent is absorbed "
                          f"({steps} steps);")
    assert out[i + 2] == "  the progress bar's J: one iteration's 2 actor episodes under theta_t, cut at horizon H = 5"


@pytest.mark.parametrize("argv,diameter", [(["--kappa", "9"], 2), (["--kappa", "5", "--graph", "line"], 3),
                                           (["--kappa", "2"], None), (["--kappa", "3", "--graph", "line"], None)])
def test_kappa_beyond_the_diameter_gets_a_one_line_notice(argv, diameter, tmp_path, capsys):
    """Ring of 4: diameter 2; line of 4: diameter 3. kappa beyond it is accepted, with a notice; up to it, silence."""
    assert main(["train", "--config", _tiny_toml(tmp_path), "--out", str(tmp_path), *TINY, *argv]) == 0
    err = capsys.readouterr().err.strip()
    if diameter is None:
        assert "note" not in err
    else:
        kappa = argv[1]
        assert err.startswith(f"momarl: note: kappa = {kappa} is beyond the diameter ({diameter}) of this ")
        assert "\n" not in err
        assert f"every agent sees every other's state and reward, as with kappa = {diameter}" in err


def test_default_run_names_tell_engine_schedule_and_faults_apart():
    """train, train --drop 0.3 and launch of one seed never share a default folder; the fault seed follows the run
    seed unless given (and then the name says so)."""
    from momarl.agent_node.runtime.netmodels import Deadlines
    from momarl.launch.launch import engine_tags

    base = {"seed": 2, "env": {"n_agents": 3}, "params": {"iterations": 3}}
    train = load_config(None, base)
    drop = load_config(None, {**base, "faults": {"links": {"drop": 0.3}}})
    names = {train.resolved_run_name(), drop.resolved_run_name(), train.resolved_run_name(engine_tags(Deadlines())),
             train.resolved_run_name(engine_tags(Deadlines(round_schedule="lockstep"))),
             drop.resolved_run_name(engine_tags(Deadlines()))}
    assert len(names) == 5 and train.resolved_run_name() == "distributed-N3-ring-k1-T3-s2"
    assert drop.faults.seed == 2 and load_config(None, {**base, "seed": 5}).faults.seed == 5
    fixed = load_config(None, {**base, "faults": {"seed": 7, "links": {"drop": 0.3}}})
    assert fixed.faults.seed == 7 and fixed.resolved_run_name() == "distributed-N3-ring-k1-T3-drop0.3-fs7-s2"
    assert RunConfig(seed=4).faults.seed == 4 and RunConfig.model_validate_json(fixed.model_dump_json()) == fixed
    part = {**base, "faults": {"partitions": [{"start": 2, "end": 3, "halves": True}]}}
    part2 = {**base, "faults": {"partitions": [{"start": 1, "end": 3, "halves": True}]}}
    assert load_config(None, part).resolved_run_name() != load_config(None, part2).resolved_run_name()
    assert load_config(None, {**base, "run_name": "x"}).resolved_run_name(("launch",)) == "x"


def test_plot_groups_runs_by_what_differs(tmp_path, capsys):
    from momarl.launch import plot

    common = ["--config", _tiny_toml(tmp_path), "--out", str(tmp_path / "r"), *TINY]
    for extra in ([], ["--seed", "1"], ["--drop", "0.3"]):
        assert main(["train", *common, *extra]) == 0
    dirs = sorted((tmp_path / "r").iterdir())
    runs = [plot.load_metrics(d) for d in dirs]
    plot.assign_groups(runs)
    assert sorted({r.group for r in runs}) == ["faults.links.drop=0", "faults.links.drop=0.3"]
    assert sorted(r.label for r in runs) == ["faults.links.drop=0 s0", "faults.links.drop=0 s1",
                                             "faults.links.drop=0.3 s0"]
    plot.assign_groups(runs, group_by="algorithm")
    assert {r.group for r in runs} == {"algorithm=distributed"}
    plot.assign_groups(runs, labels=["a", "b", "a"])
    assert [r.group for r in runs] == ["a", "b", "a"]
    assert main(["plot", *map(str, dirs), "--label", "a"]) == 2
    assert main(["plot", *map(str, dirs), "--group-by", "params.nope"]) == 2
    assert main(["plot", *map(str, dirs), "--out", str(tmp_path / "p"), "--group-by", "faults.links.drop"]) == 0
    assert (tmp_path / "p" / "J.png").exists()
