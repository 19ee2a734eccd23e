"""What the agent and env-server processes share: inbox, counters, watchdog, signals, files."""

from __future__ import annotations

import heapq
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .config import UserError
from .runconfig import read_run_config

PARENT_ENV = "MOMARL_PARENT_PID"

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CONFIG = 2
EXIT_ENV = 3  # env server gone or its reply missed the deadline (agent); an agent's action missing (env)
EXIT_STARTUP = 4  # peers not up before startup_timeout_s
EXIT_ORPHAN = 70  # the launcher died


class ProcessFailure(RuntimeError):
    """A defined failure of a runtime process: logged as one line, exit status `code`."""

    def __init__(self, msg: str, code: int):
        super().__init__(msg)
        self.code = code


# One Zenoh worker thread, shared by its tx/rx/accept/net runtimes, instead of two per runtime: a run's N + 1
# processes often share a few cores, and fewer threads cut CPU and context switches.
COMPACT_ZENOH_RUNTIME = ("(app: (worker_threads: 1), tx: (handover: app), rx: (handover: app), "
                         "acc: (handover: app), net: (handover: app))")


def configure_zenoh_runtime() -> None:
    """Before the first session opens: use COMPACT_ZENOH_RUNTIME unless ZENOH_RUNTIME is set already."""
    os.environ.setdefault("ZENOH_RUNTIME", COMPACT_ZENOH_RUNTIME)


