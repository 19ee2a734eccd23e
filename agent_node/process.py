"""The agent OS process: one DistributedAgent driven over Zenoh.

    python -m agent_node --run-config RUN_DIR/run_config.json --agent I     (or `momarl agent ...`)

It hosts exactly the state machine the in-process engine hosts,
`DistributedAgent(i, env.graph, env_spec_of(env), cfg.params, cfg.seed)`, and answers its requests:
EnvRequest through the env server (own actions out, own state and reward in), NeighbourRequest
through one Zenoh key per directed link to each graph neighbour. It never steps the environment
(the env is built from the config only for its graph and sizes). Protocol: docs/PROTOCOL.md.

Outputs in the run directory: agents/agent_<i>.jsonl (one report per iteration; {"t", "agent", "skipped":
true} for an iteration a restarted agent sat out), agents/faults_<i>.jsonl (the faults injected on its outgoing
links per iteration, and fault-override events), agents/ckpt_<i>.msgpack (checkpoint after every iteration),
agents/theta_<i>.npy and agents/theta_t_hat_<i>.npy (written atomically at the end), agents/agent_<i>.summary.json.

Faults (cfg.faults, changed live through <run_dir>/faults_override.json): the sender applies
FaultModel.send_fate to every outgoing agent-to-agent message (agent_node.linkfaults); with faults active the
neighbour rounds of an iteration run on a schedule of round_timeout_ms slots (see AgentHost._round).
Restart: started again with the same command, the process restores its checkpoint, learns the iteration the
run is at from the env server's messages, sits out the iterations in between (keeping its theta) and takes
part again from the one its liveliness token names (docs/PROTOCOL.md, "Crash and restart").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from coordinator_free.agent import DistributedAgent, EnvRequest, EnvResponse, NeighbourRequest
from coordinator_free.schedule import PHASE_AFTER_LAST, PHASE_POSITION

from . import protocol as P
from .checkpoint import Persister, encode_checkpoint, load_checkpoint
from .config import UserError, build_graph_from_config
from .faults import FaultConfig, FaultModel, OverrideWatcher
from .linkfaults import DelayedSender
from .netconfig import RunFile, agent_session_config, open_session
from .rundir import JsonlWriter, RunDir, atomic_save_npy, atomic_write, atomic_write_json, read_jsonl
from .runtime import (
    EXIT_CONFIG,
    EXIT_ENV,
    EXIT_ERROR,
    EXIT_STARTUP,
    Counters,
    Inbox,
    ProcessFailure,
    RoundBuffer,
    callback_factory,
    percentiles,
    rejected_view,
    run_process,
)

MAX_FUTURE_NB = 4096  # buffered future-round neighbour messages (all senders); beyond: dropped as overflow
MAX_FUTURE_OBS = 64


class AgentHost:
    def __init__(self, run_file: RunFile, i: int, run_dir: Path, log):
        cfg, net, spec = run_file
        if not 0 <= i < cfg.env.n_agents:
            raise ProcessFailure(f"--agent {i} outside 0..{cfg.env.n_agents - 1}", EXIT_CONFIG)
        try:
            graph = build_graph_from_config(cfg.env)  # the graph and the sizes: the agent never builds the env
        except UserError as e:
            raise ProcessFailure(str(e), EXIT_CONFIG) from None
        self.cfg, self.net, self.i, self.log = cfg, net, i, log
        self.rid = net.run_id
        self.graph = graph
        self.spec = spec
        self.agent = DistributedAgent(i, graph, self.spec, cfg.params, cfg.seed)
        self.neighbours = self.agent.neighbours
        self.ctx = P.make_context(cfg, self.spec, self.rid, i, net.max_message_bytes, graph)
        self.dl = net.deadlines
        self.files = RunDir(run_dir)
        self.files.agents.mkdir(parents=True, exist_ok=True)
        self.counters = Counters()
        self.inbox = Inbox()
        # receive state
        self.alive: set[str] = set()
        self.startup_s: float | None = None
        self.nb_buf = RoundBuffer(MAX_FUTURE_NB, passed=(0, 0, -1))  # by (t, phase, round), then sender
        self.obs_buf = RoundBuffer(MAX_FUTURE_OBS, passed=(0, 0))  # env messages by (t, h); one sender
        self._env_rtts: list[float] = []
        self._round_waits: list[float] = []
        self.part = P.Participation()
        # faults
        self.fault_model = self._fault_model(cfg.faults)
        self.overrides = OverrideWatcher(self.files.faults_override)
        self.sender: DelayedSender | None = None
        self._slot_base: float | None = None  # when the last env reply of this iteration came
        self._round_k = 0  # neighbour rounds so far in this iteration
        # crash and restart
        self.persister: Persister | None = None
        self.ckpt_path = self.files.agent_checkpoint(i)
        self.restored_from: int | None = None
        self.rejoined_at: int | None = None
        self.skipped: list[int] = []
        self.env_done_seen = False

    def _fault_model(self, faults: FaultConfig) -> FaultModel | None:
        return FaultModel(faults, self.cfg.env.n_agents, self.graph.edges) if faults.active else None

    # ------------------------------------------------------------------ receive path
    def _handle(self, item) -> None:
        channel, key, data = item
        if channel == "live":
            who = key.removeprefix(f"momarl/{self.rid}/")
            self.part.update(who, bool(data))
            if who == "done/env" and data:
                self.env_done_seen = True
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
        refused = self.nb_buf.offer((msg.t, PHASE_POSITION[msg.phase], msg.rnd), msg.src, msg.body)
        if refused:
            self.counters.add(refused)

    def _on_obs(self, key: str, data: bytes) -> None:
        if P.parse_env_key(key, self.rid, "obs") != self.i:
            raise P.Rejected("key", key[:80])
        msg = P.decode(data, "obs", self.ctx)
        if msg.src != P.ENV_SENDER:
            raise P.Rejected("sender", f"obs from {msg.src}")
        pos = (msg.t, msg.h)
        refused = self.obs_buf.offer(pos, P.ENV_SENDER, msg)
        if refused:
            self.counters.add(refused)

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
        first = req.h < 0 and req.t in (1, self.rejoined_at)
        data = P.encode_act(self.rid, self.i, req.t, req.h, req.actions, self.spec.n_local_actions)
        start = time.monotonic()
        self.act_pub.put(data)
        self.counters.add("env_messages_sent")
        self.counters.add("env_bytes_sent", len(data))
        deadline = start + (self.dl.startup_timeout_s + self.dl.env_reply_s if first else self.dl.env_reply_s)
        pos = (req.t, req.h)
        while not self.obs_buf.get(pos):
            if "alive/env" not in self.alive:
                raise ProcessFailure(f"agent {self.i}: the env server left during iteration {req.t} step {req.h}",
                                     EXIT_ENV)
            if not self._pump(deadline):
                raise ProcessFailure(
                    f"agent {self.i}: no env server reply for iteration {req.t} step {req.h} within "
                    f"{deadline - start:.1f} s", EXIT_ENV)
        self._slot_base = time.monotonic()
        if req.h >= 0:
            self._env_rtts.append(self._slot_base - start)
        msg = self.obs_buf.take(pos)[P.ENV_SENDER]
        states = np.asarray(msg.s, dtype=np.int64)
        rewards = None if msg.r is None else np.asarray(msg.r)
        return EnvResponse(states, rewards)

    def _round(self, req: NeighbourRequest) -> dict[int, dict]:
        # One message to every neighbour, body None where the state machine has nothing for it, so that a
        # receiver always waits for all its (live) neighbours.
        encoded = P.encode_nb_many(self.rid, self.i, req.t, req.phase, req.rnd,
                                   {j: req.outgoing.get(j) for j in self.neighbours})
        fm = self.fault_model
        start = time.monotonic()
        for j, data in encoded.items():
            if fm is None:
                self.link_pubs[j].put(data)
            else:  # injected faults: the same decision as the in-memory transport's for this message
                for delay in fm.send_fate(self.i, j, req.t, req.phase, req.rnd):
                    if delay <= 0.0:
                        self.link_pubs[j].put(data)
                    else:
                        self.sender.schedule(start + delay, self.link_pubs[j].put, data)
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
        pos = (req.t, PHASE_POSITION[req.phase], req.rnd)
        expected = self.neighbours
        if fm is None:
            deadline = start + self.dl.neighbour_round_timeout_s
        else:
            # Synchronous rounds, as the in-process engine models them: round k of the iteration closes at the
            # end of slot k, slot_base + (k + 1) * round_timeout, counted from the last env reply (which reaches
            # every agent at about the same time). A neighbour that waited a whole slot for a lost message is
            # late by that much in the next round, but its message still arrives before the slot's end, so a
            # copy delayed by less than round_timeout (minus scheduling noise) is never missed. Overloaded (more
            # than half a slot behind), the agent waits at least half a slot.
            slot_s = fm.config.round_timeout_ms / 1000.0
            base = self._slot_base if self._slot_base is not None else start
            deadline = max(base + (self._round_k + 1) * slot_s, start + slot_s / 2)
        self._round_k += 1
        while True:
            slot = self.nb_buf.get(pos)
            waiting = [j for j in expected if j not in slot and self.part.takes_part(j, req.t)]
            if not waiting or not self._pump(deadline):
                break
        self._round_waits.append(time.monotonic() - start)
        slot = self.nb_buf.take(pos)
        if len(slot) < len(expected):
            self.counters.add("round_deadline_misses")
            self.counters.add("missing_messages", len(expected) - len(slot))
        return {j: slot[j] for j in expected if slot.get(j) is not None}

    def _iteration(self, t: int) -> None:
        self._slot_base, self._round_k = None, 0
        gen = self.agent.iteration(t)
        req = next(gen)
        while True:
            resp = self._env(req) if isinstance(req, EnvRequest) else self._round(req)
            try:
                req = gen.send(resp)
            except StopIteration:
                return

    # ------------------------------------------------------------------ the process
    def _wait_for_peers(self, timeout_s: float | None = None, need_env: bool = True) -> None:
        timeout_s = self.dl.startup_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while "alive/env" not in self.alive or not all(self.part.alive(j) for j in self.neighbours):
            if not self._pump(deadline):
                absent = [f"agent/{j}" for j in self.neighbours if not self.part.alive(j)]
                if "alive/env" not in self.alive and need_env:
                    raise ProcessFailure(f"agent {self.i}: env server not up within {timeout_s} s", EXIT_STARTUP)
                self.log.warning("neighbours %s not up within %.1f s; going on without them", absent, timeout_s)
                return

    def _wait_for_neighbours_done(self) -> None:
        deadline = time.monotonic() + self.dl.startup_timeout_s
        while any(f"done/agent/{j}" not in self.alive and self.part.alive(j) for j in self.neighbours):
            if not self._pump(deadline):
                self.log.warning("neighbours not done within %.1f s; closing anyway", self.dl.startup_timeout_s)
                return

    def _apply_override(self, t: int, fault_log: JsonlWriter) -> None:
        """At an iteration boundary: a newer <run_dir>/faults_override.json replaces the fault configuration."""
        ov = self.overrides.poll(t)
        if ov is None:
            if self.overrides.error:
                self.log.warning("ignoring %s", self.overrides.error)
                self.overrides.error = None
            return
        self.fault_model = self._fault_model(ov.faults)
        self.persister.line(fault_log, {"t": t, "agent": self.i, "event": "fault_override", "version": ov.version,
                                        "faults": json.loads(ov.faults.model_dump_json())})
        self.log.info("iteration %d: fault override version %d applied", t, ov.version)

    def _checkpoint_bytes(self, t: int, report: dict | None, fault_line: dict | None) -> bytes:
        return encode_checkpoint(self.rid, self.i, t, self.agent.checkpoint(), report, fault_line,
                                 self.overrides.version)

    def _skip(self, reports: JsonlWriter, ts) -> None:
        for t in ts:
            self.skipped.append(t)
            self.persister.line(reports, {"t": t, "agent": self.i, "skipped": True,
                                          "restored_from": self.restored_from})

    def _rejoin(self, session, ck: dict, reports: JsonlWriter, fault_log: JsonlWriter, tokens: list) -> int | None:
        """Restarted: restore the checkpoint, find the iteration the run is at, skip to the next-but-one.

        Returns the iteration to take part from (its liveliness token declared into `tokens`), or None if the
        run has no iteration left for this agent.
        """
        c = int(ck["t"])
        self.agent.restore(ck["state"])
        self.restored_from = c
        iterations = self.cfg.params.iterations
        last = max((int(r["t"]) for r in read_jsonl(reports.path)), default=0)
        if c > last and ck.get("report") is not None:  # killed between the checkpoint and its report line
            if ck.get("fault_line") is not None:
                self.persister.line(fault_log, ck["fault_line"])
            self.persister.line(reports, ck["report"])
            last = c
        self.log.warning("restarted: restored the checkpoint of iteration %d", c)

        def run_over() -> bool:  # the env server has stepped its last iteration (then it declares done/env)
            return self.env_done_seen or self.files.env_summary.exists()

        def finished() -> None:
            self.log.warning("the run is over: nothing left to take part in")
            self._skip(reports, range(last + 1, iterations + 1))

        if c >= iterations or run_over():
            return finished()
        deadline = time.monotonic() + self.dl.startup_timeout_s
        while "alive/env" not in self.alive:
            if run_over():
                return finished()
            if not self._pump(deadline):
                raise ProcessFailure(f"agent {self.i}: restarted, but no env server within "
                                     f"{self.dl.startup_timeout_s} s", EXIT_ENV)
        self._wait_for_peers(min(self.dl.startup_timeout_s, 3.0), need_env=False)  # links to live neighbours
        deadline = time.monotonic() + self.dl.startup_timeout_s + self.dl.env_reply_s
        while self.obs_buf.newest is None:  # the env server steps every iteration for every agent, dead or not
            if run_over():
                return finished()
            if "alive/env" not in self.alive:
                raise ProcessFailure(f"agent {self.i}: the env server left while this agent was rejoining", EXIT_ENV)
            if not self._pump(deadline):
                raise ProcessFailure(f"agent {self.i}: restarted, but no env server message within "
                                     f"{deadline - time.monotonic():.0f} s", EXIT_ENV)
        t_join, token = last + 1, None
        for _attempt in range(20):
            # the newest message seen, not max(obs_buf): during the waits above the buffer may have filled with
            # old observations and dropped the newer ones as overflow
            t_now = self.obs_buf.newest[0]
            if t_now < t_join:
                break  # the run has not passed the s_0 step of t_join yet
            # The next-but-one iteration: its s_0 request normally reaches the env server long before that
            # iteration starts, so every peer agrees from which iteration on this agent takes part (its token
            # says so). The env server does not wait for it at t_join: if the request comes too late (a loaded
            # machine), the run went past t_join and this agent picks a later one.
            self._skip(reports, range(t_join, min(t_now + 2, iterations + 1)))
            t_join = t_now + 2
            if token is not None:
                token.undeclare()
                tokens.remove(token)
                token = None
            if t_join > iterations:
                return None
            token = session.liveliness().declare_token(P.alive_from_key(self.rid, self.i, t_join))
            tokens.append(token)
            self._drain()
        if token is None:
            tokens.append(session.liveliness().declare_token(P.alive_from_key(self.rid, self.i, t_join)))
        self.obs_buf.skip_to((t_join - 1, self.cfg.params.horizon))
        self.nb_buf.skip_to((t_join - 1, PHASE_AFTER_LAST, 0))
        self.agent.completed_iterations = t_join - 1
        self.rejoined_at = t_join
        self.log.warning("the run is at iteration %d; sitting out %d..%d, taking part again from %d", t_now,
                         last + 1, t_join - 1, t_join)
        return t_join

    def run(self) -> None:
        import zenoh

        try:
            ck = load_checkpoint(self.ckpt_path, self.rid, self.i)
        except (ValueError, OSError) as e:
            raise ProcessFailure(f"agent {self.i}: cannot use checkpoint {self.ckpt_path}: {e}", EXIT_CONFIG) from None
        conf, dict_file = agent_session_config(self.net, self.i, self.neighbours, self.files.agents)
        reports = JsonlWriter(self.files.agent_report(self.i))
        fault_log = JsonlWriter(self.files.agent_faults(self.i))
        self.persister = Persister()
        self.sender = DelayedSender()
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
            tokens = []
            if ck is None:
                tokens.append(session.liveliness().declare_token(P.alive_key(self.rid, f"agent/{self.i}")))
                self._wait_for_peers()
                atomic_write(self.ckpt_path, self._checkpoint_bytes(0, None, None))  # a restart always finds one
                tokens.append(session.liveliness().declare_token(P.ready_key(self.rid, self.i)))
                first_t = 1
            else:
                first_t = self._rejoin(session, ck, reports, fault_log, tokens)
            self.startup_s = time.monotonic() - t0
            self.log.info("ready after %.3f s (neighbours %s)", self.startup_s, list(self.neighbours))
            for t in range(first_t or self.cfg.params.iterations + 1, self.cfg.params.iterations + 1):
                self._apply_override(t, fault_log)
                start, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
                self._iteration(t)
                self._drain()
                rec = self._report(t, time.perf_counter() - start)
                rec["cpu_s"] = time.process_time() - cpu0  # this process, all threads (Zenoh's included)
                rec["main_thread_cpu_s"] = time.thread_time() - main0
                fault_line = None
                if self.fault_model is not None:
                    fault_line = {"t": t, "agent": self.i, **self.fault_model.take_tally().to_json()}
                # checkpoint first: a report line on disk always has its checkpoint (a restart re-adds a lost line)
                self.persister.checkpoint(self.ckpt_path, self._checkpoint_bytes(t, rec, fault_line))
                if fault_line is not None:
                    self.persister.line(fault_log, fault_line)
                self.persister.line(reports, rec)
                self.persister.check()
            self.sender.close()  # delayed copies still due go out before this agent says it is done
            atomic_save_npy(self.files.agent_theta(self.i), self.agent.theta)
            if self.agent.theta_at_t_hat is not None:
                atomic_save_npy(self.files.agent_theta_t_hat(self.i), self.agent.theta_at_t_hat)
            self.persister.close()
            if tokens:
                # Close only once no neighbour still waits for a message of ours (see PROTOCOL.md, "End of run").
                tokens.append(session.liveliness().declare_token(P.done_key(self.rid, f"agent/{self.i}")))
                self._wait_for_neighbours_done()
            self._drain()
            totals = self.counters.total()
            atomic_write_json(self.files.agent_summary(self.i), {
                "agent": self.i, "t_hat": self.agent.t_hat, "counters": totals,
                "rejected": rejected_view(totals), "startup_s": self.startup_s, "wall_time_s": time.monotonic() - t0,
                "restored_from": self.restored_from, "rejoined_at": self.rejoined_at, "skipped": self.skipped,
                "delayed_sends": self.sender.sent, "delayed_send_max_lateness_s": self.sender.max_lateness_s,
            })
            self.log.info("done: %d iterations in %.2f s; rejected %s", self.cfg.params.iterations,
                          time.monotonic() - t0, rejected_view(totals) or "none")
        finally:
            self.sender.close(0.0)
            self.persister.close()
            reports.close()
            fault_log.close()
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
    def body(run_file: RunFile, log) -> None:
        if run_file.cfg.algorithm != "distributed":
            raise ProcessFailure("the multi-process runtime runs algorithm = distributed only", EXIT_CONFIG)
        host = AgentHost(run_file, agent, run_dir or Path(run_config).parent, log)
        prof_dir = os.environ.get("MOMARL_PROFILE_DIR")
        if prof_dir:  # development aid: cProfile of this agent process
            import cProfile

            pr = cProfile.Profile(time.thread_time)
            pr.runctx("host.run()", globals(), {"host": host})
            pr.dump_stats(f"{prof_dir}/agent_{agent}.prof")
        else:
            host.run()

    return run_process(f"agent-{agent}", f"agent {agent}", run_config, body)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_agent(args.run_config, args.agent, args.run_dir)


if __name__ == "__main__":
    sys.exit(main())
