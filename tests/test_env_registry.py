"""The environment registry (agent_node.runtime.envs): an environment registered from a module of the user's own (here
tests/toy_env.py, 2 objectives, stay = action 1) is trained on by `momarl train` and `momarl launch`, with M and
its stay action taken from its EnvKind; a bad [env] table is one line and exit 2."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import toy_env
from conftest import SMALL

from momarl.agent_node.runtime import envs
from momarl.agent_node.runtime.config import UserError, load_config
from momarl.agent_node.runtime.envs import EnvKind, PathNetworkConfig, env_kind, n_objectives, register_env, stay_action
from momarl.env_server.base import NetworkedMOEnv, check_env_conformance
from momarl.env_server.factory import build_env
from momarl.launch.cli import main
from momarl.launch.pareto import stay_forever_value

TESTS = Path(__file__).resolve().parent
TOY = {"name": "toy_line", "module": "toy_env", "n_agents": 3}
TINY = ["--iterations", "3", "--no-progress", "--eval-episodes", "20"]


def _toml(path: Path, env: dict, params: dict | None = None) -> Path:
    lines = ["[env]", *(f"{k} = {json.dumps(v)}" for k, v in env.items())]
    lines += ["[params]", *(f"{k} = {json.dumps(v)}" for k, v in (params or SMALL).items())]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_the_toy_env_is_selected_by_name_and_module_and_conforms():
    cfg = load_config(None, {"env": {**TOY, "graph": "line", "size": 4}})
    assert isinstance(cfg.env, toy_env.ToyLineConfig) and env_kind("toy_line") is toy_env.KIND
    assert (n_objectives(cfg.env), stay_action(cfg.env)) == (2, toy_env.STAY)
    env = build_env(cfg.env)
    assert isinstance(env, toy_env.ToyLineEnv) and isinstance(env, NetworkedMOEnv)
    assert (env.n_agents, env.n_local_states, env.graph.neighbours(0)) == (3, 4, (1,))
    check_env_conformance(env, seed=0)
    check_env_conformance(build_env(load_config(None, {"env": {**TOY, "n_agents": 7, "p_move": 0.3}}).env), seed=1)


def test_the_stay_forever_reference_point_uses_the_envs_stay_action():
    cfg = load_config(None, {"env": TOY})
    env = build_env(cfg.env)
    np.testing.assert_array_equal(stay_forever_value(env, stay_action(cfg.env)), [0.0, 0.0])  # the middle pays 0
    with pytest.raises(ValueError, match="action 0 does not keep"):  # action 0 moves left here
        stay_forever_value(env, 0)
    assert stay_action(PathNetworkConfig()) == 0 and n_objectives(PathNetworkConfig()) == 3


def test_train_on_the_toy_env(tmp_path):
    toml = _toml(tmp_path / "toy.toml", {**TOY, "size": 5})
    rc = main(["train", "--config", str(toml), "--out", str(tmp_path), "--run-name", "toy", "--seed", "1", *TINY])
    assert rc == 0
    run = tmp_path / "toy"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"] == {"name": "toy_line", "module": "toy_env", "n_agents": 3, "graph": "ring", "graph_radius": None,
                          "graph_seed": 0, "edges_file": None, "size": 5, "p_move": 0.8, "gamma": [0.8, 0.8]}
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["t"] for x in lines] == [1, 2, 3]
    assert all(len(x["j_mean"]) == 2 and all(map(math.isfinite, x["j_mean"])) for x in lines)
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["final_J"]) == 2 and all(map(math.isfinite, summary["final_J"]))
    theta = np.load(run / "policy.npz")["theta"]
    assert theta.shape == (3, 5, 3) and np.all(np.isfinite(theta))
    # the run directory reads back through the registry: evaluate rebuilds the toy env from the policy's config
    assert main(["evaluate", str(run), "--episodes", "10", "--json"]) == 0


def test_m_comes_from_the_env_kind():
    with pytest.raises(UserError, match="M = 2 objectives"):
        load_config(None, {"env": TOY, "params": {"lambda_init": [0.2, 0.3, 0.5]}})
    assert load_config(None, {"env": TOY, "params": {"lambda_init": [0.5, 0.5]}}).params.lambda_init == (0.5, 0.5)


@pytest.mark.parametrize("env,fragment", [
    ({"name": "nope"}, "unknown environment 'nope'; registered: "),
    ({"name": "toy_line"}, "unknown environment 'toy_line'"),  # registered only if its module is named
    ({**TOY, "module": "no_such_module_here"}, "cannot import module 'no_such_module_here'"),
    ({**TOY, "p_block": 0.3}, "env.p_block: Extra inputs are not permitted"),
    ({**TOY, "size": 1}, "env.size"),
])
def test_a_bad_env_table_is_one_line_and_exit_2(env, fragment, tmp_path, capsys, monkeypatch):
    if env == {"name": "toy_line"}:  # as in a fresh process, which has not imported toy_env
        monkeypatch.delitem(envs._KINDS, "toy_line")
    rc = main(["train", "--config", str(_toml(tmp_path / "bad.toml", env)), "--out", str(tmp_path), *TINY])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("momarl: error:") and "\n" not in err and "Traceback" not in err, err
    assert fragment in err, err


def test_register_env_refuses_what_the_runtime_could_not_use():
    kind = toy_env.KIND
    assert register_env(kind) is kind  # the module imported again: the same kind, replaced
    with pytest.raises(ValueError, match="already registered"):
        register_env(EnvKind("toy_line", toy_env.ToyLineConfig, "elsewhere:build", kind.n_objectives, kind.stay_action))
    with pytest.raises(ValueError, match="defaults to 'toy_line'"):
        register_env(EnvKind("other", toy_env.ToyLineConfig, "toy_env:build", kind.n_objectives, kind.stay_action))
    with pytest.raises(ValueError, match="module:callable"):
        register_env(EnvKind("toy_line", toy_env.ToyLineConfig, "toy_env.build", kind.n_objectives, kind.stay_action))
    assert env_kind("toy_line") is kind


@pytest.mark.zenoh
@pytest.mark.timeout(150)
def test_launch_on_the_toy_env_equals_train(tmp_path, monkeypatch):
    """The launched agents and env server import toy_env themselves (config.json's env.module, found on the
    PYTHONPATH they inherit) and end at train's theta."""
    from conftest import LaunchedRun, pid_alive

    monkeypatch.setenv("PYTHONPATH", str(TESTS))
    toml = _toml(tmp_path / "toy.toml", TOY, {**SMALL, "iterations": 3})
    out = tmp_path / "runs"
    common = ["--config", str(toml), "--out", str(out), "--seed", "2", "--no-progress", "--eval-episodes", "5"]
    assert main(["train", *common, "--run-name", "train"]) == 0
    with LaunchedRun([*common, "--run-name", "launch", "--startup-timeout", "60"], out / "launch") as run:
        assert run.wait(timeout=120) == 0, run.output()
        pids = run.pids()
    assert not [name for name, pid in pids.items() if pid_alive(pid)], "processes left after the run"
    a, b = np.load(out / "train" / "policy.npz"), np.load(out / "launch" / "policy.npz")
    assert a["theta"].shape == (3, 3, 3) and np.abs(a["theta"] - b["theta"]).max() <= 1e-9
    rc = json.loads((out / "launch" / "run_config.json").read_text())
    assert rc["env"]["module"] == "toy_env" and rc["network"]["missing_action"] == "stay"


