"""The distributed algorithm's parts against independent truth (closed forms, brute force, exact MDP)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from momarl.coordinator_free.actor import policy_gradient_estimate
from momarl.coordinator_free.agent import DistributedAgent, EnvSpec, NeighbourRequest
from momarl.coordinator_free.consensus import metropolis_step
from momarl.coordinator_free.critic import SparseLinearQ
from momarl.coordinator_free.features import OneHotFeatures
from momarl.coordinator_free.graph import build_graph, grid, khop, line, metropolis_matrix, metropolis_row, ring
from momarl.coordinator_free.minnorm import min_norm_weights
from momarl.coordinator_free.params import AlgorithmParams
from momarl.coordinator_free.policy import score_function, softmax_policy
from momarl.coordinator_free.schedule import MessageSchedule
from momarl.env_server.path_network import PathNetworkEnv
from momarl.launch.engine import DistributedEngine, run_lockstep
from momarl.launch.memory_exchange import InMemoryTransport


def test_one_hot_keys_are_a_bijection_onto_0_to_d():
    f = OneHotFeatures(n_members=3, n_local_states=4, n_local_actions=2)
    combos = np.array(list(itertools.product(range(4), range(4), range(4), range(2))))
    keys = f.keys(combos[:, :3], combos[:, 3])
    assert f.dim == 4**3 * 2
    assert sorted(keys.tolist()) == list(range(f.dim))


def test_one_hot_refuses_keys_that_overflow():
    with pytest.raises(ValueError, match="does not fit"):
        OneHotFeatures(n_members=20, n_local_states=18, n_local_actions=4)


def test_td0_converges_to_closed_form_on_absorbing_chain():
    # Key 0 -> key 1 -> key 1 -> ... with reward 1 at key 0 and 0.5 at key 1:
    # Q(1) = 0.5 / (1 - g), Q(0) = 1 + g Q(1).
    g = np.array([0.9, 0.5])
    q = SparseLinearQ(2)
    keys = np.array([[0] + [1] * 59])[..., None]
    rbar = np.zeros((1, 60, 2))
    rbar[0, 0] = 1.0
    rbar[0, 1:] = 0.5
    for _ in range(400):
        q.td0(keys, rbar, g, eta=0.1)
    q1 = 0.5 / (1 - g)
    np.testing.assert_allclose(q.weights_of(np.array([1]))[:, 0], q1, rtol=1e-6)
    np.testing.assert_allclose(q.weights_of(np.array([0]))[:, 0], 1 + g * q1, rtol=1e-6)
    assert q.weights_of(np.array([7]))[:, 0].tolist() == [0.0, 0.0]  # unseen key: w = 0


def test_td0_multi_hot_is_sum_of_active_weights():
    q = SparseLinearQ(1)
    keys = np.array([[[0, 5], [0, 6]]])
    q.td0(keys, np.array([[[1.0], [0.0]]]), np.array([0.9]), eta=0.5)
    # delta = 0 - 1 - 0.9*0 = -1 ; each of the 2 active weights moves by 0.5 / 2: Q(first) = 0.5
    np.testing.assert_allclose(q.values(keys)[0, 0], [0.5, 0.25])


def test_policy_gradient_estimate_matches_dense_formula_14():
    rng = np.random.default_rng(3)
    s_n, a_n, b, h, m = 5, 3, 4, 6, 2
    theta = rng.normal(size=(s_n, a_n))
    states = rng.integers(0, s_n, size=(b, h))
    actions = rng.integers(0, a_n, size=(b, h))
    q = rng.normal(size=(m, b, h))
    gamma = np.array([0.9, 0.7])
    got = policy_gradient_estimate(theta, states, actions, q, gamma)
    want = np.zeros((m, s_n, a_n))
    for mm in range(m):
        running = np.zeros((s_n, a_n))
        for bb in range(b):  # eq. (13): running mean over episodes
            ghat = sum(gamma[mm] ** hh * q[mm, bb, hh] * score_function(theta, states[bb, hh], actions[bb, hh])
                       for hh in range(h))
            running = bb / (bb + 1) * running + ghat / (bb + 1)
        want[mm] = running
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_score_function_is_gradient_of_log_softmax():
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(3, 4))
    eps = 1e-6
    for s, a in [(0, 1), (2, 3)]:
        num = np.zeros_like(theta)
        for idx in np.ndindex(theta.shape):
            d = np.zeros_like(theta)
            d[idx] = eps
            num[idx] = (np.log(softmax_policy(theta + d)[s, a]) - np.log(softmax_policy(theta - d)[s, a])) / (2 * eps)
        np.testing.assert_allclose(score_function(theta, s, a), num, atol=1e-8)


@pytest.mark.parametrize("graph", [ring(7), line(5), grid(9), build_graph("random_geometric", 12, radius=0.5, seed=2)])
def test_metropolis_rounds_reach_the_average(graph):
    rng = np.random.default_rng(1)
    values = {i: rng.normal(size=3) for i in range(graph.n)}
    target = np.mean(list(values.values()), axis=0)
    rows = [metropolis_row(graph, i) for i in range(graph.n)]
    for _ in range(600):
        values = {i: metropolis_step(i, values[i], {j: values[j] for j in graph.neighbours(i)}, rows[i])
                  for i in range(graph.n)}
        # the sum is invariant under a doubly stochastic matrix
        np.testing.assert_allclose(np.sum(list(values.values()), axis=0), graph.n * target, atol=1e-9)
    for v in values.values():
        np.testing.assert_allclose(v, target, atol=1e-8)
    np.testing.assert_allclose(metropolis_matrix(graph).sum(axis=1), 1.0)


def _lambda_hats(graph, g_local, params):
    """Run only the lambda-hat step (Algorithm 2 or Gram mode) of every agent through the transport."""
    m, s, a = g_local[0].shape
    spec = EnvSpec(graph.n, s, a, (0.9,) * m)
    agents = [DistributedAgent(i, graph, spec, params, seed=0) for i in range(graph.n)]
    transport = InMemoryTransport(graph.n, [ag.neighbours for ag in agents])

    def serve(reqs):
        assert all(isinstance(r, NeighbourRequest) for r in reqs)
        inbox = transport.exchange({i: r.outgoing for i, r in enumerate(reqs)})
        return [inbox[i] for i in range(len(reqs))]

    method = "_algorithm2" if params.consensus == "algorithm2" else "_gram_mode"
    gens = [getattr(ag, method)(1, g_local[i].reshape(m, -1)) for i, ag in enumerate(agents)]
    return np.array([lam_hat for lam_hat, _ in run_lockstep(gens, serve)]), transport  # (lambda-hat, lambda_{t-1})


def _random_local_gradients(n, m=3, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(m, 1, 2, 3))
    return [base[:, 0] + 0.7 * rng.normal(size=(m, 2, 3)) for _ in range(n)]


def test_algorithm2_approaches_exact_min_norm_as_k_and_l_grow():
    """Proposition 1(iii): J^g(lambda_hat) - J^g(lambda*) <= 4 L^g / (K + 1), and -> 0."""
    graph = ring(6)
    g_local = _random_local_gradients(6)
    g_full = np.concatenate([g.reshape(3, -1) for g in g_local], axis=1)
    gram = g_full @ g_full.T
    lam_star, j_star = min_norm_weights(gram)
    lip = 2 * np.linalg.svd(g_full, compute_uv=False)[0] ** 2
    gaps = []
    for k_lambda in (2, 10, 50, 200):
        params = AlgorithmParams(k_lambda=k_lambda, consensus_rounds=150)
        lam_hats, _ = _lambda_hats(graph, g_local, params)
        assert np.abs(lam_hats - lam_hats[0]).max() < 1e-9  # (near-)exact consensus: agents agree
        gap = float(lam_hats[0] @ gram @ lam_hats[0] - j_star)
        assert -1e-9 <= gap <= 4 * lip / (k_lambda + 1)
        gaps.append(gap)
    assert gaps[-1] < 0.05 * gaps[0] or gaps[-1] < 1e-6
    assert gaps[-1] < 1e-2 * j_star + 1e-6
    # with few rounds the agents disagree: consensus is really what makes them agree
    lam_few, _ = _lambda_hats(graph, g_local, AlgorithmParams(k_lambda=10, consensus_rounds=1))
    assert np.abs(lam_few - lam_few.mean(axis=0)).max() > 1e-6


def test_gram_mode_gives_algorithm2_lambda_hat_with_far_fewer_rounds():
    graph = grid(6)
    g_local = _random_local_gradients(6, seed=5)
    p2 = AlgorithmParams(k_lambda=20, consensus_rounds=200)
    lam2, t2 = _lambda_hats(graph, g_local, p2)
    pg = AlgorithmParams(k_lambda=20, consensus_rounds=200, consensus="gram")
    lamg, tg = _lambda_hats(graph, g_local, pg)
    np.testing.assert_allclose(lamg, lam2, atol=1e-9)
    assert t2.messages_sent.sum() == 20 * tg.messages_sent.sum()  # K_lambda times fewer rounds (M runs batched)
    lam_exact, _ = _lambda_hats(graph, g_local, AlgorithmParams(consensus_rounds=200, consensus="gram",
                                                                gram_solver="exact"))
    g_full = np.concatenate([g.reshape(3, -1) for g in g_local], axis=1)
    np.testing.assert_allclose(lam_exact[0], min_norm_weights(g_full @ g_full.T)[0], atol=1e-7)


def _tiny_params(**kw):
    base = dict(iterations=3, horizon=6, actor_episodes=3, critic_episodes=3, consensus_rounds=4, k_lambda=3)
    base.update(kw)
    return AlgorithmParams(**base)


def test_same_seed_same_theta_bit_for_bit_and_other_seed_differs():
    env = PathNetworkEnv(n_agents=5)
    thetas = []
    for seed in (7, 7, 8):
        eng = DistributedEngine(env, _tiny_params(), seed)
        for t in (1, 2, 3):
            eng.run_iteration(t)
        thetas.append(eng.theta())
    assert np.array_equal(thetas[0], thetas[1])
    assert not np.array_equal(thetas[0], thetas[2])


@pytest.mark.parametrize("graph,kappa", [(line(6), 2), (grid(9), 2), (ring(8), 3), (line(4), 0)])
def test_relay_delivers_exactly_the_kappa_hop_trajectories(graph, kappa):
    env = PathNetworkEnv(n_agents=graph.n, graph=graph)
    eng = DistributedEngine(env, _tiny_params(kappa=kappa), 0)
    seen = []
    real_step = eng.server.step

    def recording_step(actions):
        seen.append(eng.server._states.copy())
        return real_step(actions)

    eng.server.step = recording_step
    eng.run_iteration(1)
    joint = np.stack(seen, axis=1)  # (E, H, N): the joint states the env really had
    for agent in eng.agents:
        members = khop(graph, agent.id, kappa)
        assert agent.members == members
        np.testing.assert_array_equal(agent.last_member_states, joint[:, :, list(members)])


def test_checkpoint_restore_continues_bit_for_bit():
    from momarl.agent_node.runtime import wire

    env = PathNetworkEnv(n_agents=4)
    params = _tiny_params(iterations=4)
    ref = DistributedEngine(env, params, 5)
    for t in range(1, 5):
        ref.run_iteration(t)
    eng = DistributedEngine(env, params, 5)
    for t in (1, 2):
        eng.run_iteration(t)
    # "crash" every agent after iteration 2: rebuild from checkpoints that went through the wire codec
    ckpts = [wire.unpack(wire.pack(a.checkpoint())) for a in eng.agents]
    fresh = DistributedEngine(env, params, 5)
    fresh.server = eng.server  # the env server keeps running
    for agent, ck in zip(fresh.agents, ckpts, strict=True):
        agent.restore(ck)
        assert agent.completed_iterations == 2
    for t in (3, 4):
        fresh.run_iteration(t)
    assert np.array_equal(fresh.theta(), ref.theta())
    with pytest.raises(ValueError, match="given to agent"):
        fresh.agents[1].restore(ckpts[0])


@pytest.mark.parametrize("consensus", ["algorithm2", "gram"])
@pytest.mark.parametrize("protocol", ["ratio", "metropolis"])
@pytest.mark.parametrize("lambda_consensus", [True, False])
def test_consensus_payload_has_the_schedules_shape(consensus, protocol, lambda_consensus):
    """What the agent averages is what the schedule (and so the protocol's validation) says it is."""
    params = AlgorithmParams(consensus=consensus, consensus_protocol=protocol, lambda_consensus=lambda_consensus)
    graph = ring(4)
    spec = EnvSpec(4, 5, 2, (0.9,) * 3)
    agent = DistributedAgent(1, graph, spec, params, seed=0)
    g_flat = np.random.default_rng(0).normal(size=(3, 10))
    gen = agent._algorithm2(1, g_flat) if consensus == "algorithm2" else agent._gram_mode(1, g_flat)
    req = next(gen)
    body = req.outgoing[0]
    value = body["sy"] if protocol == "ratio" else body["y" if consensus == "algorithm2" else "G"]
    want = MessageSchedule.of(params, 5, 2).consensus_shape(3)
    assert np.shape(value) == want
    assert want == {("algorithm2", True): (6,), ("algorithm2", False): (3,), ("gram", True): (4, 3),
                    ("gram", False): (3, 3)}[(consensus, lambda_consensus)]
