"""The agent host: one DistributedAgent state machine driven over any Links (docs/PROTOCOL.md).

Named parts, each testable on its own on in-memory Links with a manual clock (tests/test_agent_host.py):

  EnvClient       EnvRequest -> act message to the env server -> its obs reply (deadline; the env server gone)
  RoundScheduler  NeighbourRequest -> one message to every neighbour -> theirs, until the round's deadline
  Rejoin          a restarted agent: restore the checkpoint, find the run's iteration, sit out, take part again
  AgentHost       the run: start barrier, iterations, checkpoints, reports, fault overrides, the end of run

The receive path (agent_node.runtime.receive.Receiver) validates every message before a part sees it. The host is
the same for `momarl launch` (ZenohLinks, agent_node.process) and for in-memory runs (MemoryLinks).

Outputs in the run directory (agent_node.runtime.rundir.RunDir): agents/agent_<i>.jsonl (one report per iteration;
{"t", "agent", "skipped": true} for an iteration a restarted agent sat out), agents/faults_<i>.jsonl (the faults
injected on its outgoing links per iteration, and fault-override events), agents/ckpt_<i>.msgpack (checkpoint
after every iteration), agents/theta_<i>.npy and agents/theta_t_hat_<i>.npy (written atomically at the end),
agents/agent_<i>.summary.json.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from momarl.coordinator_free.agent import DistributedAgent, EnvRequest, EnvResponse, NeighbourRequest
from momarl.coordinator_free.schedule import PHASE_AFTER_LAST, PHASE_POSITION

from .adaptive import RetransmitTimer
from .checkpoint import Persister, encode_checkpoint, load_checkpoint
from .runtime import protocol as P
from .runtime.checkpoint_format import version_stamp
from .runtime.config import UserError, build_graph_from_config
from .runtime.faults import FaultConfig, FaultModel, OverrideWatcher, crash_points
from .runtime.links import FaultyLinks, Links, Message, MonotonicClock
from .runtime.netmodels import Deadlines
from .runtime.process_frame import (
    EXIT_CONFIG,
    EXIT_ENV,
    EXIT_ERROR,
    EXIT_STARTUP,
    MISSING_REASONS,
    Counters,
    ProcessFailure,
    RoundBuffer,
    percentiles,
    rejected_view,
    scheduled_crash,
)
from .runtime.receive import Peers, Receiver
from .runtime.runconfig import RunFile
from .runtime.rundir import JsonlWriter, RunDir, atomic_save_npy, atomic_write, atomic_write_json, read_jsonl

MAX_FUTURE_NB = 4096  # buffered future-round messages per neighbour (beyond: dropped as overflow); an honest one
# runs at most about an iteration ahead (the env steps hold every agent together): 402 rounds at the defaults
MAX_FUTURE_OBS = 64


class EnvRestarted(Exception):
    """A restarted env server's token names an iteration this agent must redo (AgentHost rolls back)."""


_EMPTY: dict = {}  # an empty slot (never written)


def _never(t: int) -> bool:
    return False


class EnvClient:
    """The agent's side of the env protocol: one act message per EnvRequest, the obs reply of the same (t, h)."""

    def __init__(self, links: Links, receiver: Receiver, peers: Peers, run: str, i: int, ctx: P.Context,
                 deadlines: Deadlines, counters: Counters):
        self.links, self.receiver, self.peers, self.run, self.i = links, receiver, peers, run, i
        self.ctx, self.dl, self.counters = ctx, deadlines, counters
        self.act_key = P.act_key(run, i)
        self.obs_key = P.obs_key(run, i)
        self.send_act = links.sender(self.act_key)
        self.obs_buf = RoundBuffer(MAX_FUTURE_OBS, passed=(0, 0))  # env messages by (t, h); one sender
        self.rtts: list[float] = []
        self.last_reply_at: float | None = None  # when the last reply came (the slot base of the rounds after it)
        self.restart_due: Callable[[int], bool] = _never  # t -> a restarted env server redoes t or earlier
        receiver.handlers["obs"] = self.on_obs

    def reset(self, passed: tuple) -> None:
        """A roll back: forget every observation; those after `passed` come again."""
        self.obs_buf = RoundBuffer(MAX_FUTURE_OBS, passed=passed)

    def on_obs(self, m: Message) -> None:
        if m.key != self.obs_key and P.parse_env_key(m.key, self.run, "obs") != self.i:
            raise P.Rejected("key", m.key[:80])
        msg = P.decode(m.data, "obs", self.ctx)
        if msg.src != P.ENV_SENDER:
            raise P.Rejected("sender", f"obs from {msg.src}")
        refused = self.obs_buf.offer((msg.t, msg.h), P.ENV_SENDER, msg)
        if refused:
            self.counters.add(refused)

    def request(self, req: EnvRequest, first: bool) -> EnvResponse:
        """first: the first request of the run (or of a rejoin), which may wait for the start-up as well."""
        data = P.encode_act(self.run, self.i, req.t, req.h, req.actions, self.ctx.n_actions)
        clock = self.links.clock
        start = clock.now()
        self.send_act(data)
        self.counters.add("env_messages_sent")
        self.counters.add("env_bytes_sent", len(data))
        window = self.dl.startup_timeout_s + self.dl.env_reply_s if first else self.dl.env_reply_s
        deadline = start + window
        pos = (req.t, req.h)
        while not self.obs_buf.get(pos):
            if self.restart_due(req.t):
                raise EnvRestarted
            if not self.peers.env_alive:  # wait for a restarted env server (launcher --restarts, compose restart)
                if self.receiver.wait_until(lambda: self.restart_due(req.t), clock.now() + self.dl.env_return_s):
                    raise EnvRestarted
                raise ProcessFailure(f"agent {self.i}: the env server left during iteration {req.t} step {req.h} "
                                     f"and no restarted one came within {self.dl.env_return_s:.1f} s", EXIT_ENV)
            deadline = self.receiver.pump_watched(deadline, self.dl.env_reply_s)
            if deadline is None:
                raise ProcessFailure(f"agent {self.i}: no env server reply for iteration {req.t} step {req.h} "
                                     f"within {window:.1f} s", EXIT_ENV)
        self.last_reply_at = clock.now()
        if req.h >= 0:
            self.rtts.append(self.last_reply_at - start)
        msg = self.obs_buf.take(pos)[P.ENV_SENDER]
        return EnvResponse(np.asarray(msg.s, dtype=np.int64), None if msg.r is None else np.asarray(msg.r))