def test_the_env_server_replaces_a_missing_action_by_the_envs_stay_action(tmp_path):
    """missing_action = "stay" (the default): an agent whose action misses the step deadline stays, with the
    toy env's stay action (1), not action 0."""
    from momarl.agent_node.runtime import protocol as P
    from momarl.agent_node.runtime.links import Endpoint, ManualClock, MemoryNetwork
    from momarl.agent_node.runtime.netmodels import Deadlines
    from momarl.agent_node.runtime.runconfig import RunFile, default_network
    from momarl.env_server.factory import env_spec_of
    from momarl.env_server.process import EnvServerHost

    cfg = load_config(None, {"env": {**TOY, "graph": "line"}, "params": {**SMALL, "iterations": 2}})
    net_cfg = default_network(3, run_id="mem", deadlines=Deadlines(env_step_timeout_s=1.0, round_schedule="lockstep"))
    assert net_cfg.missing_action == "stay"
    clock = ManualClock()
    net = MemoryNetwork(clock)
    rid = net_cfg.run_id
    host = EnvServerHost(RunFile(cfg, net_cfg, env_spec_of(build_env(cfg.env))), tmp_path, logging.getLogger("test"),
                         net.endpoint(P.env_endpoint(rid, 3)))
    agents = net.endpoint(Endpoint(subscribe=(f"momarl/{rid}/**",), publish=(f"momarl/{rid}/**",)))
    for i in range(3):
        agents.declare_token(P.live_key(rid, "alive", i))
    host.receiver.drain()
    host.ready_written, host.part = True, {0, 1, 2}
    e = cfg.params.episodes
    clock.call_at(0.1, agents.send, P.act_key(rid, 0), P.encode_act(rid, 0, 1, 0, np.full(e, 2), host.ctx.n_actions))
    slot = host._collect(1, 0)
    assert {i: list(a) for i, a in slot.items()} == {0: [2] * e, 1: [toy_env.STAY] * e, 2: [toy_env.STAY] * e}
    assert host.counters.c["missing_actions"] == 2


def test_a_pareto_front_on_the_toy_env(tmp_path):
    """`momarl front` steers by preference vectors of the env's M = 2 and evaluates each policy exactly."""
    from momarl.launch.front import FrontConfig, run_front

    base = load_config(None, {"env": TOY, "params": {**SMALL, "iterations": 2}, "out": str(tmp_path),
                              "run_name": "f", "progress": False})
    cfg = FrontConfig(base=base, runs=2, workers=1, eval_episodes=10, reference_point=(-2.0, -2.0))
    assert [c.params.lambda_init for c in cfg.run_configs()] == [(0.0, 1.0), (1.0, 0.0)]
    front = run_front(cfg, log=lambda *_: None)
    points = front["points"] + front["dominated"]
    assert front["evaluation"] == "exact" and len(points) == 2
    assert all(len(p["J"]) == 2 and all(map(math.isfinite, p["J"])) for p in points)
    assert math.isfinite(front["hypervolume"]) and (tmp_path / "f" / "front.png").exists()
