"""Links: what a runtime process (an agent host, the env-server host) needs of the network.

    send(key, data, route=None)   put bytes on one of the keys this endpoint publishes on
    recv(deadline)                the next inbound item (a Message or a LivelinessChange), or None at the deadline
    declare_token(key)            a liveliness token; peers see it appear, and disappear when undeclared or when
                                  this endpoint closes (its process died)
    clock                         the time every deadline is measured in (injectable)

Implementations: `ZenohLinks` (one Zenoh session, the multi-process runtime), `MemoryLinks` (endpoints of one
in-process `MemoryNetwork`: unit tests, no processes, optionally on a `ManualClock` that jumps to the next due
event instead of sleeping), and `FaultyLinks`, the one wrapper that applies the fault model to any Links: the
fate of every agent-to-agent message (dropped, delayed, duplicated, partitioned) is decided there, by
`FaultModel.send_fate`, the function the in-process engine's transport also calls. tests/test_links.py is the
conformance suite every implementation passes.
"""

from __future__ import annotations

import collections
import functools
import heapq
import itertools
import os
import queue
import struct
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from .linkfaults import DelayedSender
from .sessions import open_session


# ----------------------------------------------------------------------------- what travels
class Message(NamedTuple):  # a tuple: made for every inbound message, ~2x cheaper than a frozen dataclass
    key: str
    data: bytes


_message = Message._make  # Message from a (key, data) tuple without the Python frame of Message.__new__


class LivelinessChange(NamedTuple):
    key: str
    present: bool


Inbound = Message | LivelinessChange


class Route(NamedTuple):  # made for every agent-to-agent send
    """Where an agent-to-agent message belongs in the schedule: what the fault model decides its fate by."""

    src: int
    dst: int
    t: int
    phase: str
    rnd: int


@dataclass(frozen=True)
class Endpoint:
    """What one endpoint subscribes to and publishes on (Zenoh key expressions; `*` one chunk, `**` any)."""

    subscribe: tuple[str, ...]
    publish: tuple[str, ...]
    liveliness: str | None = None  # key expression of the liveliness tokens to watch (with history)


def key_matches(expr: str, key: str) -> bool:
    """Zenoh key-expression matching for the forms this project uses: chunks separated by '/', '*' = one chunk,
    '**' = zero or more chunks."""
    return _match(expr.split("/"), key.split("/"))


def _match(pat: list[str], parts: list[str]) -> bool:
    if not pat:
        return not parts
    if pat[0] == "**":
        return any(_match(pat[1:], parts[k:]) for k in range(len(parts) + 1))
    if not parts:
        return False
    return (pat[0] == "*" or pat[0] == parts[0]) and _match(pat[1:], parts[1:])


# ----------------------------------------------------------------------------- time
class Clock(ABC):
    @abstractmethod
    def now(self) -> float:
        """Seconds, monotonic."""

    @abstractmethod
    def call_at(self, due: float, fn: Callable, *args) -> None:
        """Run fn(*args) at `due`: on a timer thread (a real clock), or when the time is advanced (a manual one)."""

    def close(self, flush_timeout_s: float = 5.0) -> None:  # noqa: B027 - optional: only a timer thread needs it
        """Run what is due within flush_timeout_s, drop the rest."""


class MonotonicClock(Clock):
    def __init__(self):
        self._timer: DelayedSender | None = None
        self._lock = threading.Lock()

    now = staticmethod(time.monotonic)  # called for every message: no Python frame around it

    def call_at(self, due: float, fn: Callable, *args) -> None:
        with self._lock:
            if self._timer is None:
                self._timer = DelayedSender()
        self._timer.schedule(due, fn, *args)

    @property
    def timer(self) -> DelayedSender | None:
        return self._timer

    def close(self, flush_timeout_s: float = 5.0) -> None:
        if self._timer is not None:
            self._timer.close(flush_timeout_s)


class ManualClock(Clock):
    """Virtual time for single-threaded tests: nothing sleeps; `advance_to` runs the callbacks due on the way."""

    def __init__(self, start: float = 0.0):
        self.t = start
        self._heap: list = []
        self._seq = itertools.count()

    def now(self) -> float:
        return self.t

    def call_at(self, due: float, fn: Callable, *args) -> None:
        heapq.heappush(self._heap, (due, next(self._seq), fn, args))

    def next_due(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def advance_to(self, t: float) -> None:
        while self._heap and self._heap[0][0] <= t:
            due, _, fn, args = heapq.heappop(self._heap)
            self.t = max(self.t, due)
            fn(*args)
        self.t = max(self.t, t)


class VirtualClock(Clock):
    """Virtual time for several threads: a deterministic simulation of a whole run (the FoundationDB way).

    The threads started by `run` take turns: one runs at a time, until it waits in a recv (MemoryLinks) or in
    `sleep_until`; then the next one that can go on (an item in its queue, its deadline reached) runs, the
    lowest-numbered first, or one drawn from `seed` (another interleaving, as reproducible). Time moves only when
    none can go on: to the earliest deadline or `call_at` due (the callbacks due then run first, so a delayed copy
    due at a deadline is there before the deadline is). Nothing sleeps, and the run is a function of its inputs
    and `seed` only. Threads outside `run` may do real work the runner waits for (a writer thread), but must not
    wait on the clock; a recv in a thread outside `run` while none runs jumps like a ManualClock."""

    def __init__(self, start: float = 0.0, seed: int | None = None):
        import random

        self.t = start
        self._heap: list = []
        self._seq = itertools.count()
        self._cv = threading.Condition(threading.RLock())  # RLock: a callback run under it may call call_at
        self._rng = random.Random(seed) if seed is not None else None
        self._threads: list[_SimThread] = []
        self._running: _SimThread | None = None
        self._local = threading.local()
        self.stuck = False  # every thread waited without a deadline and nothing was due: the run cannot go on

    def now(self) -> float:
        return self.t

    def call_at(self, due: float, fn: Callable, *args) -> None:
        with self._cv:
            heapq.heappush(self._heap, (due, next(self._seq), fn, args))

    def run(self, fns: list[Callable[[], None]], timeout_s: float = 600.0) -> None:
        """Run fns, each on a thread of its own, in turns as above; returns once all have returned. Exceptions
        are fns' own to catch; timeout_s (real seconds) only bounds a hang."""
        with self._cv:
            if self._threads:
                raise RuntimeError("VirtualClock.run is already running")
            self._threads = [_SimThread(k) for k in range(len(fns))]
        ths = [threading.Thread(target=self._body, args=(st, fn), name=f"sim-{st.k}", daemon=True)
               for st, fn in zip(self._threads, fns, strict=True)]
        for th in ths:
            th.start()
        with self._cv:
            self._switch()
        limit = time.monotonic() + timeout_s
        for th in ths:
            th.join(max(0.0, limit - time.monotonic()))
        alive = [th.name for th in ths if th.is_alive()]
        with self._cv:
            self._threads, self._running = [], None
        if alive:
            raise TimeoutError(f"simulated threads {alive} still running after {timeout_s} s")

    def _body(self, st: _SimThread, fn: Callable[[], None]) -> None:
        self._local.me = st
        with self._cv:
            while self._running is not st:
                self._cv.wait()
        try:
            fn()
        finally:
            with self._cv:
                st.done = True
                self._switch()

    def _can_go_on(self, st: _SimThread) -> bool:
        return not st.done and (st.deadline is None or self.t >= st.deadline or st.ready())

    def _switch(self) -> None:
        """Under the lock: hand the turn to the next thread that can go on, moving time until one can."""
        while True:
            ready = [st for st in self._threads if self._can_go_on(st)]
            if ready:
                self._running = ready[0] if self._rng is None else self._rng.choice(ready)
                break
            waiting = [st for st in self._threads if not st.done]
            if not waiting:
                self._running = None
                break
            nxt = min(min(st.deadline for st in waiting), self._heap[0][0] if self._heap else INF)
            if nxt == INF:
                self.stuck = True
                self._running = None
                break
            self._advance_to(nxt)
        self._cv.notify_all()

    def _advance_to(self, t: float) -> None:
        while self._heap and self._heap[0][0] <= t:
            due, _, fn, args = heapq.heappop(self._heap)
            self.t = max(self.t, due)
            fn(*args)
        self.t = max(self.t, t)

    def wait(self, ready: Callable[[], bool], deadline: float) -> None:
        """Give up the turn until ready() holds or the deadline has come (then the caller runs again)."""
        with self._cv:
            st = getattr(self._local, "me", None)
            if st is None or st not in self._threads:
                if self._running is not None:
                    raise RuntimeError("a thread outside VirtualClock.run waited on it during a run")
                due = self._heap[0][0] if self._heap else INF
                self._advance_to(min(due, deadline))
                return
            st.ready, st.deadline = ready, deadline
            self._switch()
            while self._running is not st:
                if self.stuck:
                    raise RuntimeError("VirtualClock: every thread waits without a deadline and nothing is due")
                self._cv.wait()
            st.deadline = None

    def sleep_until(self, t: float) -> None:
        self.wait(_nothing, t)

    def close(self, flush_timeout_s: float = 5.0) -> None:
        """Wait (virtual time) until the callbacks due within flush_timeout_s have run; the later ones stay (the
        clock is shared)."""
        limit = self.t + flush_timeout_s
        while True:
            with self._cv:
                due = max((d for d, *_ in self._heap if d <= limit), default=None)
            if due is None:
                return
            self.sleep_until(due)


def _nothing() -> bool:
    return False


@dataclass(eq=False)
class _SimThread:
    k: int
    deadline: float | None = None  # None: running, or not started yet (both can go on)
    ready: Callable[[], bool] = _nothing
    done: bool = False


# ----------------------------------------------------------------------------- the interface
class Token(ABC):
    @abstractmethod
    def undeclare(self) -> None: ...


class Links(ABC):
    clock: Clock

    @abstractmethod
    def send(self, key: str, data: bytes, route: Route | None = None) -> None:
        """Publish on `key` (one of this endpoint's publish keys; ValueError otherwise)."""

    @abstractmethod
    def recv(self, deadline: float) -> Inbound | None:
        """The next inbound item, or None once clock.now() >= deadline."""

    def sender(self, key: str) -> Callable[[bytes], None]:
        """data -> send(key, data) without a Route (so without faults: FaultyLinks passes such a send through);
        implementations check the key here, once, instead of at every message (ValueError)."""
        return functools.partial(self.send, key)

    def link_sender(self, key: str, src: int, dst: int) -> Callable[[bytes, int, str, int], None]:
        """(data, t, phase, rnd) -> send(key, data, Route(src, dst, t, phase, rnd)): agent src's sends on its link
        to dst."""
        def send(data: bytes, t: int, phase: str, rnd: int) -> None:
            self.send(key, data, Route(src, dst, t, phase, rnd))

        return send

    @abstractmethod
    def declare_token(self, key: str) -> Token: ...

    @abstractmethod
    def close(self) -> None:
        """Leave the network: this endpoint's tokens disappear for everyone."""

    def flush(self, timeout_s: float = 5.0) -> None:  # noqa: B027 - optional: only wrappers that delay need it
        """Hand over what is still in flight (delayed copies) before closing."""

    @property
    def inbound_dropped(self) -> int:
        """Inbound items this endpoint dropped so far because its receiver fell too far behind (0 where nothing is
        ever dropped on arrival)."""
        return 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_publish(endpoint: Endpoint, key: str) -> None:
    if not any(key_matches(p, key) for p in endpoint.publish):
        raise ValueError(f"this endpoint does not publish on {key}")


class _QueueRecv:
    """recv() from a thread-safe queue, waiting on the clock (a ManualClock jumps instead of sleeping)."""

    clock: Clock
    _q: queue.SimpleQueue

    def recv(self, deadline: float) -> Inbound | None:
        clock, q = self.clock, self._q
        while True:
            if not q.empty():  # one consumer (this thread): not empty stays not empty
                return q.get_nowait()
            now = clock.now()
            if now >= deadline:
                return None
            if isinstance(clock, ManualClock):
                due = clock.next_due()
                clock.advance_to(deadline if due is None else min(due, deadline))
                continue
            if isinstance(clock, VirtualClock):
                clock.wait(functools.partial(_nonempty, q), deadline)
                continue
            try:
                return q.get(timeout=deadline - now)
            except queue.Empty:
                return None


def _nonempty(q: queue.SimpleQueue) -> bool:
    return not q.empty()


# ----------------------------------------------------------------------------- in memory
class MemoryNetwork:
    """The endpoints of one in-process network; delivery is immediate and in order (faults: FaultyLinks)."""

    def __init__(self, clock: Clock | None = None):
        self.clock = clock or MonotonicClock()
        self._lock = threading.Lock()
        self._endpoints: list[MemoryLinks] = []
        self._tokens: dict[int, tuple[MemoryLinks, str]] = {}
        self._ids = itertools.count()

    def endpoint(self, spec: Endpoint) -> MemoryLinks:
        links = MemoryLinks(self, spec)
        with self._lock:
            self._endpoints.append(links)
            history = [key for _, key in self._tokens.values()]
        for key in history:  # like a Zenoh liveliness subscriber with history=True
            links._deliver_liveliness(key, True)
        return links

    def _publish(self, sender: MemoryLinks, key: str, data: bytes) -> None:
        with self._lock:
            targets = [e for e in self._endpoints if e is not sender and e.wants(key)]
        for e in targets:
            e._q.put(Message(key, data))

    def _token(self, owner: MemoryLinks, key: str, present: bool, token_id: int) -> None:
        with self._lock:
            if present:
                self._tokens[token_id] = (owner, key)
            elif self._tokens.pop(token_id, None) is None:
                return
            targets = list(self._endpoints)
        for e in targets:
            e._deliver_liveliness(key, present)

    def _leave(self, links: MemoryLinks) -> None:
        with self._lock:
            if links in self._endpoints:
                self._endpoints.remove(links)
            mine = [tid for tid, (owner, _) in self._tokens.items() if owner is links]
        for tid in mine:
            key = self._tokens[tid][1]
            self._token(links, key, False, tid)


class _MemoryToken(Token):
    def __init__(self, net: MemoryNetwork, owner: MemoryLinks, key: str):
        self.net, self.owner, self.key, self.id = net, owner, key, next(net._ids)
        net._token(owner, key, True, self.id)

    def undeclare(self) -> None:
        self.net._token(self.owner, self.key, False, self.id)


class MemoryLinks(_QueueRecv, Links):
    def __init__(self, net: MemoryNetwork, spec: Endpoint):
        self.net, self.spec, self.clock = net, spec, net.clock
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.closed = False

    def wants(self, key: str) -> bool:
        return any(key_matches(s, key) for s in self.spec.subscribe)

    def _deliver_liveliness(self, key: str, present: bool) -> None:
        if self.spec.liveliness is not None and key_matches(self.spec.liveliness, key):
            self._q.put(LivelinessChange(key, present))

    def sender(self, key: str) -> Callable[[bytes], None]:
        _check_publish(self.spec, key)
        return functools.partial(self.send, key)

    def send(self, key: str, data: bytes, route: Route | None = None) -> None:
        _check_publish(self.spec, key)
        if not self.closed:
            self.net._publish(self, key, bytes(data))

    def declare_token(self, key: str) -> Token:
        return _MemoryToken(self.net, self, key)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.net._leave(self)


# ----------------------------------------------------------------------------- Zenoh
class _ZenohToken(Token):
    def __init__(self, token):
        self._token = token

    def undeclare(self) -> None:
        self._token.undeclare()


WAKE_CHUNK = "_links_wake_"  # the chunk in place of a wildcard in the key a ZenohLinks wakes its own receiver on
HOT_CAPACITY = 4096  # inbound messages of the first subscription held for the receiving thread
SIDE_CAPACITY = 4096  # inbound items of the other subscriptions and liveliness held for it (then the oldest go)


def wake_key(expr: str) -> str:
    """A key that `expr` matches: every wildcard chunk replaced by WAKE_CHUNK."""
    return "/".join(WAKE_CHUNK if c in ("*", "**") else c for c in expr.split("/"))


INF = float("inf")


class _Alarm:
    """Calls fire() once the armed time has passed, once per arming, on one daemon thread. Re-arming for a later time
    does not wake the thread (it wakes at the earlier time, sees the later one and sleeps on), so a receiver that
    arms a deadline per message costs this thread a wake-up per deadline period, not per message.

    Every arm() is a new arming, even for the same time: fire() may have found the receiver not (yet) blocked, and
    the receiver that then blocks for that same time must still be woken."""

    def __init__(self, fire: Callable[[], None]):
        self._fire = fire
        self._cv = threading.Condition()
        self._n = 0
        self._armed = (INF, 0)  # (due, arming number): one attribute, so one store replaces both (atomic)
        self._sleep_until = INF
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="links-alarm", daemon=True)
        self._thread.start()

    def arm(self, due: float) -> None:
        self._n += 1
        self._armed = (due, self._n)
        if due < self._sleep_until:  # the thread sleeps past it: wake it (it re-reads _armed under the lock)
            with self._cv:
                self._cv.notify()

    def disarm(self) -> None:
        self._armed = (INF, self._n)  # no notify: the thread finds out when it next wakes

    def _run(self) -> None:
        fired = None  # the arming fire() was called for: not again
        with self._cv:
            while not self._closed:
                armed = self._armed
                due, n = armed
                until = INF if n == fired else due
                self._sleep_until = until
                if self._armed is not armed:  # armed again meanwhile: arm() may have seen the old _sleep_until
                    continue
                now = time.monotonic()
                if until <= now:
                    fired = n
                    self._fire()
                    continue
                self._cv.wait(None if until == INF else until - now)
                self._sleep_until = -INF  # awake: arm() need not notify, this loop re-reads _armed

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout=5.0)


class _TimerfdAlarm:
    """_Alarm's contract on a Linux timerfd: the kernel keeps the armed time, and the thread blocks in read() until
    it passes. Re-arming (timerfd_settime) replaces the armed time without waking the thread, so it wakes only when
    a deadline passes while still armed, not once per deadline period as _Alarm's condition wait does. A setting
    replaces the previous one and clears an expiry not yet read, and a time already past expires at once: one fire
    per arming, also for the same time again.

    disarm() does nothing (a syscall saved per wait): an arming left behind fires once when its time passes, and
    fire() must then do nothing harmful. ZenohLinks' wake_receiver does nothing unless the receiver is blocked, and
    a receiver that blocks has armed its own deadline first, which replaced the old one."""

    _CLOCK_MONOTONIC, _TFD_CLOEXEC, _TFD_TIMER_ABSTIME = 1, 0o2000000, 1  # <linux/time.h>, <sys/timerfd.h>

    def __init__(self, fire: Callable[[], None]):
        import ctypes  # already loaded with numpy: no memory of its own

        if ctypes.sizeof(ctypes.c_long) != 8:
            raise OSError("the timespec layout below is a 64-bit one")
        libc = ctypes.CDLL(None, use_errno=True)
        create, settime = libc.timerfd_create, libc.timerfd_settime  # AttributeError off Linux: _Alarm
        fd = create(self._CLOCK_MONOTONIC, self._TFD_CLOEXEC)
        if fd < 0:
            raise OSError(ctypes.get_errno(), "timerfd_create failed")
        self._fd, self._fire, self._closed = fd, fire, False
        spec = ctypes.create_string_buffer(32)  # struct itimerspec: it_interval (left 0: one-shot), it_value
        self._value = functools.partial(_TIMESPEC.pack_into, spec, 16)  # (sec, nsec) -> it_value
        self._settime = functools.partial(settime, fd, self._TFD_TIMER_ABSTIME, spec, None)
        self._thread = threading.Thread(target=self._run, name="links-alarm", daemon=True)
        self._thread.start()

    def arm(self, due: float) -> None:
        if 1.0 <= due < 1e9:  # monotonic seconds (1e9: ~30 years)
            sec = int(due)
            self._value(sec, int((due - sec) * 1e9))
        else:  # long past (also -inf): at once, as 1 ns (0 would disarm); never (also inf): disarmed
            self._value(0, 1 if due < 1.0 else 0)
        self._settime()

    def disarm(self) -> None:
        pass

    def _run(self) -> None:
        while True:
            try:
                os.read(self._fd, 8)  # the expiry count: at least 1
            except OSError:
                return
            if self._closed:
                return
            self._fire()

    def close(self) -> None:
        if self._closed:  # ZenohLinks.close may come twice; the fd's number may already be another file's
            return
        self._closed = True
        self.arm(-INF)
        self._thread.join(timeout=5.0)
        os.close(self._fd)


_TIMESPEC = struct.Struct("=qq")  # struct timespec of a 64-bit Linux: tv_sec, tv_nsec


def make_alarm(fire: Callable[[], None]) -> _TimerfdAlarm | _Alarm:
    """The timerfd alarm where the kernel has timerfd (Linux), else the portable _Alarm."""
    try:
        return _TimerfdAlarm(fire)
    except (AttributeError, OSError):
        return _Alarm(fire)


class ZenohLinks(Links):
    """One Zenoh session. Publishers are declared once per key (congestion control BLOCK, so a message is never
    dropped by the sender's own queue).

    The first key expression of `spec.subscribe` (the hot one: a neighbour round's messages, the env server's
    actions) is read by the receiving thread straight from Zenoh's channel, one thread hand-off per message
    (Zenoh's network thread -> the receiver). The other subscriptions and the liveliness changes arrive through
    callbacks on zenoh-python's callback threads, which queue them and, if the receiver is blocked on the channel,
    wake it with a session-local put on `wake_key(spec.subscribe[0])`; so does a deadline, from the alarm thread
    (`make_alarm`). A sample on that key is never returned. The receiver takes the queued items first, so a flood on the
    hot key cannot starve them. The channel is a ring of HOT_CAPACITY and the queue one of SIDE_CAPACITY: a
    receiver that falls that far behind loses the oldest (as on a lossy link; `side_dropped` counts the queue's)
    instead of stalling Zenoh's network thread and every other link with it, or growing without bound under a
    flood.

    One hand-off instead of a callback and a queue per message. Running the callbacks on the network thread itself
    (`Callback(indirect=False)`) is slower: the network thread, the only Zenoh worker
    (runtime.COMPACT_ZENOH_RUNTIME), then waits for the GIL whenever the main thread runs Python.

    Deadlines are real time (`clock` must be a real clock; it also runs FaultyLinks' delayed copies)."""

    def __init__(self, conf: dict, spec: Endpoint, dict_file: Path | None = None, express: bool = True,
                 clock: Clock | None = None):
        import zenoh  # heavy: imported when a session is opened, not when the module is

        if not spec.subscribe:
            raise ValueError("a ZenohLinks endpoint subscribes to at least one key expression")
        self.spec, self.clock = spec, clock or MonotonicClock()
        if isinstance(self.clock, (ManualClock, VirtualClock)):
            raise ValueError("ZenohLinks waits in real time: a virtual clock cannot drive it")
        # deque: append and popleft are atomic (callback threads append, the receiver pops); maxlen drops the oldest
        self._side: collections.deque = collections.deque(maxlen=SIDE_CAPACITY)
        self.side_dropped = 0  # items the full queue dropped (counted without a lock: a close count is enough)
        self._blocked = False  # the receiver is (about to be) blocked on the hot channel
        self._wake_key = wake_key(spec.subscribe[0])
        self._session = open_session(conf, dict_file)
        self._alarm: _Alarm | None = None
        try:
            side, session, wake = self._side, self._session, self._wake_key
            local = zenoh.Locality.SESSION_LOCAL

            def wake_receiver() -> None:
                if self._blocked:
                    session.put(wake, b"", allowed_destination=local)

            def queue_item(item) -> None:
                if len(side) >= SIDE_CAPACITY:
                    self.side_dropped += 1
                side.append(item)
                wake_receiver()

            def on_data(sample):
                queue_item(Message(str(sample.key_expr), sample.payload.to_bytes()))

            put_kind = zenoh.SampleKind.PUT

            def on_liveliness(sample):
                queue_item(LivelinessChange(str(sample.key_expr), sample.kind == put_kind))

            self._hot = session.declare_subscriber(spec.subscribe[0], zenoh.handlers.RingChannel(HOT_CAPACITY))
            for expr in spec.subscribe[1:]:
                session.declare_subscriber(expr, zenoh.handlers.Callback(on_data))
            if spec.liveliness is not None:
                session.liveliness().declare_subscriber(spec.liveliness, zenoh.handlers.Callback(on_liveliness),
                                                        history=True)
            qos = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": express}
            self._pubs = {key: session.declare_publisher(key, **qos) for key in spec.publish}
            self._alarm = make_alarm(wake_receiver)
        except BaseException:
            self._session.close()
            raise

    def recv(self, deadline: float) -> Inbound | None:
        side, hot, wake = self._side, self._hot, self._wake_key
        while True:
            if side:  # one consumer (this thread): not empty stays not empty
                return side.popleft()
            sample = hot.try_recv()
            if sample is None:
                if self.clock.now() >= deadline:
                    return None
                self._blocked = True  # before the last look at the queue: a callback that queues after it wakes us
                alarm = self._alarm
                try:
                    if side:
                        continue
                    alarm.arm(deadline)
                    sample = hot.recv()
                finally:
                    self._blocked = False
                    alarm.disarm()
            key = str(sample.key_expr)
            if key != wake:
                return _message((key, sample.payload.to_bytes()))
            if self.clock.now() >= deadline:  # a wake-up: the deadline holds even under a flood of them
                return None

    def send(self, key: str, data: bytes, route: Route | None = None) -> None:
        self.sender(key)(data)

    @property
    def inbound_dropped(self) -> int:
        return self.side_dropped  # (the hot channel's ring drops its oldest uncounted: Zenoh does not tell)

    def sender(self, key: str) -> Callable[[bytes], None]:
        pub = self._pubs.get(key)
        if pub is None:
            raise ValueError(f"this endpoint does not publish on {key}")
        return pub.put  # Zenoh's own put: no Python call between the caller and the publisher

    def declare_token(self, key: str) -> Token:
        return _ZenohToken(self._session.liveliness().declare_token(key))

    def close(self) -> None:
        self.clock.close(0.0)
        if self._alarm is not None:
            self._alarm.close()
        self._session.close()