class RoundScheduler:
    """One neighbour round: a message to every neighbour (body None where the state machine has nothing for it, so
    a receiver always knows whom to wait for), then the neighbours' messages of the same round until its deadline.

    Deadlines (Deadlines.round_schedule; docs/PROTOCOL.md, "Deadlines"):

    adaptive (the default): a neighbour whose link the fault model cannot drop in this iteration (`droppy`: no
    faults, or neither a drop probability nor a partition on that link) is waited for like in lockstep, up to
    neighbour_round_timeout_s (the crash bound: over a reliable transport its message is late, not lost, unless
    its sender died, which liveliness reports, or hangs); one silent that long is `suspect` and gets RTO deadlines
    until a message of its comes again. So a fault-free run equals `momarl train` bit for bit. For a link the
    fault model can drop, the round waits until a message of a later round from the neighbour
    shows that its message of this round is lost (its link delivers in order), or until the neighbour's own
    RetransmitTimer deadline (RFC 6298 from the measured arrival times, less the sender's own wait, `lag`;
    doubled once after a miss; moved up by a late message whose one-way delay shows a slower link), never longer
    than neighbour_round_timeout_s. A message that arrives after its round closed is kept, and used as that
    neighbour's contribution in a later round of the same absorb group (MessageSchedule.absorb_group: the relay
    phase; one ratio-consensus run) if the neighbour's own message of that round is missing.

    lockstep: fault-free, the round waits for every live neighbour (neighbour_round_timeout_s is a safety net).
    With injected faults, the in-process engine's model: round k of an iteration closes at the end of slot k,
    slot_base + (k + 1) * round_timeout, counted from the last env reply (which reaches every agent at about the
    same time). A neighbour that waited a whole slot for a lost message is late by that much in the next round,
    but its message still arrives before the slot's end, so a copy delayed by less than round_timeout (minus
    scheduling noise) is never missed. Overloaded (more than half a slot behind), the agent waits at least half a
    slot. Late messages are stale. So a lockstep run equals `momarl train`, also under faults."""

    def __init__(self, links: Links, receiver: Receiver, peers: Peers, run: str, i: int, neighbours: tuple[int, ...],
                 ctx: P.Context, deadlines: Deadlines, counters: Counters, fault_model):
        self.links, self.receiver, self.peers, self.run, self.i = links, receiver, peers, run, i
        self.neighbours, self.ctx, self.dl, self.counters = neighbours, ctx, deadlines, counters
        self.now = links.clock.now
        self.schedule = ctx.schedule
        self.fault_model = fault_model  # () -> FaultModel | None
        self.adaptive = deadlines.round_schedule == "adaptive"
        self.keys = {j: P.link_key(run, i, j) for j in neighbours}
        self.srcs = {P.link_key(run, j, i): j for j in neighbours}  # the keys of the links towards this agent
        self._nset = frozenset(neighbours)
        self.nb_buf = RoundBuffer(MAX_FUTURE_NB, passed=(0, 0, -1))  # by (t, phase position, round), then sender
        self.timers = {j: RetransmitTimer(deadlines.adaptive_min_ms / 1000.0, deadlines.neighbour_round_timeout_s,
                                          deadlines.adaptive_initial_ms / 1000.0) for j in neighbours}
        # (pos, src) -> (when it arrived, the sender's lag, its one-way delay: arrival minus the sender's ts)
        self.arrived: dict[tuple, tuple[float, float, float]] = {}
        self.lag = 0.0  # how long this agent's last round waited for messages that did not come (sent along)
        self.newest_from: dict[int, tuple] = {}  # src -> the latest position of a valid message from it
        self.late: dict[int, tuple[tuple, tuple, dict]] = {}  # src -> (absorb group, pos, body) of its newest late one
        self.used: dict[int, tuple] = {}  # src -> the position of its newest message handed to the state machine
        self.crash_s = deadlines.neighbour_round_timeout_s
        # adaptive: neighbours whose message was not there at the crash bound on a link the fault model cannot drop
        # (stopped, hung, a broken link): RTO deadlines for them until a message of theirs comes again
        self.suspect: set[int] = set()
        self.missed: Counter = Counter()  # (neighbour, reason) -> its messages missing since the last report
        self._droppy_at: tuple = (None, -1)  # (fault model, t) of self._droppy
        self._droppy: frozenset[int] = frozenset()  # neighbours whose link towards this agent may drop at that t
        self.waits: list[float] = []
        self.slot_base: float | None = None
        self.k = 0  # rounds so far in this iteration
        self.restart_due: Callable[[int], bool] = _never  # t -> a restarted env server redoes t or earlier
        self._consensus_phase = self.schedule.consensus_phase
        self._consensus_position = PHASE_POSITION[self._consensus_phase]
        self.sends = {j: links.link_sender(k, i, j) for j, k in self.keys.items()}
        receiver.handlers["nb"] = self.on_nb

    def reset(self, passed: tuple) -> None:
        """A roll back: forget every neighbour message; those after `passed` come again."""
        self.nb_buf = RoundBuffer(MAX_FUTURE_NB, passed=passed)
        self.arrived, self.newest_from, self.late, self.used = {}, {}, {}, {}
        self.lag, self.slot_base, self.k = 0.0, None, 0
        self.suspect = set()

    def _group(self, t: int, phase: str, rnd: int) -> tuple | None:
        g = self.schedule.absorb_group(phase, rnd)
        return None if g is None else (t, *g)

    def on_nb(self, m: Message) -> None:
        key_src = self.srcs.get(m.key)  # a neighbour's link towards this agent: both checks below hold
        if key_src is None:
            parsed = P.parse_link_key(m.key, self.run)
            if parsed is None or parsed[1] != self.i:
                raise P.Rejected("key", m.key[:80])
            key_src = parsed[0]
            if key_src not in self.neighbours:
                raise P.Rejected("sender", f"{key_src} is not a neighbour")
        msg = P.decode(m.data, "nb", self.ctx, key_src)
        if msg.src != key_src:
            raise P.Rejected("sender", f"envelope src {msg.src} on the link of {key_src}")
        self._accept(msg.src, (msg.t, PHASE_POSITION[msg.phase], msg.rnd), msg.phase, msg.lag, msg.ts, msg.body)

    def _accept(self, src: int, pos: tuple, phase: str, lag: float, ts: float, body: dict | None) -> None:
        """A valid message of neighbour src for round pos = (t, phase position, round)."""
        if pos > self.newest_from.get(src, ()):
            self.newest_from[src] = pos
        if self.suspect:
            self.suspect.discard(src)  # it sends again: wait for its messages again
        refused = self.nb_buf.offer(pos, src, body)
        if refused is None:
            now = self.now()
            self.arrived[(pos, src)] = (now, lag, now - ts)
            return
        if refused == "stale" and self.adaptive and pos > self.used.get(src, ()):
            # its round closed without it (not a second copy of one that was used): evidence about the link
            if self.timers[src].late(self.now() - ts):
                self.counters.add("deadline_shifts")
        if refused == "stale" and self.adaptive and body is not None:
            group = self._group(pos[0], phase, pos[2])
            prev = self.late.get(src)
            if group is not None and (prev is None or prev[1] < pos):
                self.late[src] = (group, pos, body)
                self.counters.add("late_received")
                return
        self.counters.add(refused)

    def begin_iteration(self) -> None:
        self.slot_base, self.k = None, 0

    def droppy(self, t: int) -> frozenset[int]:
        """The neighbours j whose link j -> this agent the fault model may drop in iteration t (FaultModel.can_drop:
        a pure function of the fault configuration, which changes only at iteration boundaries): adaptive rounds
        wait for the others' messages up to the crash bound, and use RTO deadlines for these."""
        fm = self.fault_model()
        if self._droppy_at[0] is not fm or self._droppy_at[1] != t:
            self._droppy_at = (fm, t)
            self._droppy = frozenset() if fm is None else frozenset(
                j for j in self.neighbours if fm.can_drop(j, self.i, t))
        return self._droppy

    def _why_missing(self, j: int, t: int, phase: str, rnd: int) -> str:
        """Why neighbour j's message of this round is missing: "gone" (it does not take part), "drop" (the fault
        model lost it: the sender computes the same pure function), else "late" (not there by the deadline)."""
        if not self.peers.takes_part(j, t):
            return "gone"
        fm = self.fault_model()
        if fm is not None and fm.dropped(j, self.i, t, phase, rnd):
            return "drop"
        return "late"

    def lockstep_deadline(self, start: float) -> float:
        fm = self.fault_model()
        if fm is None:
            return start + self.dl.neighbour_round_timeout_s
        slot_s = fm.config.round_timeout_ms / 1000.0
        base = self.slot_base if self.slot_base is not None else start
        return max(base + (self.k + 1) * slot_s, start + slot_s / 2)

    def _send(self, req: NeighbourRequest) -> None:
        outgoing = req.outgoing
        if not outgoing.keys() <= self._nset:
            unknown = set(outgoing) - self._nset
            raise ProcessFailure(f"agent {self.i}: the state machine addressed non-neighbours {sorted(unknown)}",
                                 EXIT_ERROR)
        encoded = P.encode_nb_many(self.run, self.i, req.t, req.phase, req.rnd,
                                   {j: outgoing.get(j) for j in self.neighbours}, self.lag, self.now())
        sends, t, phase, rnd = self.sends, req.t, req.phase, req.rnd
        for j, data in encoded.items():
            sends[j](data, t, phase, rnd)
        c = self.counters.c
        for j, data in encoded.items():
            if outgoing.get(j) is None:
                c["empty_messages_sent"] += 1
                c["empty_bytes_sent"] += len(data)
            else:
                c["messages_sent"] += 1
                c["bytes_sent"] += len(data)

    def round(self, req: NeighbourRequest) -> dict[int, dict]:
        now, t, nbs = self.now, req.t, self.neighbours
        start = now()
        self._send(req)
        pos = (t, PHASE_POSITION[req.phase], req.rnd)
        lockstep_deadline = None if self.adaptive else self.lockstep_deadline(start)  # slot k, then k + 1
        self.k += 1
        slots, newest, takes_part = self.nb_buf.slots, self.newest_from, self.peers.takes_part
        if self.adaptive:
            # wait for every live neighbour whose message of pos is neither here nor known lost (a later one came),
            # until the latest of their deadlines; who takes part and a restart change only with the liveliness
            # (Peers.version)
            # (a link the fault model cannot drop waits up to the crash bound: its message is late, not lost)
            timers, pump, restart_due, peers = self.timers, self.receiver.pump, self.restart_due, self.peers
            droppy, suspect, crash_s = self.droppy(t), self.suspect, self.crash_s
            seen, live = -1, nbs
            while True:
                if peers.version != seen:
                    seen = peers.version
                    if restart_due(t):
                        break
                    live = [j for j in nbs if takes_part(j, t)]
                slot = slots.get(pos, _EMPTY)
                rto = -1.0
                for j in live:
                    if j not in slot and not newest.get(j, ()) > pos:
                        r = timers[j].rto if j in droppy or j in suspect else crash_s
                        if r > rto:
                            rto = r
                if rto < 0.0 or not pump(start + rto):
                    break
        else:
            def complete() -> bool:
                if self.restart_due(t):
                    return True  # a restarted env server redoes this iteration: stop waiting (raised below)
                slot = slots.get(pos, _EMPTY)
                return all(j in slot or not takes_part(j, t) for j in nbs)

            self.receiver.wait_until(complete, lockstep_deadline)
        if self.restart_due(t):
            raise EnvRestarted
        closed = now()
        self.waits.append(closed - start)
        slot = self.nb_buf.take(pos)
        arrived = self.arrived
        stamps = {}
        last_at = start
        if arrived:
            for j in nbs:
                st = arrived.pop((pos, j), None)
                if st is not None:
                    stamps[j] = st
                    if st[0] > last_at:
                        last_at = st[0]
        absent = [j for j in nbs if j not in slot] if len(slot) < len(nbs) else ()
        self.lag = closed - last_at if any(takes_part(j, t) for j in absent) else 0.0
        if self.adaptive:
            timers = self.timers
            for j, st in stamps.items():
                timer = timers[j]
                timer.sample(st[0] - start - st[1])
                timer.one_way(st[2])
            droppy = self.droppy(t)
            for j in absent:
                if j not in stamps and takes_part(j, t) and not newest.get(j, ()) > pos:
                    if j in droppy or j in self.suspect:
                        timers[j].miss()  # silence, not a loss proven by a later message: back off
                    else:  # silent up to the crash bound on a link without injected loss: stopped, hung, cut off
                        self.suspect.add(j)
                        self.counters.add("suspected")
                        if self.counters.c["suspected"] <= 3:
                            self.receiver.log.warning(
                                "agent %d's message of iteration %d %s round %d not there after %.1f s: RTO deadlines "
                                "for it until it sends again", j, t, req.phase, req.rnd, self.crash_s)
        used, out = self.used, {}
        for j in nbs:
            if j in slot:
                used[j] = pos
                body = slot[j]
            else:
                body = None
                group = self._group(t, req.phase, req.rnd)
                late = self.late.get(j)
                if group is not None and late is not None and late[0] == group and late[1] > used.get(j, ()):
                    body = late[2]
                    del self.late[j]
                    self.counters.add("late_used")
                    used[j] = late[1]
            if body is not None:
                out[j] = body
        if absent:
            self.counters.add("round_deadline_misses")
            self.counters.add("missing_messages", len(absent))
            for j in absent:
                why = self._why_missing(j, t, req.phase, req.rnd)
                self.counters.add("missing_" + why)
                self.missed[(j, why)] += 1
        if len(arrived) > MAX_FUTURE_NB:  # arrival stamps of rounds that were skipped (a rejoin)
            self.arrived = {k: v for k, v in arrived.items() if k[0] > pos}
        return out


