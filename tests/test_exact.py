"""Tests of coordinator_free.exact: exact J, grad J, grad J_app (8), Qhat (7), visitation, Theorem 1."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from momarl.coordinator_free.exact import (
    JointMDP,
    action_averaged_q,
    discounted_visitation,
    evaluate,
    grad_app,
    pareto_stationarity,
    truncation_bound,
    truncation_error,
)
from momarl.coordinator_free.graph import Graph, diameter, eccentricity, khop, line, ring
from momarl.coordinator_free.minnorm import min_norm_weights
from momarl.coordinator_free.policy import exploration_policy, softmax_policy
from momarl.env_server.path_network import PathNetworkEnv

# --------------------------------------------------------------------------------------- toy env


class ToyEnv:
    """3 local states, 2 actions, M = 2, with cycles (unlike the path network) and neighbour coupling.

    Action 1 moves s -> s+1 mod 3 with probability 0.8, or 0.3 if a 1-hop neighbour occupies the target;
    action 0 stays with probability 0.9 and resets to 0 otherwise. r^1 = [s_i = 2] - 0.3 a_i,
    r^2 = -0.5 (#neighbours on s_i) + 0.5 a_i [s_i = 0].
    """

    n_objectives = 2
    n_local_states = 3
    n_local_actions = 2
    interaction_hops = 1
    reward_bound = 1.5

    def __init__(self, graph: Graph, gamma=(0.9, 0.6)):
        self.n_agents = graph.n
        self.graph = graph
        self.gamma = np.asarray(gamma, dtype=np.float64)
        self._nb = [graph.neighbours(i) for i in range(graph.n)]

    def initial_states(self) -> np.ndarray:
        return np.arange(self.n_agents, dtype=np.int64) % 3

    def next_state_probs(self, states, actions):
        e, n = states.shape
        out = np.zeros((e, n, 3))
        rows = np.arange(e)
        for i in range(n):
            s, a = states[:, i], actions[:, i]
            tgt = (s + 1) % 3
            occupied = np.zeros(e, dtype=bool)
            for j in self._nb[i]:
                occupied |= states[:, j] == tgt
            p_move = np.where(occupied, 0.3, 0.8)
            mv = a == 1
            out[rows[mv], i, tgt[mv]] += p_move[mv]
            out[rows[mv], i, s[mv]] += 1.0 - p_move[mv]
            out[rows[~mv], i, s[~mv]] += 0.9
            out[rows[~mv], i, 0] += 0.1
        return out

    def rewards(self, states, actions):
        e, n = states.shape
        out = np.zeros((e, n, 2))
        for i in range(n):
            s, a = states[:, i], actions[:, i]
            crowd = np.zeros(e)
            for j in self._nb[i]:
                crowd += states[:, j] == s
            out[:, i, 0] = (s == 2) - 0.3 * a
            out[:, i, 1] = -0.5 * crowd + 0.5 * a * (s == 0)
        return out

    def step(self, states, actions, rng):
        p = self.next_state_probs(states, actions)
        u = rng.random(p.shape[:-1])[..., None]
        nxt = np.minimum((u >= np.cumsum(p, axis=-1)).sum(axis=-1), 2).astype(np.int64)
        return nxt, self.rewards(states, actions)


def _brute_force(env, probs, kappa):
    """Independent dense computation over all joint states AND joint actions (no factorization).

    Returns J (M,), grad (M, N, S, A), grad_app (M, N, S, A) for kappa, Qhat list over i of (M, |S|^N, A).
    """
    n, s_n, a_n, m_n = env.n_agents, env.n_local_states, env.n_local_actions, env.n_objectives
    states = list(itertools.product(range(s_n), repeat=n))
    acts = list(itertools.product(range(a_n), repeat=n))
    idx = {s: k for k, s in enumerate(states)}
    ns, na = len(states), len(acts)
    sa = np.array([s for s in states for _ in acts])
    aa = np.array([a for _ in states for a in acts])
    p_loc = env.next_state_probs(sa, aa).reshape(ns, na, n, s_n)
    r_loc = env.rewards(sa, aa).reshape(ns, na, n, m_n)
    p_joint = np.ones((ns, na, ns))
    for k, s2 in enumerate(states):
        for j in range(n):
            p_joint[:, :, k] *= p_loc[:, :, j, s2[j]]
    pi_joint = np.ones((ns, na))
    for k, s in enumerate(states):
        for q, a in enumerate(acts):
            pi_joint[k, q] = np.prod([probs[j, s[j], a[j]] for j in range(n)])
    p_pi = np.einsum("sa,sat->st", pi_joint, p_joint)
    s0 = idx[tuple(env.initial_states())]
    grad = np.zeros((m_n, n, s_n, a_n))
    gapp = np.zeros((m_n, n, s_n, a_n))
    j_val = np.zeros(m_n)
    qhats = [np.zeros((m_n, ns, a_n)) for _ in range(n)]
    for m in range(m_n):
        g = env.gamma[m]
        lhs = np.eye(ns) - g * p_pi
        mu = np.linalg.solve(lhs.T, np.eye(ns)[s0])

        def q_of(agent_set, m=m, g=g, lhs=lhs):
            r_sa = r_loc[:, :, list(agent_set), m].sum(axis=-1) / n
            v = np.linalg.solve(lhs, np.einsum("sa,sa->s", pi_joint, r_sa))
            return r_sa + g * p_joint @ v, v  # (ns, na)

        q_all, v_all = q_of(range(n))
        j_val[m] = v_all[s0]
        for i in range(n):
            for which, q in (("exact", q_all), ("app", q_of(khop(env.graph, i, kappa))[0])):
                # Average over a_{-i}: Qbar_i(s, a_i) = sum_{a: a_i} pi_{-i}(a_{-i} | s_{-i}) Q(s, a).
                qbar = np.zeros((ns, a_n))
                for k, s in enumerate(states):
                    for q_i, a in enumerate(acts):
                        w = pi_joint[k, q_i] / probs[i, s[i], a[i]]
                        qbar[k, a[i]] += w * q[k, q_i]
                if which == "app":
                    qhats[i][m] = qbar
                target = grad if which == "exact" else gapp
                for k, s in enumerate(states):
                    p_i = probs[i, s[i]]
                    target[m, i, s[i]] += mu[k] * p_i * (qbar[k] - p_i @ qbar[k])
    return j_val, grad, gapp, qhats, states


@pytest.mark.parametrize("graph", [ring(2), line(3)], ids=["ring2", "line3"])
def test_toy_against_brute_force(graph):
    env = ToyEnv(graph)
    mdp = JointMDP(env)
    assert mdp.n_states == 3**graph.n  # everything is reachable in the toy
    assert not mdp.upper_triangular  # cycles: exercises the general LU path
    rng = np.random.default_rng(5)
    theta = rng.normal(size=(graph.n, 3, 2)) * 0.7
    probs = softmax_policy(theta)
    for kappa in (0, 1):
        j_ref, g_ref, gapp_ref, qhat_ref, states = _brute_force(env, probs, kappa)
        ev = evaluate(mdp, theta)
        np.testing.assert_allclose(ev.J, j_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ev.grad, g_ref, atol=1e-12)
        np.testing.assert_allclose(grad_app(mdp, theta, kappa), gapp_ref, atol=1e-12)
        order = mdp.index(np.array(states))
        for i in range(graph.n):
            q = action_averaged_q(mdp, theta, i, kappa)
            np.testing.assert_allclose(q[:, order], qhat_ref[i], atol=1e-12)
    # kappa = 0 on a line genuinely differs from the exact gradient here.
    assert np.abs(grad_app(mdp, theta, 0) - ev.grad).max() > 1e-3


def _fd_check(mdp, theta, coords=None, eps=1e-5):
    ev = evaluate(mdp, theta)
    scale = np.abs(ev.grad).max()
    assert scale > 1e-3
    coords = list(np.ndindex(theta.shape)) if coords is None else coords
    for c in coords:
        tp, tm = theta.copy(), theta.copy()
        tp[c] += eps
        tm[c] -= eps
        fd = (evaluate(mdp, tp).J - evaluate(mdp, tm).J) / (2 * eps)
        np.testing.assert_allclose(ev.grad[(slice(None), *c)], fd, rtol=0, atol=1e-6 * scale)
    return ev


@pytest.fixture(scope="module")
def mdp_ring2():
    return JointMDP(PathNetworkEnv(2))


@pytest.fixture(scope="module")
def mdp_ring3():
    return JointMDP(PathNetworkEnv(3))


@pytest.fixture(scope="module")
def mdp_line4_mixed():
    return JointMDP(PathNetworkEnv(4, graph=line(4), gamma=(0.9, 0.5, 0.3)))


def test_grad_fd_ring2(mdp_ring2):
    theta = np.random.default_rng(0).normal(size=(2, 18, 4)) * 0.5
    _fd_check(mdp_ring2, theta)


def test_grad_fd_ring3(mdp_ring3):
    rng = np.random.default_rng(1)
    theta = rng.normal(size=(3, 18, 4)) * 0.5
    ev = evaluate(mdp_ring3, theta)
    # Coordinates where the gradient is largest, plus random ones (many are exactly 0: unreachable s_i).
    big = np.argsort(np.abs(ev.grad).max(axis=0).ravel())[::-1][:40]
    rand = rng.choice(theta.size, size=40, replace=False)
    coords = [np.unravel_index(k, theta.shape) for k in np.unique(np.concatenate([big, rand]))]
    _fd_check(mdp_ring3, theta, coords)
    # Random directional derivatives cover all coordinates at once.
    for _ in range(3):
        d = rng.normal(size=theta.shape)
        eps = 1e-5
        fd = (evaluate(mdp_ring3, theta + eps * d).J - evaluate(mdp_ring3, theta - eps * d).J) / (2 * eps)
        np.testing.assert_allclose(np.tensordot(ev.grad, d, axes=3), fd, rtol=1e-6)


def test_grad_fd_mixed_gammas(mdp_line4_mixed):
    """Per-objective discounts: every objective uses its own gamma^m (and its own LU)."""
    rng = np.random.default_rng(2)
    theta = rng.normal(size=(4, 18, 4)) * 0.5
    ev = evaluate(mdp_line4_mixed, theta)
    eps = 1e-5
    for _ in range(2):
        d = rng.normal(size=theta.shape)
        fd = (evaluate(mdp_line4_mixed, theta + eps * d).J - evaluate(mdp_line4_mixed, theta - eps * d).J) / (
            2 * eps
        )
        np.testing.assert_allclose(np.tensordot(ev.grad, d, axes=3), fd, rtol=1e-6)


@pytest.mark.parametrize("gamma", [(0.9, 0.9, 0.9), (0.9, 0.5, 0.3)])
def test_closed_form_single_agent(gamma):
    """N = 1, always action 1: b1 -> c1 -> d1 -> e1, rewards -0.5, -0.5, -0.5 + bonus_m [m = 1], then 0."""
    env = PathNetworkEnv(1, gamma=gamma)
    mdp = JointMDP(env)
    g = np.asarray(gamma)
    expected = -0.5 - 0.5 * g + g**2 * (-0.5 + np.array([0.5, 0.0, 0.0]))
    probs = np.zeros((1, 18, 4))
    probs[..., 1] = 1.0
    np.testing.assert_allclose(evaluate(mdp, probs=probs).J, expected, atol=1e-14)
    theta = np.zeros((1, 18, 4))
    theta[..., 1] = 60.0  # softmax is 1 - 3e-26 on action 1
    ev = evaluate(mdp, theta)
    np.testing.assert_allclose(ev.J, expected, atol=1e-12)
    # Staying forever at b1 costs 0.5 per step.
    stay = np.zeros((1, 18, 4))
    stay[..., 0] = 1.0
    np.testing.assert_allclose(evaluate(mdp, probs=stay).J, -0.5 / (1 - g), atol=1e-12)
    # Visitation of the deterministic path: gamma^t at the t-th node, the rest at e1.
    mu = discounted_visitation(mdp, probs=probs)
    path = [mdp.index([k]) for k in (0, 5, 10, 15)]
    np.testing.assert_allclose(mu[:, path[0]], 1.0)
    np.testing.assert_allclose(mu[:, path[1]], g)
    np.testing.assert_allclose(mu[:, path[2]], g**2)
    np.testing.assert_allclose(mu[:, path[3]], g**3 / (1 - g))


def test_grad_app_full_neighbourhood_is_exact(mdp_ring3):
    rng = np.random.default_rng(3)
    for _ in range(2):
        theta = rng.normal(size=(3, 18, 4)) * 0.5
        ev = evaluate(mdp_ring3, theta)
        np.testing.assert_allclose(grad_app(mdp_ring3, theta, 1), ev.grad, rtol=0, atol=1e-13)


@pytest.fixture(scope="module")
def line4_mdps():
    return {g: JointMDP(PathNetworkEnv(4, graph=line(4), gamma=(g, g, g))) for g in (0.9, 0.5, 0.3)}


def test_grad_app_line4_kappa3_is_exact(line4_mdps):
    mdp = line4_mdps[0.9]
    theta = np.random.default_rng(4).normal(size=(4, 18, 4)) * 0.5
    ev = evaluate(mdp, theta)
    np.testing.assert_allclose(grad_app(mdp, theta, 3), ev.grad, rtol=0, atol=1e-13)
    for i in (0, 2):
        np.testing.assert_allclose(
            action_averaged_q(mdp, theta, i, 3), action_averaged_q(mdp, theta, i, None), atol=1e-13
        )


@pytest.mark.parametrize("gamma", [0.9, 0.5, 0.3])
def test_theorem_1_line4(line4_mdps, gamma):
    """||grad_app_i - grad_i||_2 <= sqrt(2) R gamma^(kappa+1) / (1-gamma)^2 for every agent and objective."""
    mdp = line4_mdps[gamma]
    r_bound = mdp.env.reward_bound
    rng = np.random.default_rng(int(gamma * 100))
    for _ in range(3):
        theta = rng.normal(size=(4, 18, 4)) * 0.5
        ev = evaluate(mdp, theta)
        errs = {}
        for kappa in (1, 2):
            gapp = grad_app(mdp, theta, kappa)
            err = np.linalg.norm((gapp - ev.grad).reshape(3, 4, -1), axis=-1)  # (M, N)
            bound = np.sqrt(2) * r_bound * gamma ** (kappa + 1) / (1 - gamma) ** 2
            assert np.all(err <= bound), (err, bound)
            errs[kappa] = err
        # A genuine truncation (far above rounding, ~1e-17 here): with kappa = 1 every agent of the line
        # misses someone (end agent 0 misses 2 and 3, agent 1 misses 3, ...); with kappa = 2 the end agents
        # still miss the other end while the interior agents see everybody.
        assert np.all(errs[1].max(axis=0) > 1e-7), errs[1]
        assert np.all(errs[2][:, [0, 3]].max(axis=0) > 1e-11), errs[2]
        assert np.all(errs[2][:, [1, 2]] <= 1e-14)
        # The truncation error decays with kappa (Lemma 4's exponential decay).
        assert np.all(errs[2][:, [0, 3]] < errs[1][:, [0, 3]])


def test_truncation_error_line4_decreases_under_bound(line4_mdps):
    """The kappa study's exact truncation error on a 4-agent line: it is the difference of the two gradients,
    it falls with every hop until N_i^kappa holds everybody (then exactly 0), and it stays under Theorem 1."""
    mdp = line4_mdps[0.9]
    r_bound = mdp.env.reward_bound
    theta = np.random.default_rng(7).normal(size=(4, 18, 4))
    ev = evaluate(mdp, theta)
    kappas = range(0, diameter(mdp.graph) + 1)
    errs = np.stack([truncation_error(mdp, theta, k) for k in kappas])  # (K, M, N)
    for k in kappas:
        diff = np.linalg.norm((grad_app(mdp, theta, k) - ev.grad).reshape(3, 4, -1), axis=-1)
        np.testing.assert_allclose(errs[k], diff, rtol=1e-9, atol=1e-15)
        bound = truncation_bound(mdp.gamma, r_bound, k)  # (M,)
        np.testing.assert_allclose(bound, np.sqrt(2) * r_bound * 0.9 ** (k + 1) / 0.1**2)
        assert np.all(errs[k] <= bound[:, None])
    for i in range(4):
        ecc = eccentricity(mdp.graph, i)  # 3 for the end agents, 2 for the interior ones
        for k in kappas:
            if k >= ecc:
                assert np.all(errs[k][:, i] == 0.0)
            else:
                assert np.all(errs[k][:, i] > 1e-12), (k, i, errs[k][:, i])
                if k > 0:
                    assert np.all(errs[k][:, i] < errs[k - 1][:, i]), (k, i)


def test_visitation_and_value_consistency(mdp_ring3):
    mdp = mdp_ring3
    rng = np.random.default_rng(6)
    theta = rng.normal(size=(3, 18, 4)) * 0.5
    ev = evaluate(mdp, theta)
    mu = discounted_visitation(mdp, theta)
    np.testing.assert_allclose(mu, ev.mu)
    np.testing.assert_allclose(mu.sum(axis=1), 1.0 / (1.0 - mdp.gamma), rtol=1e-10)
    assert np.all(mu >= -1e-14)
    # J^m = sum_s mu^m(s) r_pi^m(s), with r_pi = (1/N) sum_j sum_a pi_j(a | s_j) r_j(s, a).
    probs = softmax_policy(theta)
    pi_s = probs[np.arange(3)[None, :], mdp.states]
    r_pi = np.einsum("nja,njam->nm", pi_s, mdp.rewards) / 3
    np.testing.assert_allclose(ev.J, np.einsum("mn,nm->m", mu, r_pi), rtol=1e-10)
    np.testing.assert_allclose(ev.V[:, 0], ev.J)
    # sum_a pi_i(a|s_i) Qbar_i(s, a) = V(s) for every reachable joint state.
    for i in range(3):
        q = action_averaged_q(mdp, theta, i, None)
        np.testing.assert_allclose(np.einsum("na,mna->mn", pi_s[:, i], q), ev.V, atol=1e-12)


def test_probs_argument(mdp_ring3):
    mdp = mdp_ring3
    theta = np.random.default_rng(7).normal(size=(3, 18, 4)) * 0.5
    a = evaluate(mdp, theta)
    b = evaluate(mdp, probs=softmax_policy(theta))
    np.testing.assert_allclose(a.J, b.J, atol=1e-14)
    np.testing.assert_allclose(a.grad, b.grad, atol=1e-14)
    # An epsilon-exploration policy is the softmax of its log-probabilities.
    p_eps = exploration_policy(theta, 0.2)
    c = evaluate(mdp, probs=p_eps)
    d = evaluate(mdp, np.log(p_eps))
    np.testing.assert_allclose(c.J, d.J, atol=1e-13)
    np.testing.assert_allclose(c.grad, d.grad, atol=1e-13)
    np.testing.assert_allclose(grad_app(mdp, None, 0, probs=p_eps), grad_app(mdp, np.log(p_eps), 0), atol=1e-13)
    np.testing.assert_allclose(
        action_averaged_q(mdp, None, 1, 0, probs=p_eps), action_averaged_q(mdp, np.log(p_eps), 1, 0), atol=1e-13
    )
    assert not np.allclose(c.J, a.J)
    with pytest.raises(ValueError):
        evaluate(mdp, theta, probs=p_eps)
    with pytest.raises(ValueError):
        evaluate(mdp)
    with pytest.raises(ValueError):
        evaluate(mdp, theta[:2])
    with pytest.raises(ValueError):
        evaluate(mdp, probs=p_eps * 2)


def test_pareto_stationarity(mdp_ring3):
    theta = np.random.default_rng(8).normal(size=(3, 18, 4)) * 0.5
    grad = evaluate(mdp_ring3, theta).grad
    val, lam = pareto_stationarity(grad)
    flat = grad.reshape(3, -1)
    lam_ref, val_ref = min_norm_weights(flat @ flat.T)
    np.testing.assert_allclose(lam, lam_ref)
    assert val == pytest.approx(val_ref)
    assert np.all(lam >= 0) and lam.sum() == pytest.approx(1.0)
    assert val == pytest.approx(float(np.sum((lam @ flat) ** 2)), rel=1e-9)
    assert val <= min(float(np.sum(grad[m] ** 2)) for m in range(3)) + 1e-15
    # Opposite gradients: 0 is in the hull.
    val0, lam0 = pareto_stationarity(np.stack([grad[0], -grad[0]]))
    assert val0 == pytest.approx(0.0, abs=1e-20)
    np.testing.assert_allclose(lam0, [0.5, 0.5])


def test_structure_and_lookup(mdp_ring3):
    mdp = mdp_ring3
    env = mdp.env
    assert mdp.index(env.initial_states()) == 0
    np.testing.assert_array_equal(mdp.index(mdp.states), np.arange(mdp.n_states))
    assert mdp.index([17, 17, 0]) == -1  # agent 2 can never be at b1 (it starts at b3, no way back)
    # Agent i starts at b_{i+1} and can reach b_{i+1}, c, d, e nodes only.
    assert mdp.n_states == 9 * 11 * 12
    full = mdp.next_state_probs_full()
    rng = np.random.default_rng(9)
    pick = rng.choice(mdp.n_states, size=200, replace=False)
    for a in range(4):
        acts = np.full((200, 3), a, dtype=np.int64)
        np.testing.assert_allclose(full[pick, :, a, :], env.next_state_probs(mdp.states[pick], acts))
        np.testing.assert_allclose(mdp.rewards[pick, :, a, :], env.rewards(mdp.states[pick], acts))
    # Rows of the policy kernel are distributions.
    ctx = mdp.context(softmax_policy(rng.normal(size=(3, 18, 4))))
    np.testing.assert_allclose(np.asarray(ctx.P.sum(axis=1)).ravel(), 1.0, atol=1e-12)


def test_budget():
    with pytest.raises(ValueError, match="max_joint_states"):
        JointMDP(PathNetworkEnv(3), max_joint_states=100)
    with pytest.raises(ValueError, match="max_transitions"):
        JointMDP(PathNetworkEnv(3), max_transitions=1000)
