"""The trust region on the policy change (AlgorithmParams.max_policy_kl) against independent truth:
scipy's KL divergence for the line search, and the exact joint-MDP evaluator for what it does to learning."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import rel_entr, softmax

from momarl.coordinator_free.exact import JointMDP, evaluate, pareto_stationarity
from momarl.coordinator_free.graph import ring
from momarl.coordinator_free.minnorm import min_norm_weights
from momarl.coordinator_free.params import PRESETS, AlgorithmParams
from momarl.coordinator_free.policy import kl_trust_region_scale, max_state_kl
from momarl.env_server.path_network import PathNetworkEnv
from momarl.launch.engine import DistributedEngine


def _kl_rows(theta: np.ndarray, new_theta: np.ndarray) -> np.ndarray:
    return rel_entr(softmax(theta, axis=-1), softmax(new_theta, axis=-1)).sum(axis=-1)


def test_max_state_kl_matches_scipy():
    rng = np.random.default_rng(0)
    theta, step = rng.normal(size=(18, 4)), 3.0 * rng.normal(size=(18, 4))
    for c in (0.0, 0.1, 1.0):
        assert max_state_kl(theta, step, c) == pytest.approx(_kl_rows(theta, theta + c * step).max(), abs=1e-12)


@pytest.mark.parametrize("max_kl", [1e-3, 0.05, 0.2, 1.0])
def test_scale_lands_on_the_trust_region_boundary(max_kl):
    rng = np.random.default_rng(1)
    clipped = 0
    for _ in range(20):
        theta = rng.normal(size=(18, 4)) * rng.uniform(0, 5)
        step = rng.normal(size=(18, 4)) * rng.uniform(0.1, 10)
        step[rng.random(18) < 0.5] = 0.0  # unvisited states: no gradient
        c = kl_trust_region_scale(theta, step, max_kl)
        full = _kl_rows(theta, theta + step).max()
        if full <= max_kl:
            assert c == 1.0
            continue
        assert 0.0 < c < 1.0
        clipped += 1
        kl_c = _kl_rows(theta, theta + c * step).max()
        assert kl_c <= max_kl * (1 + 1e-9)
        assert kl_c >= max_kl * (1 - 1e-6)  # the largest such c, not just any
        assert _kl_rows(theta, theta + min(1.0, c * (1 + 1e-4)) * step).max() > max_kl
    assert clipped >= 5  # the boundary was tested, not only steps inside the region


def test_agents_respect_the_trust_region_and_the_first_step_is_clipped():
    """N = 3 ring, defaults: no agent's policy moves by more than max_policy_kl (max over states) in an
    iteration; at t = 1 the plain step eta_theta g_{i,1} would exceed it for some agent (clipped to c = 0.76 on
    this seed; without the actor's baseline, whose estimate is noisier, to c = 0.22)."""
    env = PathNetworkEnv(n_agents=3, graph=ring(3))
    params = AlgorithmParams(iterations=8)
    eng = DistributedEngine(env, params, seed=2)
    for t in range(1, params.iterations + 1):
        before = eng.theta()
        eng.run_iteration(t)
        after = eng.theta()
        for i, agent in enumerate(eng.agents):
            assert _kl_rows(before[i], after[i]).max() <= params.max_policy_kl * (1 + 1e-9)
            if agent.last_report.step_scale < 1.0:  # clipped: on the boundary
                assert _kl_rows(before[i], after[i]).max() == pytest.approx(params.max_policy_kl, rel=1e-6)
        if t == 1:
            assert min(a.last_report.step_scale for a in eng.agents) < 0.9


def _exact_reference(mdp: JointMDP, theta0: np.ndarray, params: AlgorithmParams, tol: float = 1e-7) -> np.ndarray:
    """Exact multi-gradient ascent from theta0 with update (17)'s schedule (as benchmarks/bench_small_n.py)."""
    theta, lam = theta0.copy(), np.full(3, 1.0 / 3)
    for step in range(1, 20_001):
        ev = evaluate(mdp, theta)
        flat = ev.grad.reshape(3, -1)
        lam_hat, ps = min_norm_weights(flat @ flat.T)
        if ps <= tol:
            return lam, ev.J
        eta = params.eta_lambda_at(step)
        lam = (1 - eta) * lam + eta * lam_hat
        theta = theta + params.eta_theta * np.tensordot(lam, ev.grad, axes=1)
    raise AssertionError("the exact reference did not converge")


def test_trust_region_prevents_the_n3_collapse_of_seed_2():
    """Seed 2 on the N = 3 ring: the plain update (18) falls into a saturated poor policy (exact J far below
    the exact-gradient reference although Pareto-stationary); with the trust region it closes >= 90 % of the
    gap to the reference and is Pareto-stationary (<= 1e-3), both by exact evaluation.

    The plain run is stopped at t = 50 of the default T = 300 run, where its outcome is settled (exact evaluation
    every 25 iterations: below the start from t = 25 to t = 300, at -1.49 of the gap at t = 50 and 300). The
    trust region's run is checked at the end, t = 300: its path there depends on the machine at rounding level
    (numpy's SIMD dispatch): on one CPU it is at 0.998 of the gap at t = 150 and 1.000 from t = 175 on, on one
    with AVX-512 at 0.996 (t = 150), 0.917 (175, stationarity 4.5e-3), 0.663 (225), then 0.998, 1.000 and 1.0005
    at t = 250, 275, 300 (stationarity 9e-8 at the end).

    With update (17) on each agent's own lambda (lambda_consensus = False) and the actor estimate (14) without a
    baseline (actor_baseline = "none"), the setting this seed was found in:
    the runs are chaotic after t ~ 40 (a rounding-level change of lambda, which is all lambda_consensus makes on
    a 3-ring, gives another run; docs/BENCHMARKS.md, "lambda_consensus at N = 3"), so a seed-level test pins the
    setting."""
    env = PathNetworkEnv(n_agents=3, graph=ring(3))
    mdp = JointMDP(env)
    finals = {}
    for kl, stop in (("off", 50), (0.2, 300)):
        params = AlgorithmParams(max_policy_kl=kl, lambda_consensus=False, actor_baseline="none")
        assert params.iterations == 300  # the schedules of the default run
        eng = DistributedEngine(env, params, seed=2)
        theta0 = eng.theta()
        for t in range(1, stop + 1):
            eng.run_iteration(t)
        finals[kl] = evaluate(mdp, eng.theta())
    lam_ref, j_ref = _exact_reference(mdp, theta0, AlgorithmParams())
    j0 = evaluate(mdp, theta0).J

    def gap(j):
        return float(lam_ref @ (j - j0) / (lam_ref @ (j_ref - j0)))

    assert gap(finals["off"].J) < 0.0  # the control: without the trust region this seed collapses
    assert gap(finals[0.2].J) >= 0.9
    assert pareto_stationarity(finals[0.2].grad)[0] <= 1e-3


def test_paper_preset_resolves_to_the_printed_algorithm():
    p = AlgorithmParams.preset("paper")
    assert (p.eta_w_schedule, p.critic_warm_start, p.consensus, p.consensus_protocol, p.max_policy_kl,
            p.eta_lambda, p.output_iterate, p.actor_baseline) == ("constant", False, "algorithm2", "metropolis", "off",
                                                                  "inverse_square", "uniform", "none")
    assert p.keep_uniform_iterate
    assert not p.lambda_consensus and AlgorithmParams().lambda_consensus  # (17) on each agent's own lambda
    assert AlgorithmParams.preset("paper", iterations=7).iterations == 7
    assert AlgorithmParams.preset("default") == AlgorithmParams()
    assert set(PRESETS) == {"default", "paper"}
    with pytest.raises(ValueError, match="preset must be one of"):
        AlgorithmParams.preset("papr")


@pytest.mark.parametrize("bad", [dict(max_policy_kl=0.0), dict(max_policy_kl=-1.0), dict(max_policy_kl="none"),
                                 dict(output_iterate="best"),
                                 dict(output_iterate="uniform", keep_uniform_iterate=False)])
def test_invalid_trust_region_and_output_settings_are_refused(bad):
    with pytest.raises(ValueError):
        AlgorithmParams(**bad)
