"""The child processes of a multi-process run: start, watch and end them (each in its own process group)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from momarl.agent_node.runtime.process_frame import PARENT_ENV
from momarl.agent_node.runtime.rundir import atomic_write_json

TERM_GRACE_S = 3.0


class LaunchError(RuntimeError):
    """A process of the run failed (or the run did not get ready); the message names it."""


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def describe_exit(self, rc: int) -> str:
        if rc < 0:
            try:
                sig = signal.Signals(-rc).name
            except ValueError:
                sig = str(-rc)
            how = f"was killed by {sig}"
        else:
            how = f"exited with status {rc}"
        tail = last_lines(self.log_path, 3)
        return f"{self.name} (pid {self.pid}) {how}; log {self.log_path}" + (f":\n{tail}" if tail else "")


def last_lines(path: Path, n: int) -> str:
    try:
        lines = Path(path).read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + ln for ln in lines[-n:])


class ProcessGroup:
    """The run's child processes; each in its own process group, all ended together."""

    def __init__(self, children: list[Child], pids_file: Path):
        """pids_file: where write_pids() writes {name: pid} (RunDir.pids)."""
        self.children = children
        self.pids_file = pids_file
        self._logs = []

    def start(self, append: bool = False) -> None:
        """append: keep the logs of an earlier attempt (a resumed run)."""
        for c in self.children:
            self.start_child(c, append)

    def start_child(self, c: Child, append: bool = False) -> None:
        """Start (or, append=True, restart with the same command, appending to its log) one child."""
        env = dict(os.environ)
        env[PARENT_ENV] = str(os.getpid())
        env["PYTHONUNBUFFERED"] = "1"
        # At most two glibc malloc arenas instead of one per thread that allocates (the Zenoh runtime's, the timer):
        # less resident memory per agent process (docs/BENCHMARKS.md, "Memory per process"), unless the caller
        # chose otherwise.
        env.setdefault("MALLOC_ARENA_MAX", "2")
        c.log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(c.log_path, "ab" if append else "wb")
        self._logs.append(log)
        c.proc = subprocess.Popen(c.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True, env=env)

    def write_pids(self) -> None:
        if self.children:
            atomic_write_json(self.pids_file, {c.name: c.pid for c in self.children})

    def failed(self) -> tuple[Child, int] | None:
        for c in self.children:
            rc = c.proc.poll() if c.proc is not None else None
            if rc not in (None, 0):
                return c, rc
        return None

    def all_done(self) -> bool:
        return all(c.proc is not None and c.proc.poll() == 0 for c in self.children)

    def kill_all(self) -> None:
        live = [c for c in self.children if c.proc is not None]
        for c in live:
            killpg(c.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + TERM_GRACE_S
        for c in live:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for c in live:
            killpg(c.proc.pid, signal.SIGKILL)  # also whatever is left of a group whose leader exited
            try:
                c.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        for log in self._logs:
            log.close()
        self._logs = []


def killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass
