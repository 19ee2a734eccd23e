"""Fault injection in the agents' Zenoh link layer, from the same FaultModel as the in-memory transport.

The sender decides the fate of every outgoing agent-to-agent message with
`FaultModel.send_fate(src, dst, t, phase, rnd)` (a pure function of the fault seed and those values):
() = dropped or partitioned (nothing is put), otherwise one put per delivered copy (duplicates), each
after its delay. Delayed copies wait on `DelayedSender`'s thread, so a delay never blocks the agent's
main loop; copies without delay are put at once by the caller.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class DelayedSender:
    """Runs fn(*args) at a due time (time.monotonic()) on one daemon thread; order = due time."""

    def __init__(self, name: str = "delayed-sender"):
        self._heap: list = []
        self._seq = itertools.count()
        self._cv = threading.Condition()
        self._closed = False
        self.sent = 0
        self.errors = 0
        self.max_lateness_s = 0.0  # how far behind its due time a copy went out (scheduling noise)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def schedule(self, due: float, fn: Callable, *args) -> None:
        with self._cv:
            if self._closed:
                return
            heapq.heappush(self._heap, (due, next(self._seq), fn, args))
            self._cv.notify()

    def pending(self) -> int:
        with self._cv:
            return len(self._heap)

    def _run(self) -> None:
        while True:
            with self._cv:
                while True:
                    if self._closed and not self._heap:
                        return
                    if self._heap:
                        wait = self._heap[0][0] - time.monotonic()
                        if wait <= 0:
                            due, _, fn, args = heapq.heappop(self._heap)
                            break
                        self._cv.wait(wait)
                    else:
                        self._cv.wait()
            self.max_lateness_s = max(self.max_lateness_s, time.monotonic() - due)
            try:
                fn(*args)
                self.sent += 1
            except Exception:  # noqa: BLE001 - e.g. the session closed under us: the copy is lost, like on a link
                self.errors += 1
                if self.errors <= 3:
                    log.warning("a delayed send failed", exc_info=True)

    def close(self, flush_timeout_s: float = 5.0) -> None:
        """Send what is still due within flush_timeout_s, drop the rest, stop the thread."""
        limit = time.monotonic() + flush_timeout_s
        with self._cv:
            self._heap = [x for x in self._heap if x[0] <= limit]
            heapq.heapify(self._heap)
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout=flush_timeout_s + 1.0)
