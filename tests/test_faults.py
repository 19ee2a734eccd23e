"""Fault model, robust ratio consensus and the algorithm under injected faults (in-process engine)."""

from __future__ import annotations

import numpy as np
import pytest

from momarl.agent_node.runtime.config import load_config
from momarl.agent_node.runtime.faults import FaultConfig, FaultModel, LinkFaults, Partition
from momarl.coordinator_free.consensus import RatioConsensus, metropolis_step
from momarl.coordinator_free.graph import metropolis_row, ring
from momarl.coordinator_free.params import AlgorithmParams
from momarl.env_server.path_network import PathNetworkEnv
from momarl.launch.engine import DistributedEngine


def _run_consensus(protocol: str, graph, values: dict[int, np.ndarray], model: FaultModel, rounds: int,
                   check_mass: bool = False):
    n = graph.n
    total = np.sum(list(values.values()), axis=0)
    if protocol == "ratio":
        nodes = {i: RatioConsensus(i, graph.neighbours(i), values[i]) for i in range(n)}
        for rnd in range(rounds):
            msgs = {i: nodes[i].message() for i in range(n)}
            for i in range(n):
                got = {j: msgs[j] for j in graph.neighbours(i) if model.delivered_in_round(j, i, 1, "alg2", rnd)}
                nodes[i].receive(got)
            if check_mass:
                # sum_i y_i + mass still in transit on every link (sigma_j - rho_ij) = initial total
                in_transit = sum(nodes[j].sigma_y - nodes[i].rho_y[j] for i in range(n) for j in graph.neighbours(i))
                np.testing.assert_allclose(sum(nodes[i].y for i in range(n)) + in_transit, total, atol=1e-9)
                z_transit = sum(nodes[j].sigma_z - nodes[i].rho_z[j] for i in range(n) for j in graph.neighbours(i))
                assert abs(sum(nodes[i].z for i in range(n)) + z_transit - n) < 1e-9
        return {i: nodes[i].estimate() for i in range(n)}
    rows = [metropolis_row(graph, i) for i in range(n)]
    last: dict[tuple[int, int], np.ndarray] = {}
    for rnd in range(rounds):
        new = {}
        for i in range(n):
            for j in graph.neighbours(i):
                if model.delivered_in_round(j, i, 1, "alg2", rnd):
                    last[(i, j)] = values[j]
            new[i] = metropolis_step(i, values[i], {j: last.get((i, j), values[i]) for j in graph.neighbours(i)},
                                     rows[i])
        values = new
    return values


def test_ratio_consensus_exact_under_30pct_drops_and_metropolis_is_biased():
    graph = ring(10)
    rng = np.random.default_rng(0)
    values = {i: rng.normal(size=3) * (1 + i) for i in range(10)}
    target = np.mean(list(values.values()), axis=0)
    faults = FaultConfig(seed=4, links=LinkFaults(drop=0.3))
    ratio = _run_consensus("ratio", graph, values, FaultModel(faults, 10, graph.edges), 400, check_mass=True)
    ratio_err = max(np.abs(v - target).max() for v in ratio.values())
    assert ratio_err < 1e-8, ratio_err
    metro = _run_consensus("metropolis", graph, values, FaultModel(faults, 10, graph.edges), 400)
    spread = max(np.abs(v - metro[0]).max() for v in metro.values())
    metro_err = max(np.abs(v - target).max() for v in metro.values())
    assert spread < 1e-6  # it does agree ...
    assert metro_err > 1e-3, metro_err  # ... on the wrong value: stale values break the doubly stochastic sum
    # without faults both are exact
    clean = FaultModel(FaultConfig(), 10, graph.edges)
    exact = _run_consensus("metropolis", graph, values, clean, 400)
    assert max(np.abs(v - target).max() for v in exact.values()) < 1e-8


def test_ratio_consensus_ignores_duplicates_and_stale_sums():
    node = RatioConsensus(0, (1,), np.array([1.0]))
    other = RatioConsensus(1, (0,), np.array([3.0]))
    node.message()
    m1 = other.message()
    node.receive({1: m1})
    y_after = node.y.copy()
    node.receive({1: m1})  # duplicate
    assert np.array_equal(node.y, y_after)
    m2 = other.message()
    node.receive({1: m2})
    node.receive({1: m1})  # out of date, after a newer one
    np.testing.assert_allclose(node.y, y_after + (m2["sy"] - m1["sy"]))


