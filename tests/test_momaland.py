"""The MOMAland-style ParallelEnv adapter (env_server/momaland.py) against PettingZoo's API test, the spec, and
env_server/path_network.py stepped side by side."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
pytest.importorskip("gymnasium")

from gymnasium.spaces import Box, Discrete  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

from momarl.coordinator_free.graph import build_graph  # noqa: E402
from momarl.env_server.momaland import PathNetworkParallelEnv, parallel_env  # noqa: E402
from momarl.env_server.path_network import NODE_INDEX, PathNetworkEnv  # noqa: E402


@pytest.mark.parametrize("n", [1, 3, 10])
def test_pettingzoo_parallel_api_test(n):
    parallel_api_test(parallel_env(n_agents=n), num_cycles=60)


def test_spaces_follow_momaland():
    env = parallel_env(n_agents=4)
    for a in env.possible_agents:
        assert isinstance(env.observation_space(a), Discrete) and env.observation_space(a).n == 18
        assert isinstance(env.action_space(a), Discrete) and env.action_space(a).n == 4
        rs = env.reward_space(a)
        assert rs is env.reward_spaces[a]
        assert isinstance(rs, Box) and rs.shape == (3,)
        # spec: r^m in {0, -0.5, -1.5, bonus_m - 0.5} with bonuses (0.5, 1.5, 1.0)
        np.testing.assert_array_equal(rs.low, [-1.5, -1.5, -1.5])
        np.testing.assert_array_equal(rs.high, [0.0, 1.0, 0.5])
    assert env.possible_agents == ["agent_0", "agent_1", "agent_2", "agent_3"]


def test_side_by_side_with_path_network_same_seed():
    """Whole episodes with random actions: states, rewards and terminations equal PathNetworkEnv.step on the
    (1, N) batch with np.random.default_rng(seed), bit for bit (absorbed agents get action 0 there)."""
    n = 10
    graph = build_graph("ring", n)
    wrapped = PathNetworkParallelEnv(n_agents=n, graph=graph, p_block=0.5)
    ref = PathNetworkEnv(n_agents=n, graph=graph, p_block=0.5)
    action_rng = np.random.default_rng(123)
    compared_steps = 0
    for seed in range(5):
        obs, _ = wrapped.reset(seed=seed)
        ref_rng = np.random.default_rng(seed)
        states = ref.initial_states()[None, :]
        assert obs == {f"agent_{i}": int(states[0, i]) for i in range(n)}
        while wrapped.agents:
            joint = action_rng.integers(0, 4, size=n)
            joint[states[0] >= 15] = 0
            actions = {a: int(joint[int(a.split("_")[1])]) for a in wrapped.agents}
            live = list(wrapped.agents)
            obs, rew, term, trunc, _ = wrapped.step(actions)
            states_next, ref_rew = ref.step(states, joint[None, :], ref_rng)
            for a in live:
                i = int(a.split("_")[1])
                assert obs[a] == states_next[0, i]
                assert rew[a].dtype == np.float64 and rew[a].shape == (3,)
                np.testing.assert_array_equal(rew[a], ref_rew[0, i])
                assert term[a] == bool(states_next[0, i] >= 15)
            np.testing.assert_array_equal(wrapped.state(), states_next[0])
            states = states_next
            compared_steps += 1
    assert compared_steps > 10


def test_single_robot_episode_by_hand():
    """Spec by hand: b1 -> c1 -> d1 -> e1 with action 1 three times: rewards -0.5, -0.5, -0.5 + 0.5 = 0 in
    every objective except the bonus goes to objective 1 only; terminated on arrival."""
    env = parallel_env(n_agents=1)
    obs, _ = env.reset(seed=0)
    assert obs == {"agent_0": NODE_INDEX["b1"]}
    seen = []
    for node in ("c1", "d1", "e1"):
        obs, rew, term, trunc, _ = env.step({"agent_0": 1})
        assert obs["agent_0"] == NODE_INDEX[node]
        seen.append(rew["agent_0"].tolist())
    assert seen == [[-0.5] * 3, [-0.5] * 3, [0.0, -0.5, -0.5]]
    assert term == {"agent_0": True} and trunc == {"agent_0": False}
    assert env.agents == []


def test_truncation_after_max_cycles_when_staying():
    env = parallel_env(n_agents=2, max_cycles=5)
    env.reset(seed=1)
    for t in range(5):
        _, rew, term, trunc, _ = env.step({a: 0 for a in env.agents})
        assert all(r.tolist() == [-0.5] * 3 for r in rew.values())
        assert not any(term.values())
        assert all(trunc.values()) == (t == 4)
    assert env.agents == []


def test_default_max_cycles_is_the_evaluator_horizon():
    from momarl.env_server.rollout import default_horizon

    env = parallel_env(n_agents=3)
    assert env.max_cycles == default_horizon(env.path_env.gamma, env.path_env.reward_bound) > 50


def test_bad_actions_and_arguments():
    env = parallel_env(n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in"):
        env.step({"agent_0": 4, "agent_1": 0})
    with pytest.raises(ValueError, match="no action"):
        env.step({"agent_0": 0})
    with pytest.raises(ValueError, match="n_agents"):
        parallel_env(n_agents=0)
    with pytest.raises(ValueError, match="max_cycles"):
        parallel_env(n_agents=2, max_cycles=0)


def test_momaland_api_test():
    """MOMAland's own AEC api_test on mo_parallel_to_aec(env); skipped unless momaland is installed (its 0.2.0
    release pulls wandb, pygame and Box2D, so it is not in the test extra; docs/USAGE.md, "MOMAland / PettingZoo")."""
    pytest.importorskip("momaland")
    from momaland.test.api_test import api_test
    from momaland.utils.conversions import mo_parallel_to_aec

    api_test(mo_parallel_to_aec(parallel_env(n_agents=3, max_cycles=30)), num_cycles=30)