class AgentHost:
    def __init__(self, run_file: RunFile, i: int, run_dir, log, links: Links):
        """links: this agent's endpoint (protocol.agent_endpoint); the host wraps it with the fault model."""
        cfg, net, spec = run_file
        if not 0 <= i < cfg.env.n_agents:
            raise ProcessFailure(f"--agent {i} outside 0..{cfg.env.n_agents - 1}", EXIT_CONFIG)
        try:
            graph = build_graph_from_config(cfg.env)  # the graph and the sizes: the agent never builds the env
        except UserError as e:
            raise ProcessFailure(str(e), EXIT_CONFIG) from None
        self.cfg, self.net, self.i, self.log, self.spec = cfg, net, i, log, spec
        self.rid = net.run_id
        self.agent = DistributedAgent(i, graph, spec, cfg.params, cfg.seed)
        self.neighbours = self.agent.neighbours
        self.graph = graph
        self.files = RunDir(run_dir)
        self.files.agents.mkdir(parents=True, exist_ok=True)
        self.dl = net.deadlines
        self.counters = Counters()
        self.fault_model = self._fault_model(cfg.faults)
        self.links = FaultyLinks(links, lambda: self.fault_model)
        self.peers = Peers(self.rid, log, cfg.env.n_agents)
        self.receiver = Receiver(self.links, self.peers, self.counters, log, {})
        ctx = P.make_context(cfg, spec, self.rid, i, net.max_message_bytes, graph)
        self.env = EnvClient(self.links, self.receiver, self.peers, self.rid, i, ctx, self.dl, self.counters)
        self.rounds = RoundScheduler(self.links, self.receiver, self.peers, self.rid, i, self.neighbours, ctx, self.dl,
                                     self.counters, lambda: self.fault_model)
        self.overrides = OverrideWatcher(self.files.faults_override)
        self.persister: Persister | None = None
        self.ckpt_path = self.files.agent_checkpoint(i)
        self.startup_s: float | None = None
        self.restored_from: int | None = None
        self.rejoined_at: int | None = None
        self.skipped: list[int] = []
        self.tokens: list = []
        # Crash and restart of the env server (docs/PROTOCOL.md): the states after the last two completed
        # iterations (t -> {"t", "state", "report", "fault_line"}), the restart number of the env server this agent
        # works with, and the output lines of the last completed iteration, written once the env server has
        # started the next one (then no restart can redo it).
        self.snaps: dict[int, dict] = {}
        self.env_k = 0
        self.unconfirmed: tuple[int, list] | None = None
        self.first_requests: set[int] = {1}  # iterations whose s_0 request may wait for a start-up
        self.env.restart_due = self.rounds.restart_due = self._restart_due
        # scheduled crashes of this agent: it dies early in each of these iterations, once t - 1 is confirmed (a
        # restarted process drops the ones up to where it rejoins); `die` is injectable for an in-process host
        self.crash_at = crash_points(self.cfg.faults.crashes, i)
        self.die: Callable[[str], None] = lambda what: scheduled_crash(self.log, what)

    def _fault_model(self, faults: FaultConfig) -> FaultModel | None:
        return FaultModel(faults, self.cfg.env.n_agents, self.graph.edges) if faults.active else None

    # ------------------------------------------------------------------ one iteration
    def _iteration(self, t: int) -> None:
        self.rounds.begin_iteration()
        gen = self.agent.iteration(t)
        req = next(gen)
        while True:
            if isinstance(req, EnvRequest):
                resp = self.env.request(req, first=req.h < 0 and req.t in self.first_requests)
                self.rounds.slot_base = self.env.last_reply_at
                if req.h < 0:
                    self._confirm()  # the env server has started t: no restart redoes t - 1 any more
                    if t in self.crash_at:
                        self._durable()  # the lines of t - 1 on disk: the launcher sees where the crash was
                        self.die(f"agent {self.i} early in iteration {t}")
            else:
                resp = self.rounds.round(req)
            try:
                req = gen.send(resp)
            except StopIteration:
                return

    # ------------------------------------------------------------------ start and end
    def _now(self) -> float:
        return self.links.clock.now()

    def _declare(self, state: str, t_from: int = 1):
        tok = self.links.declare_token(P.live_key(self.rid, state, self.i, t_from))
        self.tokens.append(tok)
        return tok

    def wait_for_peers(self, timeout_s: float | None = None, need_env: bool = True) -> None:
        timeout_s = self.dl.startup_timeout_s if timeout_s is None else timeout_s
        up = self.receiver.wait_until(
            lambda: self.peers.env_alive and all(self.peers.alive(j) for j in self.neighbours), self._now() + timeout_s)
        if not up:
            if not self.peers.env_alive and need_env:
                raise ProcessFailure(f"agent {self.i}: env server not up within {timeout_s} s", EXIT_STARTUP)
            absent = [f"agent/{j}" for j in self.neighbours if not self.peers.alive(j)]
            self.log.warning("neighbours %s not up within %.1f s; going on without them", absent, timeout_s)

    def _wait_for_neighbours_done(self) -> None:
        if not self.receiver.wait_until(
                lambda: all(self.peers.done(j) or not self.peers.alive(j) for j in self.neighbours),
                self._now() + self.dl.startup_timeout_s):
            self.log.warning("neighbours not done within %.1f s; closing anyway", self.dl.startup_timeout_s)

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
        """The state after t (kept in memory too) and the one after t - 1 ("prev"): a restarted env server or a
        resumed run may redo either iteration's successor."""
        snap = {"t": t, "state": self.agent.checkpoint(), "report": report, "fault_line": fault_line}
        self.snaps = {k: v for k, v in self.snaps.items() if k == t - 1}
        self.snaps[t] = snap
        return encode_checkpoint(self.rid, self.i, t, snap["state"], report, fault_line, self.overrides.version,
                                 {"prev": self.snaps.get(t - 1), "env_restart": self.env_k, "version": version_stamp()})

    # ------------------------------------------------------------------ the env server restarted
    def _restart_due(self, t: int) -> bool:
        tok = self.peers.env_newest()
        return tok is not None and tok.restart > self.env_k and tok.t_from <= t

    def _confirm(self) -> None:
        """The output lines of the last completed iteration go to disk."""
        if self.unconfirmed is not None:
            for writer, rec in self.unconfirmed[1]:
                self.persister.line(writer, rec)
            self.unconfirmed = None

    def _durable(self) -> None:
        """Wait until everything queued for the writer thread (this iteration's checkpoint) is on disk."""
        done = threading.Event()

        class _Mark:
            def write(self, _rec):
                done.set()

        self.persister.line(_Mark(), {})
        if not done.wait(self.dl.startup_timeout_s):
            raise ProcessFailure(f"agent {self.i}: the checkpoint was not written within {self.dl.startup_timeout_s} s",
                                 EXIT_ERROR)
        self.persister.check()

    def _roll_back(self) -> int:
        """A restarted env server redoes iteration r: back to the state after r - 1 (docs/PROTOCOL.md)."""
        tok = self.peers.env_newest()
        r = tok.t_from
        snap = self.snaps.get(r - 1)
        if snap is None:
            raise ProcessFailure(f"agent {self.i}: the env server restarted from iteration {r}, but this agent holds "
                                 f"its state after iterations {sorted(self.snaps)} only", EXIT_ENV)
        self.agent.restore(snap["state"])
        self.env_k = tok.restart
        self.snaps = {k: v for k, v in self.snaps.items() if k <= r - 1}
        if self.unconfirmed is not None and self.unconfirmed[0] >= r:
            self.unconfirmed = None  # redone: its lines are written after the redo
        self.env.reset((r - 1, self.cfg.params.horizon))
        self.rounds.reset((r - 1, PHASE_AFTER_LAST, 0))
        if self.fault_model is not None:
            self.fault_model.take_tally()
        self.first_requests.add(r)
        self.log.warning("the env server restarted (restart %d): redoing iteration %d from the state after %d",
                         tok.restart, r, r - 1)
        return r

    def skip(self, reports: JsonlWriter, ts) -> None:
        for t in ts:
            self.skipped.append(t)
            self.persister.line(reports, {"t": t, "agent": self.i, "skipped": True,
                                          "restored_from": self.restored_from})

    def run(self) -> None:
        try:
            ck = load_checkpoint(self.ckpt_path, self.rid, self.i)
        except (ValueError, OSError) as e:
            raise ProcessFailure(f"agent {self.i}: cannot use checkpoint {self.ckpt_path}: {e}", EXIT_CONFIG) from None
        reports = JsonlWriter(self.files.agent_report(self.i))
        fault_log = JsonlWriter(self.files.agent_faults(self.i))
        self.persister = Persister()
        t0 = self._now()
        try:
            if ck is None:
                self._declare("alive")
                self.wait_for_peers()
                tok = self.peers.env_newest()
                self.env_k = tok.restart if tok is not None else 0
                atomic_write(self.ckpt_path, self._checkpoint_bytes(0, None, None))  # a restart always finds one
                self._declare("ready")
                first_t = 1
            else:
                first_t = Rejoin(self, reports, fault_log).run(ck)
                self.crash_at = frozenset(t for t in self.crash_at if t > (first_t or self.cfg.params.iterations))
            self.startup_s = self._now() - t0
            self.log.info("ready after %.3f s (neighbours %s)", self.startup_s, list(self.neighbours))
            t = first_t or self.cfg.params.iterations + 1
            while t <= self.cfg.params.iterations:
                try:
                    self._run_iteration(t, reports, fault_log)
                    t += 1
                except EnvRestarted:
                    t = self._roll_back()
            self._confirm()
            self.links.flush()  # delayed copies still due go out before this agent says it is done
            atomic_save_npy(self.files.agent_theta(self.i), self.agent.theta)
            if self.agent.theta_at_t_hat is not None:
                atomic_save_npy(self.files.agent_theta_t_hat(self.i), self.agent.theta_at_t_hat)
            self.persister.close()
            if self.tokens:
                # Close only once no neighbour still waits for a message of ours (see PROTOCOL.md, "End of run").
                self._declare("done")
                self._wait_for_neighbours_done()
            self.receiver.drain()
            self._write_summary(t0)
        finally:
            self.links.flush(0.0)
            self.persister.close()
            reports.close()
            fault_log.close()

    def _run_iteration(self, t: int, reports: JsonlWriter, fault_log: JsonlWriter) -> None:
        self._apply_override(t, fault_log)
        start, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
        self._iteration(t)
        self.receiver.drain()
        rec = self._report(t, time.perf_counter() - start)
        rec["cpu_s"] = time.process_time() - cpu0  # this process, all threads (Zenoh's included)
        rec["main_thread_cpu_s"] = time.thread_time() - main0
        fault_line = None
        if self.fault_model is not None:
            fault_line = {"t": t, "agent": self.i, **self.fault_model.take_tally().to_json()}
        # The checkpoint is on disk before the next iteration's first request (so the env server's checkpoint of
        # that iteration names a state every agent holds); the lines follow once the env server has started the
        # next iteration (a restarted one redoes at most the one it was in). A restart re-adds a lost line.
        self.persister.checkpoint(self.ckpt_path, self._checkpoint_bytes(t, rec, fault_line))
        self._durable()
        self.unconfirmed = (t, ([(fault_log, fault_line)] if fault_line is not None else []) + [(reports, rec)])

    def _write_summary(self, t0: float) -> None:
        totals = self.counters.total()
        timer = self.links.clock.timer if isinstance(self.links.clock, MonotonicClock) else None
        atomic_write_json(self.files.agent_summary(self.i), {
            "agent": self.i, "t_hat": self.agent.t_hat, "counters": totals,
            "rejected": rejected_view(totals), "startup_s": self.startup_s, "wall_time_s": self._now() - t0,
            "restored_from": self.restored_from, "rejoined_at": self.rejoined_at, "skipped": self.skipped,
            "delayed_sends": self.links.delayed,
            "delayed_send_max_lateness_s": timer.max_lateness_s if timer is not None else 0.0,
            "deadlines": {str(j): tm.state() for j, tm in self.rounds.timers.items()} if self.rounds.adaptive else {},
        })
        self.log.info("done: %d iterations in %.2f s; rejected %s", self.cfg.params.iterations, self._now() - t0,
                      rejected_view(totals) or "none")

    def _report(self, t: int, wall: float) -> dict:
        # the state machine's count: into the counters (summary, totals)
        if self.counters.catch_up("insane_consensus", self.agent.insane_consensus):
            self.log.warning("iteration %d: a consensus result was absurd (a neighbour's values); replaced by "
                             "this agent's own (counted as insane_consensus)", t)
        self.receiver.count_inbound_dropped()
        d = self.counters.delta()
        rec = {k: _jsonable(v) for k, v in dataclasses.asdict(self.agent.last_report).items()}  # every field
        rejected = rejected_view(d)
        rec.update({
            "t": t, "agent": self.i,
            "wall_time": wall,
            "messages_sent": d.get("messages_sent", 0), "bytes_sent": d.get("bytes_sent", 0),
            "env_messages_sent": d.get("env_messages_sent", 0), "env_bytes_sent": d.get("env_bytes_sent", 0),
            "received": d.get("received", 0),
            "rejected": rejected, "rejected_total": sum(rejected.values()),
            "stale": d.get("stale", 0), "duplicate": d.get("duplicate", 0), "overflow": d.get("overflow", 0),
            "round_deadline_misses": d.get("round_deadline_misses", 0),
            "missing_messages": d.get("missing_messages", 0), "inbound_dropped": d.get("inbound_dropped", 0),
            "missing_by_reason": {k: d.get("missing_" + k, 0) for k in MISSING_REASONS},
            # which: [neighbour, reason, messages] for the links towards this agent that missed any
            "missing_from": [[j, why, n] for (j, why), n in sorted(self.rounds.missed.items())],
            "env_rtt_s": percentiles(self.env.rtts), "round_wait_s": percentiles(self.rounds.waits),
        })
        self.env.rtts, self.rounds.waits = [], []
        self.rounds.missed.clear()
        return rec