def test_fault_decisions_do_not_depend_on_call_order():
    cfg = FaultConfig(seed=9, links=LinkFaults(drop=0.4, delay_ms=20, jitter_ms=10, duplicate=0.2))
    keys = [(i, (i + 1) % 5, t, ph, r) for i in range(5) for t in (1, 2) for ph in ("relay", "alg2") for r in range(6)]
    a = FaultModel(cfg, 5)
    b = FaultModel(cfg, 5)
    fa = {k: a.fate(*k) for k in keys}
    fb = {k: b.fate(*k) for k in reversed(keys)}
    assert fa == fb
    lost = sum(1 for v in fa.values() if not v) / len(fa)
    assert 0.25 < lost < 0.55  # ~40% dropped
    assert all(0.02 <= d <= 0.03 for v in fa.values() for d in v)
    assert any(len(v) == 2 for v in fa.values())  # duplicates happen


def test_partition_cuts_exactly_the_crossing_edges_during_its_interval():
    graph = ring(8)
    model = FaultModel(FaultConfig(partitions=[Partition(start=3, end=5, halves=True)]), 8, graph.edges)
    crossing = {(3, 4), (0, 7)}
    for t in range(1, 7):
        for i, j in graph.edges:
            down = model.partitioned(i, j, t) and model.partitioned(j, i, t)
            assert down == ((i, j) in crossing and 3 <= t < 5)


def _params(**kw):
    base = dict(iterations=6, horizon=6, actor_episodes=3, critic_episodes=3, consensus_rounds=30, k_lambda=5)
    base.update(kw)
    return AlgorithmParams(**base)


def _train(env, params, seed, faults):
    eng = DistributedEngine(env, params, seed, faults)
    recs = [eng.run_iteration(t) for t in range(1, params.iterations + 1)]
    return eng, recs


def test_fault_scenario_replays_exactly_from_its_seed():
    env = PathNetworkEnv(n_agents=6)
    faults = FaultConfig(seed=3, links=LinkFaults(drop=0.2, delay_ms=20, jitter_ms=10),
                         partitions=[Partition(start=2, end=4, halves=True)], round_timeout_ms=25)
    e1, r1 = _train(env, _params(), 1, faults)
    e2, r2 = _train(env, _params(), 1, faults)
    assert np.array_equal(e1.theta(), e2.theta())
    assert [r.messages_lost for r in r1] == [r.messages_lost for r in r2]
    assert sum(r.messages_lost for r in r1) > 0
    e3, _ = _train(env, _params(), 1, faults.model_copy(update={"seed": 4}))
    assert not np.array_equal(e1.theta(), e3.theta())


def test_training_with_30pct_drops_keeps_lambda_agreement_with_ratio_consensus():
    env = PathNetworkEnv(n_agents=10)
    faults = FaultConfig(seed=1, links=LinkFaults(drop=0.3))
    _, recs = _train(env, _params(consensus_rounds=150), 0, faults)
    assert all(r.messages_lost > 0 for r in recs)
    assert max(r.lam_disagreement for r in recs) < 1e-3
    assert max(r.consensus_disagreement for r in recs) < 1e-5
    # (A comparison with Metropolis here, on lambda-hat's disagreement in Gram mode, was vacuous: both were exactly
    # 0, and Metropolis agrees under loss too, on a biased value. Its bias is shown where the exact average is
    # known: test_ratio_consensus_exact_under_30pct_drops_and_metropolis_is_biased.)


def test_a_tied_frank_wolfe_step_under_drops_gives_one_lambda_hat(monkeypatch):
    """Measured in bench_faults (seed 2, 30 % drops, L = 150): at t = 1 two entries of y are exactly tied in
    several Frank-Wolfe steps; with a plain argmin, consensus errors of ~1e-10 split the agents between the two
    vertices (lambda-hat disagreement 0.2 at t = 1), and (17) keeps that split to the end. The tie arises with the
    actor estimate as printed (actor_baseline = "none"), the setting it was found in."""
    from momarl.coordinator_free import minnorm

    env = PathNetworkEnv(n_agents=10)
    faults = FaultConfig(seed=2, links=LinkFaults(drop=0.3))
    params = AlgorithmParams(iterations=1, consensus_rounds=150, actor_baseline="none")  # the defaults otherwise
    _, recs = _train(env, params, 2, faults)
    assert recs[0].messages_lost > 0
    assert recs[0].lam_disagreement < 1e-9
    monkeypatch.setattr(minnorm, "FW_TIE_RTOL", 0.0)  # the control: a plain argmin
    _, recs = _train(env, params, 2, faults)
    assert recs[0].lam_disagreement > 0.1