# ----------------------------------------------------------------------------- faults
@dataclass
class FaultyLinks(Links):
    """Applies the fault model to the agent-to-agent messages (those sent with a Route) of any Links.

    `model()` is read at every send, so a live change (`momarl fault`) takes effect at once; None = no faults.
    Delayed copies are handed to the clock (`call_at`), so a delay never blocks the sender."""

    inner: Links
    model: Callable[[], object | None]  # -> agent_node.runtime.faults.FaultModel | None
    delayed: int = 0
    dropped: int = 0
    _pending: set = field(default_factory=set)

    @property
    def clock(self) -> Clock:
        return self.inner.clock

    def send(self, key: str, data: bytes, route: Route | None = None) -> None:
        fm = self.model()
        if route is None or fm is None:
            self.inner.send(key, data, route)
            return
        if not fm.apply(route.src, route.dst, route.t, route.phase, route.rnd, self.inner.send, self._later,
                        key, data, route):
            self.dropped += 1

    def _later(self, delay: float, key: str, data: bytes, route: Route) -> None:
        self.delayed += 1
        self.clock.call_at(self.clock.now() + delay, self.inner.send, key, data, route)

    def __post_init__(self) -> None:
        self.recv = self.inner.recv  # receiving is the inner one's: no wrapper call per message

    def sender(self, key: str) -> Callable[[bytes], None]:
        return self.inner.sender(key)  # no Route, no faults (as send(key, data) without one)

    def link_sender(self, key: str, src: int, dst: int) -> Callable[[bytes, int, str, int], None]:
        """As Links.link_sender; with no fault model the data goes straight to the inner sender (no Route made)."""
        plain, model, inner_send = self.inner.sender(key), self.model, self.inner.send

        def send(data: bytes, t: int, phase: str, rnd: int) -> None:
            fm = model()
            if fm is None:
                plain(data)
            elif not fm.apply(src, dst, t, phase, rnd, inner_send, self._later, key, data,
                              Route(src, dst, t, phase, rnd)):
                self.dropped += 1

        return send

    def recv(self, deadline: float) -> Inbound | None:
        return self.inner.recv(deadline)

    def declare_token(self, key: str) -> Token:
        return self.inner.declare_token(key)

    @property
    def inbound_dropped(self) -> int:
        return self.inner.inbound_dropped

    def flush(self, timeout_s: float = 5.0) -> None:
        self.clock.close(timeout_s)
        self.inner.flush(timeout_s)

    def close(self) -> None:
        self.inner.close()