class Rejoin:
    """A restarted agent: restore the checkpoint, find the iteration the run is at, skip to the next-but-one.

    Or, when the env server was restarted since this checkpoint (its token's restart number is higher than the
    one the checkpoint names) and redoes an iteration r whose predecessor's state the checkpoint holds (its own or
    its "prev"): every process of the run was restarted (`momarl launch --resume`, compose restart policies), and
    this agent takes part from r like a first process, from the state after r - 1 (`_redo`).

    run(ck) returns the iteration to take part from (its liveliness token declared), or None if the run has no
    iteration left for this agent (docs/PROTOCOL.md, "Crash and restart")."""

    def __init__(self, host: AgentHost, reports: JsonlWriter, fault_log: JsonlWriter):
        self.host, self.reports, self.fault_log = host, reports, fault_log

    def _readd(self, ck: dict, upto: int) -> int:
        """Re-add the report (and fault) lines of the checkpoint's iterations <= upto that the kill lost (they go to
        disk after the checkpoint); returns the last iteration with a report line."""
        h = self.host
        last = max((int(r["t"]) for r in read_jsonl(self.reports.path)), default=0)
        for snap in (ck.get("prev"), ck):
            if snap is None or not last < int(snap["t"]) <= upto or snap.get("report") is None:
                continue
            if snap.get("fault_line") is not None:
                h.persister.line(self.fault_log, snap["fault_line"])
            h.persister.line(self.reports, snap["report"])
            last = int(snap["t"])
        return last

    def _restore(self, ck: dict) -> int:
        """Restore the state; returns the last iteration with a report line (re-adding one lost by the kill)."""
        h = self.host
        c = int(ck["t"])
        h.agent.restore(ck["state"])
        h.restored_from = c
        h.snaps = {k: v for k, v in ((int(x["t"]), x) for x in (ck.get("prev"), ck) if x is not None)}
        last = self._readd(ck, c)
        h.log.warning("restarted: restored the checkpoint of iteration %d", c)
        return last

    def _redo(self, ck: dict, tok: P.LiveToken) -> int | None:
        """The env server was restarted too and redoes iteration r = tok.t_from: take part from r, from the state
        after r - 1 (None if the checkpoint does not hold it)."""
        h = self.host
        r = tok.t_from
        snap = next((x for x in (ck, ck.get("prev")) if x is not None and int(x["t"]) == r - 1), None)
        if snap is None:
            return None
        h.agent.restore(snap["state"])
        h.restored_from = r - 1
        self._readd(ck, r - 1)
        h.snaps = {r - 1: snap}
        h.env_k = tok.restart
        h.first_requests.add(r)
        h._declare("alive")
        h.wait_for_peers()
        h._declare("ready")
        h.log.warning("restarted with the env server (restart %d): redoing from iteration %d, the state after %d "
                      "restored", tok.restart, r, r - 1)
        return r

    def _run_over(self) -> bool:  # the env server has stepped its last iteration (then it declares done/env)
        return self.host.peers.env_done_seen or self.host.files.env_summary.exists()

    def run(self, ck: dict) -> int | None:
        h = self.host
        iterations = h.cfg.params.iterations
        if ck.get("version", version_stamp()) != version_stamp():
            raise ProcessFailure(f"agent {h.i}: checkpoint {h.ckpt_path} was written by {ck['version']}, this is "
                                 f"{version_stamp()}", EXIT_CONFIG)
        if not self._run_over():
            # the env server (a restarted one names the iteration to redo); not long if this agent had finished
            wait = h.dl.startup_timeout_s if int(ck["t"]) < iterations else min(h.dl.startup_timeout_s, 5.0)
            h.receiver.wait_until(lambda: h.peers.env_alive or self._run_over(), h._now() + wait)
            tok = h.peers.env_newest()
            if tok is not None and not self._run_over():
                if tok.restart > int(ck.get("env_restart", 0)):
                    r = self._redo(ck, tok)
                    if r is not None:
                        return r
                h.env_k = tok.restart
        last = self._restore(ck)

        def finished() -> None:
            h.log.warning("the run is over: nothing left to take part in")
            h.skip(self.reports, range(last + 1, iterations + 1))

        if int(ck["t"]) >= iterations or self._run_over():
            return finished()
        deadline = h._now() + h.dl.startup_timeout_s
        if not h.receiver.wait_until(lambda: h.peers.env_alive or self._run_over(), deadline):
            raise ProcessFailure(f"agent {h.i}: restarted, but no env server within {h.dl.startup_timeout_s} s",
                                 EXIT_ENV)
        if self._run_over():
            return finished()
        h.wait_for_peers(min(h.dl.startup_timeout_s, 3.0), need_env=False)  # links to live neighbours
        obs = h.env.obs_buf
        window = h.dl.startup_timeout_s + h.dl.env_reply_s
        deadline = h._now() + window
        # the env server steps every iteration for every agent, dead or not: its messages say where the run is
        while obs.newest is None:
            if self._run_over():
                return finished()
            if not h.peers.env_alive:
                raise ProcessFailure(f"agent {h.i}: the env server left while this agent was rejoining", EXIT_ENV)
            deadline = h.receiver.pump_watched(deadline, window)
            if deadline is None:
                raise ProcessFailure(f"agent {h.i}: restarted, but no env server message within {window:.0f} s",
                                     EXIT_ENV)
        t_join, token, t_now = last + 1, None, obs.newest[0]
        for _attempt in range(20):
            # the newest message seen, not max(obs_buf): during the waits above the buffer may have filled with
            # old observations and dropped the newer ones as overflow
            t_now = obs.newest[0]
            if t_now < t_join:
                break  # the run has not passed the s_0 step of t_join yet
            # The next-but-one iteration: its s_0 request normally reaches the env server long before that
            # iteration starts, so every peer agrees from which iteration on this agent takes part (its token
            # says so). The env server does not wait for it at t_join: if the request comes too late (a loaded
            # machine), the run went past t_join and this agent picks a later one.
            h.skip(self.reports, range(t_join, min(t_now + 2, iterations + 1)))
            t_join = t_now + 2
            if token is not None:
                token.undeclare()
                h.tokens.remove(token)
                token = None
            if t_join > iterations:
                return None
            token = h._declare("alive", t_join)
            h.receiver.drain()
        if token is None:
            h._declare("alive", t_join)
        obs.skip_to((t_join - 1, h.cfg.params.horizon))
        h.rounds.nb_buf.skip_to((t_join - 1, PHASE_AFTER_LAST, 0))
        h.agent.completed_iterations = t_join - 1
        h.rejoined_at = t_join
        h.log.warning("the run is at iteration %d; sitting out %d..%d, taking part again from %d", t_now,
                      last + 1, t_join - 1, t_join)
        return t_join


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v