def test_partition_then_heal_lambdas_agree_again():
    env = PathNetworkEnv(n_agents=10)
    faults = FaultConfig(partitions=[Partition(start=2, end=4, halves=True)])
    params = _params(consensus="gram", gram_solver="exact", consensus_rounds=150)
    _, recs = _train(env, params, 0, faults)
    during = [r.consensus_disagreement for r in recs if 2 <= r.t < 4]
    after = [r.consensus_disagreement for r in recs if r.t >= 4]
    assert min(during) > 1e-2  # each half averaged its own Gram matrices
    assert max(after) < 1e-6
    assert max(r.lam_disagreement for r in recs if r.t >= 4) < 1e-4


def test_fault_flags_reach_the_config():
    from momarl.launch.cli import build_parser
    from momarl.launch.flags import overrides, parse_duration_ms

    args = build_parser().parse_args(["train", "--drop", "0.2", "--delay", "20ms", "--jitter", "0.01s"])
    cfg = load_config(None, overrides(args))
    assert cfg.faults.links == LinkFaults(drop=0.2, delay_ms=20.0, jitter_ms=10.0)
    assert parse_duration_ms("5", "--delay") == 5.0
    with pytest.raises(Exception, match="cannot read a duration"):
        parse_duration_ms("fast", "--delay")


def _lambda_spread(eng) -> float:
    lam = np.array([a.lam for a in eng.agents])
    return float(np.abs(lam - lam.mean(axis=0)).sum(axis=1).max())


@pytest.mark.parametrize("consensus", ["algorithm2", "gram"])
def test_lambda_consensus_averages_lambdas_that_split_under_drops(consensus):
    """params.lambda_consensus: lambda_{i,t-1} rides along in the iteration's consensus runs and update (17)
    starts from its estimate. Lambdas set apart by hand (as a Frank-Wolfe split under loss leaves them) are
    averaged under 30 % drops, their mean kept (ratio consensus preserves mass); without it (17) keeps
    1 - eta_lambda,1 = 3/4 of the spread."""
    env = PathNetworkEnv(n_agents=10)
    faults = FaultConfig(seed=1, links=LinkFaults(drop=0.3))
    start = np.random.default_rng(0).dirichlet(np.ones(3), size=10)
    tol = 1e-4 if consensus == "algorithm2" else 2e-3  # K_lambda runs of L rounds vs Gram mode's one run
    spread0 = float(np.abs(start - start.mean(axis=0)).sum(axis=1).max())
    out = {}
    for on in (True, False):
        eng = DistributedEngine(env, _params(lambda_consensus=on, consensus=consensus, consensus_rounds=60), 0,
                                faults)
        for agent, lam in zip(eng.agents, start, strict=True):
            agent.lam = lam.copy()
        rec = eng.run_iteration(1)
        assert rec.messages_lost > 0 and rec.lam_disagreement < 1e-6  # the lambda-hats agree in both
        lam_hat = np.mean([a.last_report.lambda_hat for a in eng.agents], axis=0)
        out[on] = _lambda_spread(eng)
        if on:  # lambda_1 = 3/4 mean(lambda_0) + 1/4 lambda-hat_1 at every agent
            for agent in eng.agents:
                np.testing.assert_allclose(agent.lam, 0.75 * start.mean(axis=0) + 0.25 * lam_hat, atol=tol)
    assert out[True] < tol and out[False] == pytest.approx(0.75 * spread0, rel=1e-9), (out, spread0)


def test_lambda_consensus_changes_only_rounding_where_the_lambda_hats_agree():
    env = PathNetworkEnv(n_agents=6)
    on, recs_on = _train(env, _params(), 3, None)
    off, recs_off = _train(env, _params(lambda_consensus=False), 3, None)
    assert max(r.lam_disagreement for r in recs_on + recs_off) < 1e-12  # no Frank-Wolfe split in this run
    assert _lambda_spread(on) < 1e-13 and _lambda_spread(off) < 1e-13  # rounding only
    np.testing.assert_allclose([a.lam for a in on.agents], [a.lam for a in off.agents], rtol=0, atol=1e-12)
    np.testing.assert_allclose(on.theta(), off.theta(), rtol=0, atol=1e-9)
