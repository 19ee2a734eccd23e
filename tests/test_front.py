"""`momarl front` (launch/front.py) with tiny settings: N = 3, a few iterations, 3 runs in 2 worker processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("moocore")

from momarl.agent_node.runtime.config import RunConfig, UserError, load_config  # noqa: E402
from momarl.agent_node.runtime.envs import stay_action  # noqa: E402
from momarl.launch.front import FrontConfig, build_front, run_front  # noqa: E402
from momarl.launch.pareto import hypervolume, stay_forever_value  # noqa: E402

TINY = {"env": {"n_agents": 3}, "params": {"iterations": 3, "horizon": 8, "actor_episodes": 4,
                                            "critic_episodes": 4, "consensus_rounds": 5, "k_lambda": 3}}


def tiny_config(tmp_path: Path, **kw) -> FrontConfig:
    base = load_config(None, {**TINY, "out": str(tmp_path), "run_name": "f", "progress": False})
    return FrontConfig(base=base, **{"runs": 3, "workers": 2, "eval_episodes": 20, **kw})


def test_front_end_to_end(tmp_path):
    cfg = tiny_config(tmp_path, steer="init-spread")
    front = run_front(cfg, log=lambda *_: None)
    d = tmp_path / "f"
    on_disk = json.loads((d / "front.json").read_text())
    assert on_disk["hypervolume"] == pytest.approx(front["hypervolume"])
    assert {"reference_point", "hypervolume", "points", "dominated", "expected_utility"} <= set(on_disk)
    assert (d / "front.png").stat().st_size > 10_000
    assert len(on_disk["points"]) + len(on_disk["dominated"]) == 3
    assert on_disk["evaluation"] == "exact"

    # reference point = stay forever of the run's env (-0.5 / (1 - 0.9) = -5 per objective)
    from momarl.env_server.factory import build_env

    ref = stay_forever_value(build_env(cfg.base.env), stay_action(cfg.base.env))
    np.testing.assert_allclose(on_disk["reference_point"], ref)
    np.testing.assert_allclose(on_disk["reference_point"], [-5.0, -5.0, -5.0])

    # every policy path resolves relative to front.json and re-evaluates exactly to its J
    from momarl.coordinator_free.exact import JointMDP, evaluate

    mdp = JointMDP(build_env(cfg.base.env))
    seeds, stds = set(), set()
    for p in on_disk["points"] + on_disk["dominated"]:
        with np.load(d / p["policy"]) as z:
            np.testing.assert_allclose(evaluate(mdp, z["theta"]).J, p["J"], rtol=1e-10)
        seeds.add(p["seed"])
        stds.add(p["theta_init_std"])
    assert seeds == {0, 1, 2}
    assert sorted(stds) == pytest.approx([0.1, np.sqrt(0.1 * 3.0), 3.0])  # geometric spread 0.1 .. 3.0
    # the stated hypervolume is that of the stated points
    all_j = [p["J"] for p in on_disk["points"] + on_disk["dominated"]]
    assert on_disk["hypervolume"] == pytest.approx(hypervolume(all_j, on_disk["reference_point"]))
    # each run directory is complete, with the TensorBoard + CSV logs next to metrics.jsonl
    for k, seed in enumerate((0, 1, 2)):
        run = d / "runs" / f"run{k:02d}-s{seed}"
        assert (run / "policy.npz").exists() and (run / "summary.json").exists()
        assert len((run / "metrics.jsonl").read_text().splitlines()) == 3
    # the front's own event file, read back: eval/hypervolume per finished run (the last = front.json's) and the
    # front's settings as the hyper-parameter text
    (events,) = d.glob("events.out.tfevents.*")
    hv_steps, texts = _read_events(events)
    assert [s for s, _ in hv_steps] == [1, 2, 3]
    assert hv_steps[-1][1] == pytest.approx(on_disk["hypervolume"], rel=1e-6)  # float32 in the file
    assert len(texts) == 1 and "|front.runs|3|" in texts[0] and "|front.steer|init-spread|" in texts[0]
    assert "|params.iterations|3|" in texts[0]
    assert all(p["lambda_init"] is None for p in on_disk["points"] + on_disk["dominated"])  # not steered by it


def _read_events(path: Path) -> tuple[list[tuple[int, float]], list[str]]:
    """(step, value) of eval/hypervolume and the hyper-parameter texts of a TFRecord event file."""
    from tensorboardX.proto import event_pb2

    data, pos, hv, texts = path.read_bytes(), 0, [], []
    while pos + 12 <= len(data):
        n = int.from_bytes(data[pos:pos + 8], "little")
        ev = event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
        pos += 16 + n
        for v in ev.summary.value:
            if v.tag == "eval/hypervolume":
                hv.append((ev.step, v.simple_value))
            elif v.tag.startswith("hyperparameters"):
                texts.append(v.tensor.string_val[0].decode())
    assert pos == len(data)
    return hv, texts


def test_build_front_split_and_expected_utility(tmp_path):
    def r(k, J):
        return {"k": k, "J": J, "J_se": None, "run_dir": str(tmp_path / f"runs/r{k}"), "seed": k,
                "theta_init_std": 0.1, "lambda_init": [0.5, 0.25, 0.25], "evaluation": "exact"}

    front = build_front([r(0, [-1, -3, -4]), r(1, [-3, -1, -4]), r(2, [-3, -3, -4.5]), r(3, [-2, -2, -2])],
                        [-5, -5, -5], 2, tmp_path)
    assert [p["J"] for p in front["points"]] == [[-1, -3, -4], [-3, -1, -4], [-2, -2, -2]]
    assert [p["J"] for p in front["dominated"]] == [[-3, -3, -4.5]]
    assert front["points"][0]["policy"] == os.path.join("runs", "r0", "policy.npz")
    assert front["points"][0]["lambda_init"] == [0.5, 0.25, 0.25]  # each point names its preference vector
    # simplex lattice with 2 divisions: 3 vertices (best -1, -1, -2) and 3 mid-points (best -2 each)
    assert front["expected_utility"] == pytest.approx((-1 - 1 - 2 - 2 - 2 - 2) / 6)
    assert front["expected_utility_weights"]["count"] == 6


@pytest.mark.parametrize("kw, match", [
    ({"runs": 0}, "--runs must be >= 1"),
    ({"workers": 0}, "--workers must be >= 1"),
    ({"reference_point": (0.0, 0.0)}, "needs 3 values"),
])
def test_bad_input_is_a_user_error(tmp_path, kw, match):
    with pytest.raises(UserError, match=match):
        run_front(tiny_config(tmp_path, **kw), log=lambda *_: None)
    assert not (tmp_path / "f" / "runs").exists()  # nothing trained


def test_reference_point_above_every_point_is_a_user_error(tmp_path):
    cfg = tiny_config(tmp_path, runs=1, workers=1, reference_point=(100.0, 100.0, 100.0))
    with pytest.raises(UserError, match="not below any point"):
        run_front(cfg, log=lambda *_: None)
    assert not (tmp_path / "f" / "front.json").exists()


def test_cli_one_line_errors_exit_2(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cases = [["--runs", "0"], ["--out", str(blocker), "--runs", "1"], ["--reference-point", "a,b,c"]]
    for extra in cases:
        proc = subprocess.run([sys.executable, "-m", "momarl.launch.front", "--n-agents", "3", "--iterations", "1",
                               "--out", str(tmp_path), "--run-name", "x", *extra],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (extra, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("momarl front: error:"), (extra, proc.stderr)
        assert "Traceback" not in proc.stderr


def test_front_dir_with_a_front_is_refused(tmp_path):
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "front.json").write_text("{}")
    with pytest.raises(UserError, match="already holds a front"):
        run_front(tiny_config(tmp_path), log=lambda *_: None)


def test_run_configs_steering():
    base = RunConfig()
    cfg = FrontConfig(base=base, runs=4, steer="seeds")
    assert [c.params.theta_init_std for c in cfg.run_configs()] == [0.1] * 4
    assert [c.seed for c in cfg.run_configs()] == [0, 1, 2, 3]
    cfg = FrontConfig(base=base, runs=4, steer="init-spread", init_std_max=0.8)
    np.testing.assert_allclose([c.params.theta_init_std for c in cfg.run_configs()], [0.1, 0.2, 0.4, 0.8])


def test_monte_carlo_evaluation_above_the_exact_limit():
    """N = 5 > 4: Monte Carlo with standard errors; a policy that (almost surely) stays is worth the stay-forever
    value, up to the evaluator's truncation (<= 1e-6)."""
    from momarl.env_server.path_network import PathNetworkEnv
    from momarl.launch.front import evaluate_theta

    env = PathNetworkEnv(n_agents=5)
    theta = np.zeros((5, 18, 4))
    theta[:, :, 0] = 60.0  # P(move) ~ 3e-26 per step
    ev = evaluate_theta(env, theta, episodes=20, seed=0)
    assert ev["evaluation"] == "monte_carlo"
    np.testing.assert_allclose(ev["J"], stay_forever_value(env, 0), atol=1e-5)
    np.testing.assert_allclose(ev["J_se"], 0.0, atol=1e-12)
    ev = evaluate_theta(env, np.zeros((5, 18, 4)), episodes=50, seed=0)  # uniform policy: noisy, SE > 0
    assert all(se > 0 for se in ev["J_se"])
