"""The env-server OS process of a multi-process run over Zenoh.

    momarl env-server --run-config RUN_DIR/run_config.json      (or python -m momarl.env_server.process ...)

It owns the environment (env_server.factory.build_env) and the same EnvServerCore the in-process engine
uses (env_server.factory.make_env_server: same RNG stream, hence the same trajectories). For every step
it waits for every agent's action (deadline), steps the joint transition once for all E episodes
and sends each agent one message with only its own local states and rewards. It never relays
anything between agents. Protocol: docs/PROTOCOL.md.

`EnvServerHost` runs on any Links (agent_node.runtime.links): ZenohLinks here, MemoryLinks in unit tests; its receive
path is the agent's (agent_node.runtime.receive). Outputs in the run directory: env_metrics.jsonl (one line per
iteration: EnvServerCore.finish() and the server's network counters), ready.json (when every agent is ready),
env_server.summary.json.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime.checkpoint_format import set_rng_state
from momarl.agent_node.runtime.config import UserError, build_graph_from_config
from momarl.agent_node.runtime.envs import stay_action
from momarl.agent_node.runtime.faults import crash_points
from momarl.agent_node.runtime.links import Links, Message, MonotonicClock, ZenohLinks
from momarl.agent_node.runtime.process_frame import (
    EXIT_CONFIG,
    EXIT_ENV,
    EXIT_STARTUP,
    Counters,
    ProcessFailure,
    RoundBuffer,
    rejected_view,
    run_process,
    run_profiled,
    scheduled_crash,
)
from momarl.agent_node.runtime.receive import Peers, Receiver
from momarl.agent_node.runtime.runconfig import RunFile
from momarl.agent_node.runtime.rundir import JsonlWriter, RunDir, atomic_write_json, read_jsonl
from momarl.agent_node.runtime.sessions import env_session_config
from momarl.agent_node.runtime.sizes import transport_limit

from .checkpoint import load_env_checkpoint, write_env_checkpoint
from .factory import build_env, env_spec_of, make_env_server
from .progress import ProgressLog

MAX_FUTURE_ACTS = 256  # buffered actions per agent (beyond: dropped as overflow); an honest agent sends step h + 1
# only after the reply to step h, so it is at most a step (or the next iteration's s_0 request) ahead


class EnvServerHost:
    def __init__(self, run_file: RunFile, run_dir: Path, log, links: Links):
        """links: the env server's endpoint (protocol.env_endpoint)."""
        cfg, net, spec = run_file
        self.cfg, self.net, self.log, self.links = cfg, net, log, links
        self.rid = net.run_id
        try:
            self.env = build_env(cfg.env)
        except UserError as e:
            raise ProcessFailure(str(e), EXIT_CONFIG) from None
        self.spec = env_spec_of(self.env)
        if self.spec != spec:
            raise ProcessFailure(f"the run config's env_spec {spec} is not this environment's {self.spec}",
                                 EXIT_CONFIG)
        self.core = make_env_server(self.env, cfg.params, cfg.seed)
        self.n = cfg.env.n_agents
        # the action that replaces a late one (None: stop instead); "stay" is the environment's (runtime.envs)
        self.missing_action = stay_action(cfg.env) if net.missing_action == "stay" else net.missing_action
        self.ctx = P.make_context(cfg, self.spec, self.rid, P.ENV_SENDER, net.max_message_bytes)
        self.dl = net.deadlines
        # scheduled crashes of this process: it dies early in each of these iterations (a restart drops the ones
        # it starts at or before); `die` is injectable so an in-process host can stand in for the kill
        self.crash_at = crash_points(cfg.faults.crashes, None)
        self.die: Callable[[str], None] = lambda what: scheduled_crash(self.log, what)
        self.files = RunDir(run_dir)
        self.counters = Counters()
        self.peers = Peers(self.rid, log, self.n)
        self.receiver = Receiver(links, self.peers, self.counters, log, {"act": self._on_act})
        self.receiver.on_item = self._check_ready
        self.obs_keys = [P.obs_key(self.rid, i) for i in range(self.n)]
        self.send_obs = [links.sender(k) for k in self.obs_keys]
        self.act_srcs = {P.act_key(self.rid, i): i for i in range(self.n)}  # the keys of the agents of this run
        self.part: set[int] = set()  # agents taking part in the current iteration (their s_0 request came)
        self._last_missing: tuple = ()
        self.acts = RoundBuffer(MAX_FUTURE_ACTS, passed=(0, -2))  # actions by (t, h), then agent
        self.ready_written = False
        self.t0 = links.clock.now()
        self.first_t = 1  # the first iteration this process steps (a restarted one: the checkpoint's)
        self.restarts = 0  # how often the env server was restarted before this process (its checkpoint says)
        self.pending: dict | None = None  # env_metrics line of the previous iteration, written once t has started
        self.metrics: JsonlWriter | None = None
        self.progress: ProgressLog | None = None

    # ------------------------------------------------------------------ receive path
    def _on_act(self, m: Message) -> None:
        key_src = self.act_srcs.get(m.key)
        if key_src is None:
            key_src = P.parse_env_key(m.key, self.rid, "act")
        if key_src is None:
            raise P.Rejected("key", m.key[:80])
        if not 0 <= key_src < self.n:
            raise P.Rejected("sender", f"agent {key_src} is not in this run")
        msg = P.decode(m.data, "act", self.ctx, key_src)
        if msg.src != key_src:
            raise P.Rejected("sender", f"envelope src {msg.src} on the key of agent {key_src}")
        refused = self.acts.offer((msg.t, msg.h), msg.src, msg.a)
        if refused:
            self.counters.add(refused)

    def _not_ready(self) -> list[int]:
        return [i for i in range(self.n) if not self.peers.ready(i)]

    def _check_ready(self) -> None:
        if self.ready_written or self._not_ready():
            return
        self.ready_written = True
        startup = self.links.clock.now() - self.t0
        atomic_write_json(self.files.ready, {"run_id": self.rid, "agents": self.n, "ready_after_s": startup,
                                             "time": time.time()})
        self.log.info("all %d agents ready after %.3f s", self.n, startup)

    # ------------------------------------------------------------------ stepping
    def _expected(self, t: int, h: int) -> set[int]:
        """Whose request (t, h) to wait for: before the start barrier every agent; then the agents whose liveliness
        token says they take part in iteration t, and for h >= 0 only those whose s_0 request of t came (a dead
        agent is not waited for; a restarted one only after the iteration its token names)."""
        if not self.ready_written:
            return set(range(self.n))
        live = {i for i in range(self.n) if self.peers.takes_part(i, t)}
        if h < 0:  # a restarted agent joins if its s_0 request is there in time; never waited for (it may lag)
            return {i for i in live if not self.peers.joining(i, t)}
        return live & self.part

    def _collect(self, t: int, h: int) -> dict[int, np.ndarray | None]:
        """Wait for the requests (t, h) of the agents taking part. Deadline: env_step_timeout_s after the first one
        arrived (startup_timeout_s for the first step of the run), idle_timeout_s while none has arrived."""
        pos = (t, h)
        first = t == self.first_t and h < 0
        idle_s = self.dl.startup_timeout_s if first else self.dl.idle_timeout_s
        step_s = self.dl.startup_timeout_s if first else self.dl.env_step_timeout_s
        clock = self.links.clock
        idle_deadline = clock.now() + idle_s
        step_deadline = None
        need, seen = set(), None  # _expected(t, h) at Peers.version `seen` (and the start barrier's state)
        while True:
            if seen != (self.peers.version, self.ready_written):
                need, seen = self._expected(t, h), (self.peers.version, self.ready_written)
            slot = self.acts.get(pos)
            if need and slot.keys() >= need:
                break
            if slot and step_deadline is None:
                step_deadline = clock.now() + step_s
            # a deadline this process slept through (SIGSTOP) starts its window again: the actions may be on the way
            if step_deadline is None:
                idle_deadline = self.receiver.pump_watched(idle_deadline, idle_s)
                if idle_deadline is None:
                    if first:
                        raise ProcessFailure(f"env server: no agent started within {idle_s} s (not ready: "
                                             f"{self._not_ready()})", EXIT_STARTUP)
                    raise ProcessFailure(f"env server: no action at all for iteration {t} step {h} within "
                                         f"{idle_s} s", EXIT_ENV)
            else:
                step_deadline = self.receiver.pump_watched(step_deadline, step_s)
                if step_deadline is None:
                    break
        if first and not self.ready_written and len(self.acts.get(pos)) < self.n:
            raise ProcessFailure(f"env server: agents {self._not_ready()} not ready within {idle_s} s", EXIT_STARTUP)
        slot = self.acts.take(pos)
        if h < 0:
            self.part = set(slot)  # the participants of iteration t: an agent that missed s_0 sits t out
        else:
            for i in [i for i in slot if i not in self.part]:
                del slot[i]  # not taking part in t (it missed s_0): its actions are replaced for the whole of t
        missing = [i for i in range(self.n) if i not in slot]
        if missing:
            self.counters.add("missing_actions", len(missing))
            if self.missing_action is None:
                raise ProcessFailure(f"env server: no action from agents {missing} for iteration {t} step {h} "
                                     f"within the deadline", EXIT_ENV)
            if tuple(missing) != self._last_missing:
                self.log.warning("iteration %d step %d: no action from agents %s (dead or late); using action %d",
                                 t, h, missing, self.missing_action)
            for i in missing:
                slot[i] = None if h < 0 else np.full(self.cfg.params.episodes, self.missing_action)
        self._last_missing = tuple(missing)
        return slot

    def _reply(self, t: int, h: int, states: np.ndarray, rewards: np.ndarray | None) -> None:
        sent = 0
        for i, send in enumerate(self.send_obs):
            data = P.encode_obs(self.rid, i, t, h, states[:, i], None if rewards is None else rewards[:, i],
                                self.spec.n_local_states)
            send(data)
            sent += len(data)
        self.counters.add("messages_sent", self.n)
        self.counters.add("bytes_sent", sent)

    def _iteration(self, t: int) -> dict:
        start, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
        self._collect(t, -1)
        self._started(t)
        if t in self.crash_at:
            self.die(f"the env server at the start of iteration {t} (its checkpoint before {t} is on disk)")
        states = self.core.begin(t)
        begin_epoch = time.time()
        self._reply(t, -1, states, None)
        first_step_epoch = None
        for h in range(self.cfg.params.horizon):
            slot = self._collect(t, h)
            actions = np.stack([np.asarray(slot[i], dtype=np.int64) for i in range(self.n)], axis=1)
            nxt, rew = self.core.step(actions)
            if first_step_epoch is None:
                first_step_epoch = time.time()
            self._reply(t, h, nxt, rew)
        ret = self.core.finish()
        self.receiver.count_inbound_dropped()
        d = self.counters.delta()
        return {
            "t": t, "j_mean": ret.j_mean.tolist(), "j_se": ret.j_se.tolist(), "samples": int(ret.env_steps),
            "env_wall_time": time.perf_counter() - start,
            "cpu_s": time.process_time() - cpu0,  # this process, all threads (Zenoh's included)
            "main_thread_cpu_s": time.thread_time() - main0,
            "begin_epoch": begin_epoch, "first_step_epoch": first_step_epoch,
            "messages_sent": d.get("messages_sent", 0), "bytes_sent": d.get("bytes_sent", 0),
            "received": d.get("received", 0), "rejected": rejected_view(d),
            "rejected_total": sum(rejected_view(d).values()), "stale": d.get("stale", 0),
            "duplicate": d.get("duplicate", 0), "overflow": d.get("overflow", 0),
            "missing_actions": d.get("missing_actions", 0), "inbound_dropped": d.get("inbound_dropped", 0),
        }

    # ------------------------------------------------------------------ checkpoint and restart
    def _write_line(self, rec: dict) -> None:
        self.metrics.write(rec)
        self.progress.iteration(rec["t"], rec["j_mean"])  # one INFO line every few seconds (env_server.progress)

    def _started(self, t: int) -> None:
        """Every agent's s_0 request of t is here (each agent's checkpoint of t - 1 is on disk): checkpoint the RNG
        before t, then the line of t - 1 (docs/PROTOCOL.md, "Crash and restart")."""
        write_env_checkpoint(self.files.env_checkpoint, self.rid, t, self.core.rng, self.pending, self.restarts)
        if self.pending is not None:
            self._write_line(self.pending)
            self.pending = None

    def _restore(self) -> None:
        """A checkpoint there: this process is a restart. Restore the RNG before the checkpoint's iteration (which
        every agent redoes), re-add its pending line if the kill lost it, count the restart."""
        try:
            ck = load_env_checkpoint(self.files.env_checkpoint, self.rid)
        except (ValueError, OSError) as e:
            raise ProcessFailure(f"env server: cannot use its checkpoint: {e}", EXIT_CONFIG) from None
        if ck is None:  # the first process: a restart always finds a checkpoint
            write_env_checkpoint(self.files.env_checkpoint, self.rid, 1, self.core.rng, None, 0)
            return
        self.first_t, self.restarts = int(ck["next_t"]), int(ck["restarts"]) + 1
        self.crash_at = frozenset(t for t in self.crash_at if t > self.first_t)  # the one at first_t has happened
        set_rng_state(self.core.rng, ck["rng"])
        have = [int(r["t"]) for r in read_jsonl(self.files.env_metrics)]
        line = ck["line"]
        if line is not None and int(line["t"]) not in have:
            self._write_line(line)
            have.append(int(line["t"]))
        if have != list(range(1, self.first_t)):
            raise ProcessFailure(f"env server: {self.files.env_metrics.name} holds iterations {have[:3]}.."
                                 f"{have[-3:]}, not 1..{self.first_t - 1} of its checkpoint", EXIT_CONFIG)
        write_env_checkpoint(self.files.env_checkpoint, self.rid, self.first_t, self.core.rng, line, self.restarts)
        self.log.warning("restart %d: restored the checkpoint before iteration %d; every agent redoes it",
                         self.restarts, self.first_t)

    def _restart_barrier(self) -> None:
        """A restarted env server waits for every agent (each rolls back when it sees the new token)."""
        self.ready_written = True  # ready.json is there from the first process
        def back() -> bool:  # ready and alive: the alive token decides whom _collect waits for
            return all(self.peers.ready(i) and self.peers.alive(i) for i in range(self.n))

        if not self.receiver.wait_until(back, self.links.clock.now() + self.dl.startup_timeout_s):
            self.log.warning("agents %s not ready within %.1f s after the restart; going on without them",
                             self._not_ready(), self.dl.startup_timeout_s)

    def run(self) -> None:
        self.metrics = metrics = JsonlWriter(self.files.env_metrics)
        try:
            iterations = self.cfg.params.iterations
            self.progress = ProgressLog(self.log, iterations, self.cfg.params.horizon, self.links.clock.now)
            self._restore()
            restarted = self.restarts > 0
            tokens = [self.links.declare_token(P.live_key(self.rid, "alive", None, self.first_t if restarted else 1,
                                                          self.restarts))]
            self.log.info("listening on %s for %d agents (Zenoh transport: %s)", self.net.env_server, self.n,
                          "low-latency" if self.net.lowlatency else "usual")
            if restarted and self.files.ready.exists():
                self._restart_barrier()
            for t in range(self.first_t, iterations + 1):
                self.pending = self._iteration(t)
            tokens.append(self.links.declare_token(P.live_key(self.rid, "done")))
            # Close only once every agent has its last reply (PROTOCOL.md, "End of run").
            if not self.receiver.wait_until(
                    lambda: all(self.peers.done(i) or not self.peers.alive(i) for i in range(self.n)),
                    self.links.clock.now() + self.dl.startup_timeout_s):
                self.log.warning("agents not done within %.1f s; closing anyway", self.dl.startup_timeout_s)
            if self.pending is not None:  # every agent has its last reply: no restart redoes the last iteration
                write_env_checkpoint(self.files.env_checkpoint, self.rid, iterations + 1, self.core.rng, self.pending,
                                     self.restarts)
                self._write_line(self.pending)
                self.pending = None
            self.receiver.drain()
            totals = self.counters.total()
            atomic_write_json(self.files.env_summary, {
                "counters": totals, "rejected": rejected_view(totals),
                "wall_time_s": self.links.clock.now() - self.t0})
            self.log.info("done: %d iterations; rejected %s", self.cfg.params.iterations,
                          rejected_view(totals) or "none")
        finally:
            metrics.close()


def add_env_server_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run-config", type=Path, required=True, help="run_config.json written by `momarl launch`")
    p.add_argument("--run-dir", type=Path, help="where to write outputs (default: the run config's folder)")


def run_env_server(run_config: Path, run_dir: Path | None = None) -> int:
    def body(run_file: RunFile, log) -> None:
        files = RunDir(run_dir or Path(run_config).parent)
        net = run_file.net
        cfg = run_file.cfg  # its graph was built once already, when the run config was read
        limit = transport_limit(cfg.params, run_file.spec, build_graph_from_config(cfg.env), net.max_message_bytes)
        conf, dict_file = env_session_config(net, files.root, limit)
        with ZenohLinks(conf, P.env_endpoint(net.run_id, run_file.cfg.env.n_agents), dict_file, net.express,
                        MonotonicClock()) as links:
            run_profiled("env_server", EnvServerHost(run_file, files.root, log, links).run)

    return run_process("env-server", "env-server", run_config, body)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="momarl env-server", description="the env server of a multi-process run")
    add_env_server_flags(p)
    args = p.parse_args(argv)
    return run_env_server(args.run_config, args.run_dir)


if __name__ == "__main__":
    sys.exit(main())
