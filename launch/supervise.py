"""Supervision of a `momarl launch` run: restart policy, the crash schedule and the fault history.

- Restart policy (`--restarts K`, alias `--restart-agents`): a process that dies (any non-zero exit, a signal) is
  started again with the same command, up to K times per process, instead of failing the run. A restarted agent
  rejoins (sits out, takes part again); a restarted env server restores its checkpoint and every agent redoes the
  iteration it was in, so the run ends with the theta of an uninterrupted one (docs/PROTOCOL.md, "Crash and
  restart").
- Crash schedule (`faults.crashes` of the run config): agent i kills itself with SIGKILL early in iteration
  at_iteration, once the env server has started it (the agent's line of at_iteration - 1 is on disk), and is
  started again with the same command restart_after_s later (never, if that is null: the run completes
  without it, and its last checkpoint's theta goes into policy.npz). A crash with process = "env_server": the
  env server kills itself at the start of iteration at_iteration (its checkpoint before it on disk) and is
  started again restart_after_s later, as the restart policy does (not counted against --restarts). The
  process dies at its crash point itself, so where a crash falls never depends on when this loop looks.
- Fault history: `<run_dir>/faults.jsonl` merges the agents' `agents/faults_<i>.jsonl` (per iteration and
  per directed link, what each sender's fault model injected) into the in-process engine's format
  `{"t": t, "dropped": [[src, dst, n], ...], "late": ..., "duplicated": ..., "partitioned": ...}`, plus
  events: `{"t", "event": "fault_override", "version", "faults", "agents"}` (agents that applied a
  `momarl fault` change before iteration t), `{"t", "event": "crash", "agent", "scheduled", ...}` and
  `{"t", "event": "restart", "agent", "attempt", ...}` (t = the iteration the run was in); for the env server
  `"process": "env_server"` instead of `"agent"`.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np

from momarl.agent_node.checkpoint import load_checkpoint
from momarl.agent_node.runtime.faults import TALLY_KEYS
from momarl.agent_node.runtime.rundir import (
    JsonlWriter,
    RunDir,
    atomic_save_npy,
    atomic_write_json,
    read_jsonl,
)
from momarl.coordinator_free.agent import uniform_iterate

from .procs import LaunchError
from .record import MetricsMerger
from .rundata import AgentFaultFiles

KINDS = TALLY_KEYS  # the fault tally's keys (agent_node.runtime.faults.TALLY_KINDS)


def merge_tallies(lines: list[dict]) -> dict:
    """Per-sender tally lines of one iteration -> one line in FaultTally.to_json() form (links sorted)."""
    return {k: sorted(([int(a), int(b), int(n)] for ln in lines for a, b, n in ln.get(k, ()))) for k in KINDS}


class FaultHistory:
    """Builds <run_dir>/faults.jsonl from the agents' files (launch.rundata.AgentFaultFiles) and the supervisor's own
    events: an iteration's lines once its metrics are complete, and any line that comes later for it at the end."""

    def __init__(self, run_dir: Path, n: int, resumed_through: int = 0):
        """resumed_through: a resumed run's faults.jsonl holds the lines of iterations up to this one already."""
        files = RunDir(run_dir)
        self.path = files.faults
        self.agents = AgentFaultFiles(files, n)  # a tally line is dropped from it once written (a run can be long)
        self._written_agents: dict[tuple[int, int], set[int]] = {}  # (t, version) -> agents already in a line
        self._writer = None
        self.resumed_through = resumed_through

    def _write(self, rec: dict) -> None:
        if self._writer is None:
            self._writer = JsonlWriter(self.path)
        self._writer.write(rec)

    def event(self, rec: dict) -> None:
        self._write(rec)

    def iterations_done(self, ts) -> None:
        """Write the lines of iterations whose metrics are complete (their agents' fault lines precede them)."""
        self.agents.poll()
        for t in ts:
            if t <= self.resumed_through:
                continue
            for key in sorted(k for k in self.agents.overrides if k[0] == t):
                ev, done = self.agents.overrides[key], self._written_agents.setdefault(key, set())
                new = sorted(set(ev["agents"]) - done)
                if new:
                    self._write({**ev, "agents": new})
                    done.update(new)
            lines = [per_t.pop(t) for per_t in self.agents.tallies if t in per_t]
            if lines:
                self._write({"t": t, **merge_tallies(lines)})

    def close(self) -> None:
        self.agents.poll()
        self.iterations_done(sorted(self.agents.iterations()))  # iterations never completed: still history
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class Supervisor:
    """Called from the launcher's poll loop: restarts, scheduled crashes, failures, completion."""

    def __init__(self, run_dir: Path, cfg, group, merger: MetricsMerger, restarts: int = 0, log=print,
                 resumed_through: int = 0):
        """merger: the launcher's reader of the processes' files, which says how far each process got."""
        self.files = RunDir(run_dir)
        self.n = cfg.env.n_agents
        self.group = group
        self.log = log
        self.restart_agents = restarts
        self.env_restarts = 0
        self.by_name = {c.name: c for c in group.children}
        self.merger = merger
        self.crashes = sorted((c for c in cfg.faults.crashes if c.process == "agent"),
                              key=lambda c: (c.at_iteration, c.agent))
        self.env_crashes = sorted((c for c in cfg.faults.crashes if c.process == "env_server"),
                                  key=lambda c: c.at_iteration)
        self.env_restart_due: float | None = None  # time.monotonic() of a scheduled env-server restart
        self.restart_due: dict[int, float] = {}  # agent -> time.monotonic() of its restart
        self.restarts = [0] * self.n  # restarts after unplanned deaths (limited by restart_agents)
        self.starts = [1] * self.n
        self.gone: set[int] = set()  # agents dead for good (the run goes on without them)
        self.finished_at: float | None = None  # time.monotonic() the first process was seen finished (exit 0)
        self.history = FaultHistory(self.files.root, self.n, resumed_through)

    def _agent(self, i: int):
        return self.by_name[f"agent_{i}"]

    def _progress(self) -> None:
        self.merger.read()

    @property
    def env_t(self) -> int:
        """Iterations the env server has finished."""
        return self.merger.env_t

    @property
    def reported(self) -> list[int]:
        """The last iteration each agent reported (or sat out)."""
        return self.merger.reported

    def _event(self, t: int | None = None, **rec) -> None:
        rec = {"t": self.env_t + 1 if t is None else t, **rec, "time": time.time()}
        self.history.event(rec)
        self.log(f"fault history: {json.dumps(rec)}")

    def _scheduled(self, rc: int, agent: int | None):
        """The crash of the schedule that a death with exit status rc is, or None (an unplanned death). A process
        kills itself with SIGKILL at its crash point, once the line of the iteration before is on disk
        (agent_node.runtime.process_frame.scheduled_crash)."""
        if rc != -signal.SIGKILL:
            return None
        self._progress()  # the line before the crash point may have come after this check's first read
        pending = self.env_crashes if agent is None else [c for c in self.crashes if c.agent == agent]
        done = self.env_t if agent is None else self.reported[agent]
        crash = next((c for c in pending if c.at_iteration - 1 <= done), None)
        if crash is not None:
            (self.env_crashes if agent is None else self.crashes).remove(crash)
        return crash

    def check(self, ready: bool) -> None:
        """Raises LaunchError when the run cannot go on."""
        self._progress()
        env = self.by_name["env_server"]
        now = time.monotonic()
        if self.env_restart_due is not None:  # a scheduled env-server crash: down until its restart is due
            if now < self.env_restart_due:
                return
            self.env_restart_due = None
            self.group.start_child(env, append=True)
            self._event(event="restart", process="env_server", pid=env.pid, scheduled=True)
            self.group.write_pids()
        rc = env.proc.poll() if env.proc is not None else None
        if rc not in (None, 0) and (crash := self._scheduled(rc, None)) is not None:
            self._event(t=crash.at_iteration, event="crash", process="env_server", scheduled=True, signal="SIGKILL",
                        pid=env.pid, restart_after_s=crash.restart_after_s)
            self.env_restart_due = now + crash.restart_after_s
            return
        if rc not in (None, 0):
            if self.env_restarts >= self.restart_agents:
                raise LaunchError(env.describe_exit(rc) + (f" (after {self.env_restarts} restarts)"
                                                           if self.env_restarts else ""))
            self._event(event="crash", process="env_server", scheduled=False, exit=rc, pid=env.pid)
            self.env_restarts += 1
            self.group.start_child(env, append=True)
            self._event(event="restart", process="env_server", pid=env.pid, attempt=self.env_restarts)
            self.group.write_pids()
        # unplanned deaths
        for i in range(self.n):
            c = self._agent(i)
            if i in self.gone or i in self.restart_due or c.proc is None:
                continue
            rc = c.proc.poll()
            if rc in (None, 0):
                continue
            if (crash := self._scheduled(rc, i)) is not None:
                self._event(t=crash.at_iteration, event="crash", agent=i, scheduled=True, signal="SIGKILL", pid=c.pid,
                            restart_after_s=crash.restart_after_s)
                if crash.restart_after_s is None:
                    self.gone.add(i)
                else:
                    self.restart_due[i] = now + crash.restart_after_s
                continue
            if self.restarts[i] >= self.restart_agents:
                raise LaunchError(c.describe_exit(rc) + (f" (after {self.restarts[i]} restarts)" if self.restarts[i]
                                                         else ""))
            self._event(t=self.reported[i] + 1, event="crash", agent=i, scheduled=False, exit=rc, pid=c.pid)
            self.restarts[i] += 1
            self.restart_due[i] = now
        # restarts that are due
        for i, due in sorted(self.restart_due.items()):
            if due <= now:
                del self.restart_due[i]
                c = self._agent(i)
                self.group.start_child(c, append=True)
                self.starts[i] += 1
                self._event(event="restart", agent=i, pid=c.pid, attempt=self.starts[i] - 1)
                self.group.write_pids()

    def check_finish(self, timeout_s: float) -> None:
        """Raises LaunchError once processes are still running timeout_s after the first one finished (exit 0)."""
        if self.finished_at is None:
            if any(c.proc is not None and c.proc.poll() == 0 for c in self.group.children):
                self.finished_at = time.monotonic()
            return
        if time.monotonic() - self.finished_at <= timeout_s:
            return
        left = [c.name for c in self.group.children if c.proc is not None and c.proc.poll() is None]
        due = [f"agent_{i}" for i in sorted(self.restart_due)]
        if left or due:
            raise LaunchError(f"{', '.join(left + due)} still {'running' if left else 'to restart'} {timeout_s:g} s "
                              f"after the first process finished the run (deadlines.finish_timeout_s); stopped")

    def all_done(self) -> bool:
        if self.restart_due:
            return False
        for c in self.group.children:
            if c.name.startswith("agent_") and int(c.name.removeprefix("agent_")) in self.gone:
                continue
            if c.proc is None or c.proc.poll() != 0:
                return False
        return True

    def iterations_done(self, ts) -> None:
        self.history.iterations_done(ts)

    def close(self) -> None:
        self.history.close()

    def finish_lost_agents(self, cfg, run_id: str) -> list[int]:
        """An agent gone for good leaves its last checkpoint's theta (and an agent summary saying so)."""
        files = self.files
        lost = []
        for i in sorted(self.gone):
            if files.agent_theta(i).exists():
                continue
            ck = load_checkpoint(files.agent_checkpoint(i), run_id, i)
            if ck is None:
                continue
            state = ck["state"]
            atomic_save_npy(files.agent_theta(i), np.asarray(state["theta"]))
            if state.get("theta_at_t_hat") is not None:
                atomic_save_npy(files.agent_theta_t_hat(i), np.asarray(state["theta_at_t_hat"]))
            if not files.agent_summary(i).exists():
                p = cfg.params
                atomic_write_json(files.agent_summary(i), {
                    "agent": i, "lost": True, "last_checkpoint": int(ck["t"]),
                    "t_hat": uniform_iterate(cfg.seed, p.iterations) if p.keep_uniform_iterate else None,
                    "counters": {}, "rejected": {}, "startup_s": None,
                })
            lost.append(i)
        return lost


def write_fault_history(run_dir: Path, n: int) -> bool:
    """faults.jsonl from the agents' files of a finished run (for `momarl finalize`); False if there are none."""
    files = RunDir(run_dir)
    if not any(read_jsonl(files.agent_faults(i)) for i in range(n)):
        return False
    tmp = files.faults.with_name(files.faults.name + ".tmp")
    tmp.unlink(missing_ok=True)
    h = FaultHistory(files.root, n)
    h.path = tmp
    h.close()
    tmp.replace(files.faults)
    return True
