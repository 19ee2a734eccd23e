"""The message schedule of one policy iteration: phases, rounds, the relay plan and the wire dtypes.

The agent state machine (coordinator_free.agent) sends by this schedule, and every host and validator
(agent_node.runtime.protocol, the Zenoh agent process, the fault model) reads it from here, so the schedule exists once.

One iteration t of `DistributedAgent.iteration(t)`:

| phase | rounds                      | payload to each neighbour                                         |
|-------|-----------------------------|-------------------------------------------------------------------|
| relay | kappa * relay_repeats       | trajectories of N^kappa, hop by hop (see `relay_plan`), acks      |
| alg2  | K_lambda * L (Algorithm 2)  | ratio: running sums (sy (V,), sz); metropolis: y (V,)             |
| gram  | L (Gram mode)               | ratio: running sums (sy (V,), sz); metropolis: G (V,)             |

The consensus phase is alg2 or gram (params.consensus), never both. V, the shape of the averaged value
(`consensus_shape`): alg2 (M,), gram (M, M); with params.lambda_consensus lambda_{i,t-1} rides along: alg2 (2M,)
(y then lambda), gram (M + 1, M) (the Gram matrix, then lambda as its last row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .consensus import RATIO_SUM, RATIO_WEIGHT
from .graph import Graph, hop_distances
from .params import AlgorithmParams

PHASE_RELAY = "relay"
PHASE_ALG2 = "alg2"
PHASE_GRAM = "gram"
PHASES = (PHASE_RELAY, PHASE_ALG2, PHASE_GRAM)
# Where a phase falls in an iteration: (t, PHASE_POSITION[phase], round) orders every round of a run.
PHASE_POSITION = {PHASE_RELAY: 0, PHASE_ALG2: 1, PHASE_GRAM: 1}
PHASE_AFTER_LAST = max(PHASE_POSITION.values()) + 1  # a position after every round of an iteration
# A phase's number in the fault model's hash of (seed, link, t, phase, round): fixed, part of replayable scenarios.
PHASE_CODE = {PHASE_RELAY: 0, PHASE_ALG2: 1, PHASE_GRAM: 2}
# The name of the averaged value in a metropolis consensus message of each consensus phase.
CONSENSUS_VALUE = {PHASE_ALG2: "y", PHASE_GRAM: "G"}


def consensus_phase(params: AlgorithmParams) -> str:
    return PHASE_ALG2 if params.consensus == "algorithm2" else PHASE_GRAM


def state_dtype(n_local_states: int) -> np.dtype:
    """How local states travel (relay trajectories, env observations)."""
    return np.dtype(np.uint8) if n_local_states <= 256 else np.dtype(np.int32)


def action_dtype(n_local_actions: int) -> np.dtype:
    """How local actions travel (agent -> env server)."""
    return np.dtype(np.uint8) if n_local_actions <= 256 else np.dtype(np.int32)


def relay_plan(graph: Graph, i: int, kappa: int) -> list[dict[int, list[int]]]:
    """plan[hop][n] = agents j whose trajectory i sends to neighbour n in relay hop `hop` (0-based).

    Flooding restricted to shortest paths: i forwards j to n in hop d(i, j) when d(n, j) = d(i, j) + 1 <= kappa,
    i.e. n needs j (for itself or to pass it on) and i is one hop closer to j. After kappa hops every agent holds
    the trajectories of N_i^kappa.
    """
    d_i = hop_distances(graph, i, kappa)
    neighbours = graph.neighbours(i)
    d_n = {n: hop_distances(graph, n, kappa) for n in neighbours}
    plan: list[dict[int, list[int]]] = [dict() for _ in range(kappa)]
    for j, dij in sorted(d_i.items()):
        if dij >= kappa:
            continue
        for n in neighbours:
            if d_n[n].get(j) == dij + 1:
                plan[dij].setdefault(n, []).append(j)
    return plan


def relay_expectations(graph: Graph, i: int, kappa: int) -> dict[tuple[int, int], frozenset[int]]:
    """(n, hop) -> agents whose trajectories neighbour n sends to i in relay hop `hop`: the receiving side of
    `relay_plan`, i.e. relay_plan(graph, n, kappa)[hop][i] for every neighbour n."""
    out: dict[tuple[int, int], frozenset[int]] = {}
    for n in graph.neighbours(i):
        for hop, sends in enumerate(relay_plan(graph, n, kappa)):
            if i in sends:
                out[(n, hop)] = frozenset(sends[i])
    return out


@dataclass(frozen=True)
class MessageSchedule:
    """What one agent (or the env server, agent = None) sends and may receive in every iteration."""

    relay_hops: int  # kappa
    relay_repeats: int  # rounds per hop
    consensus_phase: str  # PHASE_ALG2 or PHASE_GRAM
    consensus_rounds: int  # K_lambda * L (alg2) or L (gram)
    rounds_per_run: int  # L: the rounds of one consensus run (Algorithm 2 runs K_lambda of them, one after another)
    consensus_protocol: str  # ratio or metropolis
    lambda_consensus: bool  # lambda_{i,t-1} rides along in the consensus values (see consensus_shape)
    state_dtype: np.dtype
    action_dtype: np.dtype
    # relay_expect[(n, hop)] = agents whose trajectories neighbour n may send in relay hop `hop` (receiver side)
    relay_expect: dict[tuple[int, int], frozenset[int]]

    @classmethod
    def of(cls, params: AlgorithmParams, n_local_states: int, n_local_actions: int, graph: Graph | None = None,
           agent: int | None = None) -> MessageSchedule:
        phase = consensus_phase(params)
        return cls(
            relay_hops=params.kappa,
            relay_repeats=params.relay_repeats,
            consensus_phase=phase,
            consensus_rounds=params.k_lambda * params.consensus_rounds if phase == PHASE_ALG2
            else params.consensus_rounds,
            rounds_per_run=params.consensus_rounds,
            consensus_protocol=params.consensus_protocol,
            lambda_consensus=params.lambda_consensus,
            state_dtype=state_dtype(n_local_states),
            action_dtype=action_dtype(n_local_actions),
            relay_expect={} if graph is None or agent is None else relay_expectations(graph, agent, params.kappa),
        )

    def consensus_shape(self, n_objectives: int) -> tuple[int, ...]:
        """The shape of the value a consensus message carries (y or G, or their running sums sy)."""
        m, extra = n_objectives, int(self.lambda_consensus)
        return ((1 + extra) * m,) if self.consensus_phase == PHASE_ALG2 else (m + extra, m)

    def consensus_fields(self, n_objectives: int) -> tuple[tuple[str, tuple[int, ...] | None], ...]:
        """The fields of a consensus message's body, in the order the state machine builds it: (name, shape) of a
        float64 array of finite values, or (name, None) for a positive finite float (ratio's weight sum)."""
        shape = self.consensus_shape(n_objectives)
        if self.consensus_protocol == "ratio":
            return (RATIO_SUM, shape), (RATIO_WEIGHT, None)
        return ((CONSENSUS_VALUE[self.consensus_phase], shape),)

    @property
    def relay_rounds(self) -> int:
        return self.relay_hops * self.relay_repeats

    def rounds(self, phase: str) -> int:
        """Rounds of `phase` in one iteration (0 for the consensus phase this run does not use)."""
        if phase == PHASE_RELAY:
            return self.relay_rounds
        return self.consensus_rounds if phase == self.consensus_phase else 0

    @property
    def rounds_per_iteration(self) -> int:
        return self.relay_rounds + self.consensus_rounds

    def absorb_group(self, phase: str, rnd: int) -> tuple | None:
        """The rounds among which a message that arrives after its own round closed can still be used, in a later
        round of the same group, as the sender's contribution (None: it cannot; it is stale).

        relay: the whole relay phase of an iteration: the state machine merges trajectories (first copy wins) and
        acknowledgements (a union), so an older message adds what a missing newer one would have.
        ratio consensus: one consensus run (L rounds): a message carries running sums, and the newest sums the
        receiver has not seen yet subsume every older one (RatioConsensus.receive ignores out-of-date sums). A
        run's RatioConsensus ends with its L-th round, so a message of an earlier run is of no use.
        metropolis: never: a round averages the values of that round."""
        if phase == PHASE_RELAY:
            return (PHASE_RELAY,)
        if self.consensus_protocol == "ratio" and phase == self.consensus_phase:
            return (phase, rnd // max(self.rounds_per_run, 1))
        return None
