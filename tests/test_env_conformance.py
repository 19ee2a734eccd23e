"""check_env_conformance accepts PathNetworkEnv on every graph option and rejects broken envs."""

import numpy as np
import pytest

from momarl.coordinator_free.graph import Graph, complete, grid, khop, line, random_geometric, ring
from momarl.env_server.base import NetworkedMOEnv, check_env_conformance
from momarl.env_server.path_network import PathNetworkEnv


def graphs_for(n):
    gs = {"ring": ring(n), "line": line(n), "grid": grid(n), "complete": complete(n)}
    gs["random_geometric"] = random_geometric(n, 0.9 if n <= 3 else 0.6, seed=n)
    return gs


CASES = [(n, kind, g) for n in (1, 2, 3, 10) for kind, g in graphs_for(n).items()]


@pytest.mark.parametrize("n,kind,graph", CASES, ids=[f"{k}-N{n}" for n, k, _ in CASES])
def test_path_network_conforms(n, kind, graph):
    env = PathNetworkEnv(n, graph)
    assert isinstance(env, NetworkedMOEnv)
    check_env_conformance(env, seed=n)


def test_path_network_conforms_nondefault_options():
    env = PathNetworkEnv(6, grid(6, cols=2), p_block=0.2, bonuses=(2.0, -1.0, 0.0), time_cost=0.1,
                         collision_penalty=3.0, gamma=(0.99, 0.5, 0.0))
    check_env_conformance(env, seed=3)
    check_env_conformance(PathNetworkEnv(300, random_geometric(300, 0.12, seed=0)), seed=1)


# ------------------------------------------------------------------------------------- broken envs


class _Wrapper:
    """Delegates to a PathNetworkEnv; subclasses break one part of the contract."""

    def __init__(self, n=10, graph=None, **kw):
        self.inner = PathNetworkEnv(n, graph, **kw)
        for k in ("n_agents", "n_objectives", "n_local_states", "n_local_actions", "gamma", "reward_bound",
                  "graph", "interaction_hops"):
            setattr(self, k, getattr(self.inner, k))

    def initial_states(self):
        return self.inner.initial_states()

    def rewards(self, states, actions):
        return self.inner.rewards(states, actions)

    def next_state_probs(self, states, actions):
        return self.inner.next_state_probs(states, actions)

    def step(self, states, actions, rng):
        nxt, _ = self.inner.step(states, actions, rng)
        return nxt, self.rewards(states, actions)


class PeeksAtNonNeighbourReward(_Wrapper):
    def rewards(self, states, actions):
        r = super().rewards(states, actions).copy()
        far = np.roll(states, self.n_agents // 2, axis=1)  # agent i + N/2: not a ring neighbour
        return r + 0.01 * (far == 0)[..., None]


class NeighbourActionInReward(_Wrapper):
    def rewards(self, states, actions):
        return super().rewards(states, actions) + 0.01 * np.roll(actions, 1, axis=1)[..., None]


class TwoHopBlocking(_Wrapper):
    """Transitions block on 2-hop neighbours while claiming interaction_hops = 1."""

    def __init__(self, n=10):
        g = ring(n)
        two_hop = Graph(n, tuple((i, j) for i in range(n) for j in khop(g, i, 2) if j != i))
        super().__init__(n, two_hop)
        self.graph = g


class StepDisagreesWithProbs(_Wrapper):
    def step(self, states, actions, rng):
        env = PathNetworkEnv(self.n_agents, self.graph, p_block=0.7)
        return env.step(states, actions, rng)


class ProbsDoNotSumToOne(_Wrapper):
    def next_state_probs(self, states, actions):
        return 0.9 * super().next_state_probs(states, actions)


class NotReproducible(_Wrapper):
    def step(self, states, actions, rng):
        return super().step(states, actions, np.random.default_rng())


class WrongDtype(_Wrapper):
    def step(self, states, actions, rng):
        nxt, r = super().step(states, actions, rng)
        return nxt.astype(np.int32), r


class RewardTooLarge(_Wrapper):
    def rewards(self, states, actions):
        return super().rewards(states, actions) * 10


class AbsorbingPaysReward(_Wrapper):
    def is_absorbing(self, states):
        return states >= 10  # d nodes are not absorbing


@pytest.mark.parametrize(
    "cls,match",
    [
        (PeeksAtNonNeighbourReward, "rewards of agent .*locality"),
        (NeighbourActionInReward, "rewards of agent .*locality"),
        (TwoHopBlocking, "of agent .*locality"),
        (StepDisagreesWithProbs, "step draws"),
        (ProbsDoNotSumToOne, "sum to 1"),
        (NotReproducible, "reproducible"),
        (WrongDtype, "int64"),
        (RewardTooLarge, "reward_bound"),
        (AbsorbingPaysReward, "absorbing"),
    ],
)
def test_checker_rejects_broken_env(cls, match):
    check_env_conformance(_Wrapper(), seed=0)  # the unbroken wrapper passes
    for seed in range(3):
        with pytest.raises(AssertionError, match=match):
            check_env_conformance(cls(), seed=seed)
