"""In-process engines: the environment and all agents in one process, deterministic.

`DistributedEngine` hosts N `DistributedAgent` state machines (the same code the Zenoh agent
process hosts) and moves their messages through the in-memory transport. `CentralizedEngine`
hosts the centralized baseline with the same env-server core and sample budget.
"""

from __future__ import annotations

import time

import numpy as np

from momarl.agent_node.runtime.checkpoint_format import rng_state_text, set_rng_state
from momarl.agent_node.runtime.faults import FaultConfig, FaultModel, FaultTally
from momarl.coordinator_free.agent import DistributedAgent, EnvRequest, EnvResponse, NeighbourRequest
from momarl.coordinator_free.centralized import CentralizedMOAC
from momarl.coordinator_free.params import AlgorithmParams
from momarl.env_server.factory import env_spec_of, make_env_server

from .memory_exchange import InMemoryTransport
from .record import IterationRecord, build_iteration_record


class LockstepError(RuntimeError):
    pass


def run_lockstep(gens: list, serve) -> list:
    """Drive agent generators in lockstep: all yield one request, serve(requests) answers all.

    Returns the generators' return values. Every agent must finish at the same step.
    """
    results: list = [None] * len(gens)
    reqs, done = [], 0
    for k, g in enumerate(gens):
        try:
            reqs.append(next(g))
        except StopIteration as stop:
            results[k] = stop.value
            done += 1
    while done < len(gens):
        if done:
            raise LockstepError(f"{done} agents finished while others did not")
        responses = serve(reqs)
        nxt = []
        for k, (g, resp) in enumerate(zip(gens, responses, strict=True)):
            try:
                nxt.append(g.send(resp))
            except StopIteration as stop:
                results[k] = stop.value
                done += 1
        reqs = nxt
    return results


class DistributedEngine:
    def __init__(self, env, params: AlgorithmParams, seed: int, faults: FaultConfig | None = None):
        self.env = env
        self.params = params
        spec = env_spec_of(env)
        self.agents = [DistributedAgent(i, env.graph, spec, params, seed) for i in range(env.n_agents)]
        self.server = make_env_server(env, params, seed)
        self.last_fault_tally: FaultTally | None = None
        self.transport = InMemoryTransport(env.n_agents, [a.neighbours for a in self.agents])
        self.set_faults(faults)

    def set_faults(self, faults: FaultConfig | None) -> None:
        """Replace the fault configuration (between iterations; `momarl fault` on a running train)."""
        self.fault_model = (FaultModel(faults, self.env.n_agents, self.env.graph.edges)
                            if faults is not None and faults.active else None)
        self.transport.fault_model = self.fault_model

    def _serve(self, t: int, reqs: list) -> list:
        first = reqs[0]
        if isinstance(first, EnvRequest):
            if any(not isinstance(r, EnvRequest) or r.h != first.h for r in reqs):
                raise LockstepError(f"iteration {t}: agents out of step at env step {first.h}")
            if first.h < 0:
                states = self.server.begin(t)
                return [EnvResponse(states[:, i], None) for i in range(len(reqs))]
            actions = np.stack([r.actions for r in reqs], axis=1)
            nxt, rew = self.server.step(actions)
            return [EnvResponse(nxt[:, i], rew[:, i]) for i in range(len(reqs))]
        if any(not isinstance(r, NeighbourRequest) or (r.phase, r.rnd) != (first.phase, first.rnd) for r in reqs):
            raise LockstepError(f"iteration {t}: agents out of step at {first.phase} round {first.rnd}")
        inbox = self.transport.exchange({i: r.outgoing for i, r in enumerate(reqs)}, t, first.phase, first.rnd)
        return [inbox[i] for i in range(len(reqs))]

    def run_iteration(self, t: int) -> IterationRecord:
        start = time.perf_counter()
        msgs0, bytes0 = self.transport.messages_sent.copy(), self.transport.bytes_sent.copy()
        run_lockstep([a.iteration(t) for a in self.agents], lambda reqs: self._serve(t, reqs))
        returns = self.server.finish()
        n = len(self.agents)
        lost = 0
        self.last_fault_tally = None
        if self.fault_model is not None:
            self.last_fault_tally = self.fault_model.take_tally()
            lost = self.last_fault_tally.lost()
        return build_iteration_record(
            t, returns.j_mean, returns.j_se, returns.env_steps, [vars(a.last_report) for a in self.agents],
            wall_time=time.perf_counter() - start,
            messages_per_agent=float((self.transport.messages_sent - msgs0).sum() / n),
            bytes_per_agent=float((self.transport.bytes_sent - bytes0).sum() / n),
            messages_lost=lost,
        )

    def theta(self) -> np.ndarray:
        return np.stack([a.theta for a in self.agents])

    def theta_at_t_hat(self) -> np.ndarray | None:
        if any(a.theta_at_t_hat is None for a in self.agents):
            return None
        return np.stack([a.theta_at_t_hat for a in self.agents])

    def checkpoint(self) -> dict:
        """Everything that evolves across iterations (between iterations): every agent's checkpoint, the env
        server core's RNG state and the fault configuration in force; `restore` continues bit for bit."""
        return {"agents": [a.checkpoint() for a in self.agents], "server_rng": rng_state_text(self.server.rng),
                "faults": None if self.fault_model is None else self.fault_model.config.model_dump_json()}

    def restore(self, ck: dict) -> None:
        if len(ck["agents"]) != len(self.agents):
            raise ValueError(f"checkpoint of {len(ck['agents'])} agents, this run has {len(self.agents)}")
        for agent, state in zip(self.agents, ck["agents"], strict=True):
            agent.restore(state)
        set_rng_state(self.server.rng, ck["server_rng"])
        self.set_faults(None if ck["faults"] is None else FaultConfig.model_validate_json(ck["faults"]))


class CentralizedEngine:
    def __init__(self, env, params: AlgorithmParams, seed: int):
        self.env = env
        self.params = params
        self.learner = CentralizedMOAC(env_spec_of(env), params, seed)
        self.server = make_env_server(env, params, seed)

    def run_iteration(self, t: int) -> IterationRecord:
        start = time.perf_counter()
        p = self.params
        n = self.env.n_agents
        current = self.server.begin(t)
        states = np.empty((p.episodes, p.horizon, n), dtype=np.int64)
        actions = np.empty_like(states)
        rewards = np.empty((p.episodes, p.horizon, n, len(self.env.gamma)))
        for h in range(p.horizon):
            states[:, h] = current
            actions[:, h] = self.learner.act(current)
            current, rewards[:, h] = self.server.step(actions[:, h])
        self.learner.learn(t, states, actions, rewards)
        returns = self.server.finish()
        report = {"lambda_hat": self.learner.last_lambda_hat, "lam": self.learner.lam,  # one learner, one report
                  "g_sq_norm": self.learner.last_g_sq_norm, "missing": {}}
        return build_iteration_record(t, returns.j_mean, returns.j_se, returns.env_steps, [report],
                                      wall_time=time.perf_counter() - start, messages_per_agent=0.0,
                                      bytes_per_agent=0.0, messages_lost=0)

    def theta(self) -> np.ndarray:
        return self.learner.theta.copy()

    def theta_at_t_hat(self) -> np.ndarray | None:
        return None
