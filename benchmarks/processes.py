"""Process helpers of the tests and benchmarks that start processes: a launched run, a tool run as its own process.

`LaunchedRun` starts `momarl launch` as a child process group and always ends it (and every process it started, by
pid) on exit; `run_tool` runs a tool script (tests/zenoh_tools.py, benchmarks/zenoh_floor.py) as its own process and
returns the JSON line it printed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def pid_alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def wait_for(pred, timeout: float, what: str, poll: float = 0.02, check=None):
    """Poll pred() until true (returns its value); raise TimeoutError after `timeout` s.
    check(): called every poll, may raise (e.g. when a process died)."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if check is not None:
            check()
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


class LaunchedRun:
    """`momarl launch ARGS` in its own process group; ended (with every pid it started) on exit."""

    def __init__(self, args: list[str], run_dir: Path, log_path: Path | None = None, cwd: Path | None = None,
                 launcher_default: bool = False):
        """cwd: where to run it (a git worktree's root: its packages are then the ones imported); launcher_default:
        the launcher's own round schedule (else lockstep unless args name one)."""
        # Tests compare launched runs with `momarl train` bit for bit, which the lockstep round schedule
        # guarantees also under faults; a test of the adaptive schedule says so with --round-schedule adaptive.
        self.args = (list(args) if "--round-schedule" in args or "--resume" in args or launcher_default
                     else [*args, "--round-schedule", "lockstep"])
        self.run_dir = Path(run_dir)
        self.log_path = Path(log_path) if log_path else self.run_dir.parent / (self.run_dir.name + ".launcher.log")
        self.proc: subprocess.Popen | None = None
        self._log = None
        self.cwd = cwd

    def __enter__(self) -> LaunchedRun:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "momarl.launch.cli", "launch", *self.args],
                                     stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, cwd=self.cwd)
        return self

    def _check_running(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(f"momarl launch exited with {self.proc.returncode}:\n{self.output()}")

    def wait_ready(self, timeout: float = 60.0) -> dict:
        path = self.run_dir / "ready.json"
        wait_for(path.exists, timeout, "ready.json", check=self._check_running)
        return json.loads(path.read_text())

    def wait_iterations(self, k: int, timeout: float = 60.0) -> None:
        path = self.run_dir / "env_metrics.jsonl"

        def enough():
            return path.exists() and path.read_bytes().count(b"\n") >= k

        wait_for(enough, timeout, f"{k} iterations", check=self._check_running)

    def wait(self, timeout: float = 120.0) -> int:
        return self.proc.wait(timeout=timeout)

    def output(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def pids(self) -> dict[str, int]:
        try:
            return json.loads((self.run_dir / "pids.json").read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=8)
            except subprocess.TimeoutExpired:
                pass
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=5)
        for pid in self.pids().values():  # whatever the launcher started, should it have failed to end it
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        if self._log is not None:
            self._log.close()


def run_tool(tool: Path, args: list[str], timeout: float) -> dict:
    """`python TOOL ARGS` in its own process group; its JSON line. Killed on timeout."""
    proc = subprocess.Popen([sys.executable, str(tool), *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    if proc.returncode != 0:
        raise RuntimeError(f"{Path(tool).name} {args[0]} exited with {proc.returncode}: {err[-2000:]}")
    return json.loads(out.strip().splitlines()[-1])
