"""A neighbour that sends absurd but well-formed consensus values (finite, near the float64 limit, so that sums of
them overflow): the other agents' state machines neither raise nor hang; they replace the absurd consensus result
(coordinator_free.agent._sane) and go on. The values themselves pass the wire checks (finite floats of the right
shape), so only the state machine can refuse them."""

from __future__ import annotations

import numpy as np
import pytest

from momarl.coordinator_free.graph import ring
from momarl.coordinator_free.params import AlgorithmParams
from momarl.coordinator_free.schedule import PHASE_ALG2, PHASE_GRAM
from momarl.env_server.path_network import PathNetworkEnv
from momarl.launch.engine import DistributedEngine

BAD = 0
HUGE = 1.7e308


def _absurd(payload, rnd):
    if not isinstance(payload, dict):
        return payload
    out = dict(payload)
    for k in ("sy", "y", "G"):
        if k in out:  # alternating signs: a receiver's sums of differences overflow to inf
            out[k] = np.full(np.shape(out[k]), HUGE if rnd % 2 == 0 else -HUGE)
    return out


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("consensus,solver,protocol", [("gram", "exact", "ratio"),
                                                       ("gram", "frank_wolfe", "metropolis"),
                                                       ("algorithm2", "exact", "ratio")])
def test_absurd_consensus_values_from_a_neighbour_neither_crash_nor_hang_the_others(consensus, solver, protocol):
    params = AlgorithmParams(iterations=2, horizon=4, actor_episodes=3, critic_episodes=3, consensus_rounds=6,
                             k_lambda=2, consensus=consensus, gram_solver=solver, consensus_protocol=protocol)
    env = PathNetworkEnv(n_agents=4, graph=ring(4))
    eng = DistributedEngine(env, params, seed=0)
    exchange = eng.transport.exchange

    def bad_exchange(outgoing, t=0, phase="", rnd=0):
        if phase in (PHASE_ALG2, PHASE_GRAM) and BAD in outgoing:
            outgoing = {**outgoing, BAD: {j: _absurd(p, rnd) for j, p in outgoing[BAD].items()}}
        return exchange(outgoing, t, phase, rnd)

    eng.transport.exchange = bad_exchange
    for t in (1, 2):
        eng.run_iteration(t)  # on the code before: ValueError (non-finite Gram) or a hang in lstsq
    neighbours = [a for a in eng.agents if a.id in (1, 3)]
    assert all(a.insane_consensus > 0 for a in neighbours), [a.insane_consensus for a in eng.agents]
    for a in eng.agents:
        assert np.all(np.isfinite(a.lam)) and np.isclose(a.lam.sum(), 1.0), (a.id, a.lam)
        assert np.all(np.isfinite(a.theta)), a.id
