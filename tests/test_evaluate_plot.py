"""Tests of `momarl evaluate` (launch/evaluate.py) and `momarl plot` (launch/plot.py) via launch.cli.main."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from momarl.agent_node.runtime.config import load_config
from momarl.launch.cli import main as cli_main
from momarl.launch.run import train

TINY = {"iterations": 3, "horizon": 5, "actor_episodes": 2, "critic_episodes": 2, "consensus_rounds": 3,
        "k_lambda": 2}


def _train(out: Path, seed: int, n_agents: int = 3, algorithm: str = "distributed") -> Path:
    cfg = load_config(None, {"algorithm": algorithm, "seed": seed, "env": {"n_agents": n_agents},
                             "params": TINY, "out": out, "progress": False})
    summary = train(cfg, eval_episodes=10, log=lambda *a, **k: None)
    return Path(summary["run_dir"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    out = tmp_path_factory.mktemp("runs")
    return [_train(out, 0), _train(out, 1)]


def _run_cli(capsys, *argv) -> tuple[int, str, str]:
    rc = cli_main([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _evaluate_json(capsys, *argv) -> dict:
    rc, out, err = _run_cli(capsys, "evaluate", *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


# ------------------------------------------------------------------------------------------------ evaluate


def test_run_dir_and_npz_give_the_same_numbers(runs, capsys):
    a = _evaluate_json(capsys, runs[0], "--episodes", 300, "--seed", 3)
    b = _evaluate_json(capsys, runs[0] / "policy.npz", "--episodes", 300, "--seed", 3)
    assert a == b
    mc = a["monte_carlo"]
    assert len(mc["J"]) == len(mc["se"]) == 3
    assert all(s > 0 for s in mc["se"])
    assert mc["episodes"] == 300
    assert a["exact"] is None
    assert a["env"]["source"] == "config_json"
    assert a["meta"]["algorithm"] == "distributed" and a["meta"]["seed"] == 0
    # Another seed gives other Monte Carlo draws.
    c = _evaluate_json(capsys, runs[0], "--episodes", 300, "--seed", 4)
    assert c["monte_carlo"]["J"] != a["monte_carlo"]["J"]


def test_theta_only_npz_uses_the_default_ring(runs, capsys, tmp_path):
    theta = np.load(runs[0] / "policy.npz")["theta"]
    bare = tmp_path / "bare.npz"
    np.savez(bare, theta=theta)
    a = _evaluate_json(capsys, bare, "--episodes", 200)
    b = _evaluate_json(capsys, runs[0], "--episodes", 200)
    assert a["env"]["source"] == "default" and a["env"]["graph"] == "ring" and a["n_agents"] == 3
    assert a["monte_carlo"]["J"] == b["monte_carlo"]["J"]  # the tiny run's env is the default N=3 ring


def test_exact_matches_monte_carlo(runs, capsys):
    res = _evaluate_json(capsys, runs[1], "--exact", "--episodes", 6000, "--seed", 11)
    mc, ex = res["monte_carlo"], res["exact"]
    for m in range(3):
        assert abs(ex["J"][m] - mc["J"][m]) <= 4 * mc["se"][m], (m, ex["J"], mc["J"], mc["se"])
    lam = np.array(ex["lambda"])
    assert lam.shape == (3,) and np.all(lam >= -1e-12) and abs(lam.sum() - 1) < 1e-9
    assert 0 <= ex["pareto_stationarity"] <= min(g * g for g in ex["grad_norm"]) + 1e-12
    assert ex["joint_states"] > 1


def test_exact_agrees_with_coordinator_free_exact(runs, capsys):
    from momarl.coordinator_free.exact import JointMDP, evaluate, pareto_stationarity
    from momarl.env_server.factory import build_env

    res = _evaluate_json(capsys, runs[0], "--exact", "--episodes", 10)
    cfg = load_config(None, {"env": {"n_agents": 3}})
    ev = evaluate(JointMDP(build_env(cfg.env)), np.load(runs[0] / "policy.npz")["theta"])
    val, lam = pareto_stationarity(ev.grad)
    np.testing.assert_allclose(res["exact"]["J"], ev.J, rtol=1e-12)
    assert res["exact"]["pareto_stationarity"] == pytest.approx(val, rel=1e-12)
    np.testing.assert_allclose(res["exact"]["lambda"], lam, atol=1e-12)


def test_human_table(runs, capsys):
    rc, out, err = _run_cli(capsys, "evaluate", runs[0], "--exact", "--episodes", 50)
    assert rc == 0, err
    assert "J (Monte Carlo)" in out and "J (exact)" in out
    assert all(f"J{m}" in out for m in (1, 2, 3))
    assert "Pareto stationarity" in out and "lambda" in out
    assert "distributed" in out


def _bad_inputs(tmp: Path, run_dir: Path) -> dict[str, tuple[list, str]]:
    """name -> (argv after 'evaluate', expected fragment of the error message)."""
    text = tmp / "x.npz"
    text.write_text("this is not a numpy archive\n")
    empty = tmp / "empty.npz"
    empty.write_bytes(b"")
    wrong = tmp / "wrong_shape.npz"
    np.savez(wrong, theta=np.zeros((3, 18, 3)))
    flat = tmp / "flat.npz"
    np.savez(flat, theta=np.zeros(18 * 4))
    nan = tmp / "nan.npz"
    th = np.zeros((3, 18, 4))
    th[1, 4, 2] = np.nan
    np.savez(nan, theta=th)
    inf = tmp / "inf.npz"
    th = np.zeros((3, 18, 4))
    th[0, 0, 0] = -np.inf
    np.savez(inf, theta=th)
    no_theta = tmp / "no_theta.npz"
    np.savez(no_theta, weights=np.zeros((3, 18, 4)))
    npy = tmp / "single.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros((3, 18, 4)))
    strings = tmp / "strings.npz"
    np.savez(strings, theta=np.array(["a", "b"]))
    mismatch = tmp / "mismatch.npz"
    cfg = load_config(None, {"env": {"n_agents": 4}})
    np.savez(mismatch, theta=np.zeros((3, 18, 4)), config_json=np.asarray(cfg.model_dump_json()))
    badcfg = tmp / "badcfg.npz"
    np.savez(badcfg, theta=np.zeros((3, 18, 4)), config_json=np.asarray('{"env": {"n_agents": "many"}}'))
    big = tmp / "big.npz"
    np.savez(big, theta=np.zeros((5, 18, 4)))
    empty_dir = tmp / "not_a_run"
    empty_dir.mkdir()
    return {
        "missing": ([tmp / "nope.npz"], "no such file"),
        "text_file": ([text], "not a readable .npz"),
        "empty_file": ([empty], "not a readable .npz"),
        "wrong_shape": ([wrong], "shape"),
        "flat_theta": ([flat], "shape"),
        "nan_theta": ([nan], "non-finite"),
        "inf_theta": ([inf], "non-finite"),
        "no_theta": ([no_theta], "no 'theta'"),
        "npy_not_npz": ([npy], "not an .npz"),
        "string_theta": ([strings], "numeric"),
        "n_mismatch": ([mismatch], "n_agents = 4"),
        "bad_config_json": ([badcfg], "config_json"),
        "dir_without_policy": ([empty_dir], "policy.npz"),
        "exact_too_many_agents": ([big, "--exact"], "N <= 4"),
        "zero_episodes": ([run_dir, "--episodes", 0], "--episodes"),
    }


def test_bad_inputs_give_one_line_errors(runs, capsys, tmp_path):
    for name, (argv, fragment) in _bad_inputs(tmp_path, runs[0]).items():
        rc, out, err = _run_cli(capsys, "evaluate", *argv)
        assert rc == 2, (name, out, err)
        assert out == "", name
        lines = err.strip().splitlines()
        assert len(lines) == 1, (name, err)
        assert lines[0].startswith("momarl: error: "), (name, err)
        assert fragment in lines[0], (name, err)
        assert "Traceback" not in err


# ---------------------------------------------------------------------------------------------------- plot


def _is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_two_runs(runs, capsys, tmp_path):
    out = tmp_path / "figs"
    rc, stdout, err = _run_cli(capsys, "plot", *runs, "--out", out)
    assert rc == 0, err
    j, g = out / "J.png", out / "grad_norm.png"
    assert _is_png(j) and _is_png(g)
    assert stdout.split() == [str(j), str(g)]


def test_plot_defaults_to_first_run_dir(runs, capsys, tmp_path):
    run = tmp_path / "copy"
    shutil.copytree(runs[0], run)
    rc, stdout, err = _run_cli(capsys, "plot", run)
    assert rc == 0, err
    assert _is_png(run / "J.png") and _is_png(run / "grad_norm.png")


def test_plot_tolerates_a_truncated_last_line(runs, capsys, tmp_path):
    run = tmp_path / "killed"
    shutil.copytree(runs[0], run)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"t": 4, "j_mean": [1.0, ')
    rc, _, err = _run_cli(capsys, "plot", run, "--out", tmp_path / "o")
    assert rc == 0, err
    assert _is_png(tmp_path / "o" / "J.png")


def test_plot_errors(runs, capsys, tmp_path):
    no_metrics = tmp_path / "no_metrics"
    no_metrics.mkdir()
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "metrics.jsonl").write_text("\n")
    corrupt = tmp_path / "corrupt"
    shutil.copytree(runs[0], corrupt)
    lines = (corrupt / "metrics.jsonl").read_text().splitlines()
    (corrupt / "metrics.jsonl").write_text("\n".join([lines[0], "garbage{", *lines[1:]]) + "\n")
    missing_key = tmp_path / "missing_key"
    missing_key.mkdir()
    (missing_key / "metrics.jsonl").write_text('{"t": 1, "j_mean": [0, 0, 0], "j_se": [0, 0, 0]}\n')
    file_arg = runs[0] / "metrics.jsonl"
    cases = {
        "missing_dir": ([tmp_path / "nope"], "no such run directory"),
        "no_metrics": ([no_metrics], "no metrics.jsonl"),
        "empty_metrics": ([empty], "is empty"),
        "corrupt_line": ([corrupt], "metrics.jsonl:2"),
        "missing_key": ([missing_key], "g_norm"),
        "file_not_dir": ([file_arg], "not a directory"),
        "second_run_missing": ([runs[0], tmp_path / "nope2"], "no such run directory"),
    }
    for name, (argv, fragment) in cases.items():
        rc, out, err = _run_cli(capsys, "plot", *argv, "--out", tmp_path / "o_err")
        assert rc == 2, (name, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("momarl: error: "), (name, err)
        assert fragment in lines[0], (name, err)
    assert not (tmp_path / "o_err" / "J.png").exists()