def setup_logging(name: str) -> logging.Logger:
    logging.basicConfig(stream=sys.stderr, level=logging.INFO,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    return logging.getLogger(name)


def install_signal_handlers() -> None:
    """SIGTERM/SIGINT -> SystemExit in the main thread, so `finally` closes the Zenoh session."""

    def _exit(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _exit)
    signal.signal(signal.SIGINT, _exit)


def start_parent_watchdog(period: float = 0.5) -> None:
    """If started by `momarl launch` (MOMARL_PARENT_PID set), exit when the launcher is gone."""
    raw = os.environ.get(PARENT_ENV)
    if not raw:
        return
    parent = int(raw)

    def _watch():
        while True:
            time.sleep(period)
            if os.getppid() != parent:
                os._exit(EXIT_ORPHAN)

    threading.Thread(target=_watch, name="parent-watchdog", daemon=True).start()


class RoundBuffer:
    """Messages that arrived for positions (rounds, steps) not yet taken, by position and then sender.

    `offer` refuses, and names why, a message at or before the last taken position ("stale"), a second one from
    the same sender ("duplicate") and one from a sender that already has `capacity` messages buffered ("overflow":
    a flooding peer must not exhaust memory, and since the limit is per sender, it cannot crowd out the others'
    messages either); `take(pos)` hands over the messages of pos and discards everything up to it. `newest` is
    the latest position offered, refused or not: where the sender is, even when it is refused."""

    def __init__(self, capacity: int, passed: tuple):
        self.capacity = capacity  # per sender
        self.passed = passed  # messages at or before this position are stale
        self.slots: dict[tuple, dict[int, object]] = {}
        self.size = 0
        self.held: Counter = Counter()  # sender -> messages buffered
        self._order: list[tuple] = []  # a heap of the positions in slots: discarding costs log(n) each, no scan
        self.newest: tuple | None = None

    def offer(self, pos: tuple, src: int, value) -> str | None:
        if self.newest is None or pos > self.newest:
            self.newest = pos
        if pos <= self.passed:
            return "stale"
        slot = self.slots.get(pos)
        if slot is not None and src in slot:
            return "duplicate"
        if self.held[src] >= self.capacity:
            return "overflow"
        if slot is None:
            slot = self.slots[pos] = {}
            heapq.heappush(self._order, pos)
        slot[src] = value
        self.held[src] += 1
        self.size += 1
        return None

    def get(self, pos: tuple) -> dict[int, object]:
        return self.slots.get(pos, {})

    def take(self, pos: tuple) -> dict[int, object]:
        slot = self.slots.get(pos, {})
        self.skip_to(pos)
        return slot

    def skip_to(self, passed: tuple) -> None:
        """Mark every position up to `passed` as passed (never moving back) and drop what was buffered for them."""
        self.passed = max(self.passed, passed)
        order, held = self._order, self.held
        while order and order[0] <= passed:
            for src in self.slots.pop(heapq.heappop(order)):
                held[src] -= 1
                self.size -= 1


# Why a neighbour's message was missing when its round closed (agent_host.RoundScheduler._why_missing): an injected
# drop or partition, late (not there by the deadline: delayed, a stopped or hung sender, a broken link), or its
# sender gone (its liveliness token, or it takes part only from a later iteration)
MISSING_REASONS = ("drop", "late", "gone")

class Counters:
    """Monotone counters; `delta()` gives what changed since the last call."""

    def __init__(self):
        self.c: Counter = Counter()
        self._last: Counter = Counter()

    def add(self, key: str, n: int = 1) -> None:
        self.c[key] += n

    def catch_up(self, key: str, total: int) -> bool:
        """Raise `key` to `total`, a running count kept elsewhere (the state machine, the links); True when it
        leaves zero (the moment to warn once)."""
        was = self.c[key]
        if total <= was:
            return False
        self.c[key] = total
        return was == 0

    def delta(self) -> dict[str, int]:
        d = {k: v - self._last.get(k, 0) for k, v in self.c.items() if v - self._last.get(k, 0)}
        self._last = Counter(self.c)
        return d

    def total(self) -> dict[str, int]:
        return dict(self.c)


def rejected_view(counts: dict[str, int]) -> dict[str, int]:
    return {k.removeprefix("rejected."): v for k, v in counts.items() if k.startswith("rejected.")}


def scheduled_crash(log, what: str) -> None:
    """A scheduled crash (faults.crashes): this process kills itself with SIGKILL at its crash point, so the point
    is where the schedule says whatever the launcher's polling sees (a run faster than its poll would otherwise be
    killed later, or after it finished). The launcher recognises the signal and starts the process again."""
    log.warning("scheduled crash: %s; SIGKILL", what)
    for h in logging.getLogger().handlers + log.handlers:
        h.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def run_process(log_name: str, label: str, run_config: Path, body) -> int:
    """The frame every runtime process shares: logging, signal handlers, parent watchdog, Zenoh runtime and the
    run config; body(run_file, log) does the work. A ProcessFailure becomes one error line and its exit status,
    anything else a logged traceback and EXIT_ERROR."""
    log = setup_logging(log_name)
    install_signal_handlers()
    start_parent_watchdog()
    configure_zenoh_runtime()
    try:
        try:
            run_file = read_run_config(run_config)
        except UserError as e:
            raise ProcessFailure(str(e), EXIT_CONFIG) from None
        body(run_file, log)
        return EXIT_OK
    except ProcessFailure as e:
        log.error("%s", e)
        print(f"momarl {label}: error: {e}", file=sys.stderr)
        return e.code
    except Exception:
        log.exception("%s failed", label)
        return EXIT_ERROR


def run_profiled(name: str, fn: Callable[[], None]) -> None:
    """fn(); with MOMARL_PROFILE_DIR set (a development aid), under cProfile (CPU time of this thread), the stats
    written to that folder as <name>.prof."""
    prof_dir = os.environ.get("MOMARL_PROFILE_DIR")
    if not prof_dir:
        fn()
        return
    import cProfile

    os.makedirs(prof_dir, exist_ok=True)  # every process of a run writes there: the first one makes it
    pr = cProfile.Profile(time.thread_time)
    try:
        pr.runcall(fn)
    finally:
        pr.dump_stats(f"{prof_dir}/{name}.prof")


def percentile_sorted(s: np.ndarray, q: float) -> float:
    """np.percentile(s, q) of a sorted float array (method "linear", numpy's interpolation to the bit), without
    np.percentile itself: that imports numpy.ma into every runtime process (docs/BENCHMARKS.md, "Memory per
    process")."""
    v = (len(s) - 1) * (q / 100)
    lo = int(v)
    a, b = s[lo], s[min(lo + 1, len(s) - 1)]
    g = v - lo
    return float(b - (b - a) * (1 - g) if g >= 0.5 else a + (b - a) * g)


def percentiles(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {}
    a = np.asarray(xs, dtype=float)
    s = np.sort(a)
    return {"mean": float(a.mean()), "p50": percentile_sorted(s, 50), "p90": percentile_sorted(s, 90),
            "max": float(s[-1]), "n": len(xs)}
