"""Crash and restart of an agent process: checkpoint files and a background writer for durable outputs.

`<run_dir>/agents/ckpt_<i>.msgpack` (agent_node.runtime.wire: msgpack, numpy arrays as raw bytes) holds, after
every iteration c, `DistributedAgent.checkpoint()` (theta, critic weights, lambda, counters, RNG state)
plus what the process needs to continue its output files: the report line and the fault-history line of
iteration c. Written as temp file + fsync + rename, so a SIGKILL at any moment leaves either the previous
or the new checkpoint, never a torn one. Iteration 0 (the initial state) is checkpointed before the agent
declares itself ready, so a restarted process always finds one.

`Persister` does the file work (checkpoint, fsynced report lines) on a thread of its own, in order, so
the agent's main loop never waits for a disk; a SIGKILL loses at most the queue, and since each
checkpoint precedes its report line, a restart can always repair the report file from the checkpoint.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path

from .runtime import wire
from .runtime.rundir import JsonlWriter, atomic_write

CHECKPOINT_FORMAT = 1


def encode_checkpoint(run_id: str, agent_id: int, t: int, state: dict, report: dict | None,
                      fault_line: dict | None, override_version: int, extra: dict | None = None) -> bytes:
    """extra: further keys (the agent host's "prev" checkpoint and "env_restart", agent_node.agent_host)."""
    return wire.pack({"format": CHECKPOINT_FORMAT, "run_id": run_id, "agent": agent_id, "t": t, "state": state,
                      "report": report, "fault_line": fault_line, "override_version": override_version,
                      **(extra or {})})


def load_checkpoint(path: Path, run_id: str, agent_id: int) -> dict | None:
    """The checkpoint at path, or None if there is none. Raises ValueError if it belongs to another run/agent."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    ck = wire.unpack(data)
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a checkpoint of format {CHECKPOINT_FORMAT}")
    if ck["run_id"] != run_id or ck["agent"] != agent_id:
        raise ValueError(f"{path} belongs to run {ck['run_id']} agent {ck['agent']}, not run {run_id} agent "
                         f"{agent_id}")
    return ck


class Persister:
    """Ordered file work on one thread: checkpoints (atomic) and JSON lines (whole, fsynced)."""

    _STOP = object()

    def __init__(self):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.error: BaseException | None = None
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="persister", daemon=True)
        self._thread.start()

    def checkpoint(self, path: Path, data: bytes) -> None:
        self._q.put((atomic_write, (path, data)))

    def line(self, writer: JsonlWriter, rec: dict) -> None:
        self._q.put((writer.write, (rec,)))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is self._STOP:
                return
            fn, args = item
            try:
                fn(*args)
            except BaseException as e:  # noqa: BLE001 - surfaced by check()/close() in the main thread
                self.error = self.error or e

    def check(self) -> None:
        if self.error is not None:
            raise RuntimeError(f"writing the agent's files failed: {self.error!r}")

    def close(self, timeout_s: float = 60.0) -> None:
        """Finish everything queued, then stop (idempotent). A writer stuck longer than timeout_s (a hung disk) is
        left behind (a daemon thread): RuntimeError, so the process still ends with its error."""
        if self._thread.is_alive() and not self._stopping:
            self._stopping = True
            self._q.put(self._STOP)
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self.error = self.error or TimeoutError(f"the writer thread did not finish within {timeout_s} s")
        self.check()
