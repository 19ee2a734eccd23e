"""The agent OS process: one DistributedAgent driven over Zenoh.

    python -m agent_node --run-config RUN_DIR/run_config.json --agent I     (or `momarl agent ...`)

It hosts exactly the state machine the in-process engine hosts,
`DistributedAgent(i, env.graph, env_spec_of(env), cfg.params, cfg.seed)`, and answers its requests:
EnvRequest through the env server (own actions out, own state and reward in), NeighbourRequest
through one Zenoh key per directed link to each graph neighbour. It never steps the environment
(the env is built from the config only for its graph and sizes). Protocol: docs/PROTOCOL.md.

Outputs in the run directory: agents/agent_<i>.jsonl (one report per iteration), agents/theta_<i>.npy
and agents/theta_t_hat_<i>.npy (written atomically at the end), agents/agent_<i>.summary.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

from coordinator_free.agent import DistributedAgent, EnvRequest, EnvResponse, NeighbourRequest
from coordinator_free.graph import hop_distances

from . import protocol as P
from .netconfig import NetworkConfig, agent_session_config, open_session, read_run_config
from .runtime import (
    EXIT_CONFIG,
    EXIT_ENV,
    EXIT_ERROR,
    EXIT_STARTUP,
    Counters,
    Inbox,
    JsonlWriter,
    ProcessFailure,
    atomic_save_npy,
    atomic_write_json,
    callback_factory,
    configure_zenoh_runtime,
    install_signal_handlers,
    percentiles,
    rejected_view,
    setup_logging,
    start_parent_watchdog,
)

MAX_FUTURE_NB = 4096  # buffered future-round neighbour messages (all senders); beyond: dropped as overflow
MAX_FUTURE_OBS = 64


def relay_expectations(graph, i: int, kappa: int) -> dict[tuple[int, int], frozenset[int]]:
    """(n, r) -> agents whose trajectories neighbour n sends to i in relay round r.

    The receiving side of DistributedAgent._plan_relay: n forwards j to i in round r = d(n, j) when
    d(i, j) = d(n, j) + 1 <= kappa.
    """
    d_i = hop_distances(graph, i, kappa)
    out: dict[tuple[int, int], set[int]] = {}
    for n in graph.neighbours(i):
        for j, dnj in hop_distances(graph, n, kappa).items():
            if dnj < kappa and d_i.get(j) == dnj + 1:
                out.setdefault((n, dnj), set()).add(j)
    return {k: frozenset(v) for k, v in out.items()}


class AgentHost:
    def __init__(self, cfg, net: NetworkConfig, i: int, run_dir: Path, log):
        from launch.config import build_env
        from launch.engine import env_spec_of

        if not 0 <= i < cfg.env.n_agents:
            raise ProcessFailure(f"--agent {i} outside 0..{cfg.env.n_agents - 1}", EXIT_CONFIG)
        env = build_env(cfg.env)  # only for the graph and the sizes; the agent never steps it
        self.cfg, self.net, self.i, self.log = cfg, net, i, log
        self.rid = net.run_id
        self.graph = env.graph
        self.spec = env_spec_of(env)
        self.agent = DistributedAgent(i, env.graph, self.spec, cfg.params, cfg.seed)
        self.neighbours = self.agent.neighbours
        self.relay_expect = relay_expectations(env.graph, i, cfg.params.kappa)
        self.ctx = P.make_context(cfg, self.spec, self.rid, i, self.relay_expect, net.max_message_bytes, env.graph)
        self.dl = net.deadlines
        self.run_dir = Path(run_dir)
        self.out_dir = self.run_dir / "agents"
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.counters = Counters()
        self.inbox = Inbox()
        # receive state
        self.alive: set[str] = set()
        self.startup_s: float | None = None
        self.nb_buf: dict[tuple, dict[int, dict]] = {}
        self.nb_buffered = 0
        self.nb_passed: tuple = (0, 0, -1)  # messages at or before this position are stale
        self.obs_buf: dict[tuple[int, int], P.ObsMsg] = {}
        self.obs_passed: tuple[int, int] = (0, 0)
        self._env_rtts: list[float] = []
        self._round_waits: list[float] = []

    # ------------------------------------------------------------------ receive path
    def _handle(self, item) -> None:
        channel, key, data = item
        if channel == "live":
            who = key.removeprefix(f"momarl/{self.rid}/")
            if data:
                self.alive.add(who)
            else:
                self.alive.discard(who)
                if who.startswith("alive/"):
                    self.log.warning("%s left (liveliness token gone)", who.removeprefix("alive/"))
            return
        self.counters.add("received")
        try:
            if channel == "nb":
                self._on_nb(key, data)
            else:
                self._on_obs(key, data)
        except P.Rejected as e:
            self.counters.add(f"rejected.{e.reason}")
            if self.counters.c[f"rejected.{e.reason}"] <= 3:
                self.log.warning("rejected a message on %s: %s", key[:120], e)

    def _on_nb(self, key: str, data: bytes) -> None:
        parsed = P.parse_link_key(key, self.rid)
        if parsed is None or parsed[1] != self.i:
            raise P.Rejected("key", key[:80])
        key_src = parsed[0]
        if key_src not in self.neighbours:
            raise P.Rejected("sender", f"{key_src} is not a neighbour")
        msg = P.decode(data, "nb", self.ctx)
        if msg.src != key_src:
            raise P.Rejected("sender", f"envelope src {msg.src} on the link of {key_src}")
        pos = (msg.t, P.PHASE_ORDER[msg.phase], msg.rnd)
        if pos <= self.nb_passed:
            self.counters.add("stale")
            return
        slot = self.nb_buf.setdefault(pos, {})
        if msg.src in slot:
            self.counters.add("duplicate")
            return
        if self.nb_buffered >= MAX_FUTURE_NB:
            self.counters.add("overflow")
            return
        slot[msg.src] = msg.body
        self.nb_buffered += 1

    def _on_obs(self, key: str, data: bytes) -> None:
        if P.parse_env_key(key, self.rid, "obs") != self.i:
            raise P.Rejected("key", key[:80])
        msg = P.decode(data, "obs", self.ctx)
        if msg.src != P.ENV_SENDER:
            raise P.Rejected("sender", f"obs from {msg.src}")
        pos = (msg.t, msg.h)
        if pos <= self.obs_passed:
            self.counters.add("stale")
            return
        if pos in self.obs_buf:
            self.counters.add("duplicate")
            return
        if len(self.obs_buf) >= MAX_FUTURE_OBS:
            self.counters.add("overflow")
            return
        self.obs_buf[pos] = msg

    def _pump(self, deadline: float) -> bool:
        """Handle one inbox item; False at the deadline."""
        item = self.inbox.get(deadline)
        if item is None:
            return False
        self._handle(item)
        return True

    def _drain(self) -> None:
        while True:
            item = self.inbox.get(0.0)
            if item is None:
                return
            self._handle(item)

    # ------------------------------------------------------------------ requests
    def _env(self, req: EnvRequest) -> EnvResponse:
        first = req.t == 1 and req.h < 0
        data = P.encode_act(self.rid, self.i, req.t, req.h, req.actions, self.spec.n_local_actions)
        start = time.monotonic()
        self.act_pub.put(data)
        self.counters.add("env_messages_sent")
        self.counters.add("env_bytes_sent", len(data))
        deadline = start + (self.dl.startup_timeout_s + self.dl.env_reply_s if first else self.dl.env_reply_s)
        pos = (req.t, req.h)
        while pos not in self.obs_buf:
            if "alive/env" not in self.alive:
                raise ProcessFailure(f"agent {self.i}: the env server left during iteration {req.t} step {req.h}",
                                     EXIT_ENV)
            if not self._pump(deadline):
                raise ProcessFailure(
                    f"agent {self.i}: no env server reply for iteration {req.t} step {req.h} within "
                    f"{deadline - start:.1f} s", EXIT_ENV)
        if req.h >= 0:
            self._env_rtts.append(time.monotonic() - start)
        msg = self.obs_buf.pop(pos)
        self.obs_passed = pos
        for k in [k for k in self.obs_buf if k <= pos]:
            del self.obs_buf[k]
        states = np.asarray(msg.s, dtype=np.int64)
        rewards = None if msg.r is None else np.asarray(msg.r)
        return EnvResponse(states, rewards)

    def _round(self, req: NeighbourRequest) -> dict[int, dict]:
        # One message to every neighbour, body None where the state machine has nothing for it, so that a
        # receiver always waits for all its (live) neighbours.
        encoded = P.encode_nb_many(self.rid, self.i, req.t, req.phase, req.rnd,
                                   {j: req.outgoing.get(j) for j in self.neighbours})
        for j, data in encoded.items():
            self.link_pubs[j].put(data)
            if req.outgoing.get(j) is None:
                self.counters.add("empty_messages_sent")
                self.counters.add("empty_bytes_sent", len(data))
            else:
                self.counters.add("messages_sent")
                self.counters.add("bytes_sent", len(data))
        unknown = set(req.outgoing) - set(self.neighbours)
        if unknown:
            raise ProcessFailure(f"agent {self.i}: the state machine addressed non-neighbours {sorted(unknown)}",
                                 EXIT_ERROR)
        pos = (req.t, P.PHASE_ORDER[req.phase], req.rnd)
        expected = self.neighbours
        start = time.monotonic()
        deadline = start + self.dl.neighbour_round_timeout_s
        while True:
            slot = self.nb_buf.get(pos, {})
            waiting = [j for j in expected if j not in slot and f"alive/agent/{j}" in self.alive]
            if not waiting or not self._pump(deadline):
                break
        self._round_waits.append(time.monotonic() - start)
        slot = self.nb_buf.pop(pos, {})
        self.nb_passed = pos
        for k in [k for k in self.nb_buf if k <= pos]:
            self.nb_buffered -= len(self.nb_buf.pop(k))
        self.nb_buffered -= len(slot)
        if len(slot) < len(expected):
            self.counters.add("round_deadline_misses")
            self.counters.add("missing_messages", len(expected) - len(slot))
        return {j: slot[j] for j in expected if slot.get(j) is not None}

    def _iteration(self, t: int) -> None:
        gen = self.agent.iteration(t)
        req = next(gen)
        while True:
            resp = self._env(req) if isinstance(req, EnvRequest) else self._round(req)
            try:
                req = gen.send(resp)
            except StopIteration:
                return

    # ------------------------------------------------------------------ the process
    def _wait_for_peers(self) -> None:
        need = {f"alive/agent/{j}" for j in self.neighbours} | {"alive/env"}
        deadline = time.monotonic() + self.dl.startup_timeout_s
        while not need <= self.alive:
            if not self._pump(deadline):
                absent = sorted(need - self.alive)
                if "alive/env" in absent:
                    raise ProcessFailure(f"agent {self.i}: env server not up within "
                                         f"{self.dl.startup_timeout_s} s", EXIT_STARTUP)
                self.log.warning("neighbours %s not up within %.1f s; going on without them", absent,
                                 self.dl.startup_timeout_s)
                return

    def _wait_for_neighbours_done(self) -> None:
        deadline = time.monotonic() + self.dl.startup_timeout_s
        while any(f"done/agent/{j}" not in self.alive and f"alive/agent/{j}" in self.alive for j in self.neighbours):
            if not self._pump(deadline):
                self.log.warning("neighbours not done within %.1f s; closing anyway", self.dl.startup_timeout_s)
                return

    def run(self) -> None:
        import zenoh

        conf, dict_file = agent_session_config(self.net, self.i, self.neighbours, self.out_dir)
        reports = JsonlWriter(self.out_dir / f"agent_{self.i}.jsonl")
        t0 = time.monotonic()
        session = open_session(conf, dict_file)
        try:
            cb = callback_factory(zenoh)
            session.declare_subscriber(P.link_sub_key(self.rid, self.i), cb(self.inbox.data_callback("nb")))
            session.declare_subscriber(P.obs_key(self.rid, self.i), cb(self.inbox.data_callback("obs")))
            session.liveliness().declare_subscriber(P.liveliness_sub_key(self.rid),
                                                    cb(self.inbox.liveliness_callback()), history=True)
            qos = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": self.net.express}
            self.link_pubs = {j: session.declare_publisher(P.link_key(self.rid, self.i, j), **qos)
                              for j in self.neighbours}
            self.act_pub = session.declare_publisher(P.act_key(self.rid, self.i), **qos)
            tokens = [session.liveliness().declare_token(P.alive_key(self.rid, f"agent/{self.i}"))]
            self._wait_for_peers()
            tokens.append(session.liveliness().declare_token(P.ready_key(self.rid, self.i)))
            self.startup_s = time.monotonic() - t0
            self.log.info("ready after %.3f s (neighbours %s)", self.startup_s, list(self.neighbours))
            for t in range(1, self.cfg.params.iterations + 1):
                start, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
                self._iteration(t)
                self._drain()
                rec = self._report(t, time.perf_counter() - start)
                rec["cpu_s"] = time.process_time() - cpu0  # this process, all threads (Zenoh's included)
                rec["main_thread_cpu_s"] = time.thread_time() - main0
                reports.write(rec)
            atomic_save_npy(self.out_dir / f"theta_{self.i}.npy", self.agent.theta)
            if self.agent.theta_at_t_hat is not None:
                atomic_save_npy(self.out_dir / f"theta_t_hat_{self.i}.npy", self.agent.theta_at_t_hat)
            # Close only once no neighbour still waits for a message of ours (see PROTOCOL.md, "End of run").
            tokens.append(session.liveliness().declare_token(P.done_key(self.rid, f"agent/{self.i}")))
            self._wait_for_neighbours_done()
            self._drain()
            totals = self.counters.total()
            atomic_write_json(self.out_dir / f"agent_{self.i}.summary.json", {
                "agent": self.i, "t_hat": self.agent.t_hat, "counters": totals,
                "rejected": rejected_view(totals), "startup_s": self.startup_s, "wall_time_s": time.monotonic() - t0,
            })
            self.log.info("done: %d iterations in %.2f s; rejected %s", self.cfg.params.iterations,
                          time.monotonic() - t0, rejected_view(totals) or "none")
        finally:
            reports.close()
            session.close()

    def _report(self, t: int, wall: float) -> dict:
        r = self.agent.last_report
        d = self.counters.delta()
        rec = {k: _jsonable(v) for k, v in dataclasses.asdict(r).items()}  # every IterationReport field
        rec.update({
            "t": t, "agent": self.i,
            "wall_time": wall,
            "messages_sent": d.get("messages_sent", 0), "bytes_sent": d.get("bytes_sent", 0),
            "env_messages_sent": d.get("env_messages_sent", 0), "env_bytes_sent": d.get("env_bytes_sent", 0),
            "received": d.get("received", 0),
            "rejected": rejected_view(d), "rejected_total": sum(rejected_view(d).values()),
            "stale": d.get("stale", 0), "duplicate": d.get("duplicate", 0), "overflow": d.get("overflow", 0),
            "round_deadline_misses": d.get("round_deadline_misses", 0),
            "missing_messages": d.get("missing_messages", 0),
            "env_rtt_s": percentiles(self._env_rtts), "round_wait_s": percentiles(self._round_waits),
        })
        self._env_rtts, self._round_waits = [], []
        return rec


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="momarl agent", description="one agent of a multi-process run over Zenoh")
    add_agent_flags(p)
    return p


def add_agent_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-config", type=Path, required=True, help="run_config.json written by `momarl launch`")
    p.add_argument("--agent", type=int, required=True, help="agent id i (0-based)")
    p.add_argument("--run-dir", type=Path, help="where to write outputs (default: the run config's folder)")


def run_agent(run_config: Path, agent: int, run_dir: Path | None = None) -> int:
    log = setup_logging(f"agent-{agent}")
    install_signal_handlers()
    start_parent_watchdog()
    configure_zenoh_runtime()
    try:
        from launch.config import ConfigError

        try:
            cfg, net = read_run_config(run_config)
        except ConfigError as e:
            raise ProcessFailure(str(e), EXIT_CONFIG) from None
        if cfg.algorithm != "distributed":
            raise ProcessFailure("the multi-process runtime runs algorithm = distributed only", EXIT_CONFIG)
        host = AgentHost(cfg, net, agent, run_dir or Path(run_config).parent, log)
        prof_dir = os.environ.get("MOMARL_PROFILE_DIR")
        if prof_dir:  # development aid: cProfile of this agent process
            import cProfile

            pr = cProfile.Profile(time.thread_time)
            pr.runctx("host.run()", globals(), {"host": host})
            pr.dump_stats(f"{prof_dir}/agent_{agent}.prof")
        else:
            host.run()
        return 0
    except ProcessFailure as e:
        log.error("%s", e)
        print(f"momarl agent {agent}: error: {e}", file=sys.stderr)
        return e.code
    except Exception:
        log.exception("agent %d failed", agent)
        return EXIT_ERROR


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_agent(args.run_config, args.agent, args.run_dir)


if __name__ == "__main__":
    sys.exit(main())
