"""params.lambda_init: the start lambda_{i,0} of update (17), the steering of `momarl front --steer preference`."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import SMALL

from momarl.agent_node.runtime.config import UserError, load_config
from momarl.env_server.factory import build_env
from momarl.launch.engine import DistributedEngine
from momarl.launch.front import FrontConfig

SMALL_T2 = {**SMALL, "iterations": 2}


def test_lambda_init_is_validated():
    for bad in ([0.5, 0.6, -0.1], [0.5, 0.6, 0.1]):
        with pytest.raises(UserError, match="lambda_init"):
            load_config(None, {"params": {"lambda_init": bad}})
    with pytest.raises(UserError, match="M = 3 objectives"):
        load_config(None, {"params": {"lambda_init": [0.5, 0.5]}})


def test_update_17_starts_from_lambda_init():
    """lambda_{i,1} = lambda_init, then lambda_{i,t+1} = (1 - eta_t) lambda_{i,t} + eta_t lambda-hat_{i,t} with
    eta_t = 1/(t+1)^2 (checked against the reports), and the uniform default is unchanged."""
    w = (0.7, 0.2, 0.1)
    cfg = load_config(None, {"env": {"n_agents": 3}, "params": {**SMALL_T2, "lambda_init": list(w)}})
    eng = DistributedEngine(build_env(cfg.env), cfg.params, cfg.seed)
    assert all(np.array_equal(a.lam, np.array(w)) for a in eng.agents)
    lam = np.tile(np.array(w), (3, 1))
    for t in (1, 2):
        eng.run_iteration(t)
        eta = 1.0 / (t + 1) ** 2
        lam = np.array([(1 - eta) * lam[i] + eta * a.last_report.lambda_hat for i, a in enumerate(eng.agents)])
        assert np.allclose([a.lam for a in eng.agents], lam, atol=1e-15)
    default = DistributedEngine(build_env(cfg.env), load_config(None, {"params": SMALL_T2}).params, 0)
    assert np.array_equal(default.agents[0].lam, np.full(3, 1 / 3))


def test_front_preference_steering_gives_each_run_a_lattice_point():
    base = load_config(None, {"env": {"n_agents": 3}, "params": SMALL_T2})
    cfgs = FrontConfig(base=base, runs=7, steer="preference", preference_divisions=2).run_configs()
    prefs = [c.params.lambda_init for c in cfgs]
    assert len(set(prefs[:6])) == 6 and prefs[6] == prefs[0]  # the 6 points of the D = 2 lattice, then again
    assert all(abs(sum(p) - 1) < 1e-12 and min(p) >= 0 for p in prefs)
    assert [c.seed for c in cfgs] == list(range(7))
    assert all(c.params.lambda_init is None for c in FrontConfig(base=base, runs=3, steer="seeds").run_configs())
    three = [c.params.lambda_init for c in FrontConfig(base=base, runs=3, steer="preference",
                                                         preference_divisions=2).run_configs()]
    assert len(set(three)) == 3  # fewer runs than points: spread over the lattice, no repeats
