"""The Links conformance suite (runtime.links): every implementation passes the same tests, as PettingZoo ships
its API test. Implementations: MemoryLinks (real clock), MemoryLinks on a ManualClock and on a VirtualClock (used
from one thread, outside VirtualClock.run: it jumps like a ManualClock), FaultyLinks without faults
around MemoryLinks, ZenohLinks (two sessions on loopback ports of this machine) and FaultyLinks around it."""

from __future__ import annotations

import threading
import time

import pytest

from momarl.agent_node.runtime.faults import FaultConfig, FaultModel
from momarl.agent_node.runtime.links import (
    Endpoint,
    FaultyLinks,
    LivelinessChange,
    ManualClock,
    MemoryNetwork,
    Message,
    MonotonicClock,
    Route,
    VirtualClock,
    ZenohLinks,
    key_matches,
)
from momarl.agent_node.runtime.runconfig import LOWLATENCY_MAX_BYTES, free_ports
from momarl.agent_node.runtime.sessions import _base

# Bounds on real-time waits that are about hanging, not speed: a recv woken by a message well before its far
# deadline; a sequence of short waits that ends at all.
FAR_DEADLINE_S = 20.0
HANG_S = 20.0

A = Endpoint(subscribe=("t/b/**",), publish=("t/a/x", "t/a/y"), liveliness="t/live/**")
B = Endpoint(subscribe=("t/a/*",), publish=("t/b/x",), liveliness="t/live/**")


class MemoryPair:
    def __init__(self, clock=None, faulty=False):
        self.net = MemoryNetwork(clock)
        self.faulty = faulty

    def open(self, spec):
        links = self.net.endpoint(spec)
        return FaultyLinks(links, lambda: None) if self.faulty else links

    def close(self):
        pass


class ZenohPair:
    def __init__(self, faulty=False, lowlatency=False):
        self.ports = free_ports(2)
        self.n = 0
        self.faulty, self.lowlatency = faulty, lowlatency

    def open(self, spec):
        me, other = self.ports[self.n], self.ports[1 - self.n]
        conf = _base([f"tcp/127.0.0.1:{me}"], [f"tcp/127.0.0.1:{other}"] if self.n else [], self.lowlatency)
        self.n += 1
        links = ZenohLinks(conf, spec)
        return FaultyLinks(links, lambda: None) if self.faulty else links

    def close(self):
        pass


IMPLS = {"memory": lambda: MemoryPair(), "memory-manual-clock": lambda: MemoryPair(ManualClock()),
         "memory-virtual-clock": lambda: MemoryPair(VirtualClock()),
         "faulty(memory)": lambda: MemoryPair(faulty=True), "zenoh": ZenohPair,
         "faulty(zenoh)": lambda: ZenohPair(faulty=True), "zenoh-lowlatency": lambda: ZenohPair(lowlatency=True)}


@pytest.fixture(params=list(IMPLS))
def pair(request):
    p = IMPLS[request.param]()
    opened = []

    def open_(spec):
        links = p.open(spec)
        opened.append(links)
        return links

    yield open_
    for links in opened:
        links.close()


def _until(links, pred, timeout=10.0):
    """Receive until pred(item) holds for an item; returns the items received."""
    got = []
    deadline = links.clock.now() + timeout
    while True:
        item = links.recv(deadline)
        if item is None:
            raise AssertionError(f"timed out; got {[(type(x).__name__, x.key) for x in got]}")
        got.append(item)
        if pred(item):
            return got


def _connected(a, b):
    """Wait until b's subscription is reachable from a (Zenoh needs the session link and the declarations)."""
    tok = b.declare_token("t/live/b")
    _until(a, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/b" and x.present)
    return tok


def test_send_reaches_matching_subscribers_in_order(pair):
    a, b = pair(A), pair(B)
    _connected(a, b)
    for k in range(20):
        a.send("t/a/x" if k % 2 else "t/a/y", bytes([k]))
    got = [x for x in _until(b, lambda x: isinstance(x, Message) and x.data == bytes([19])) if isinstance(x, Message)]
    assert [x.data for x in got] == [bytes([k]) for k in range(20)]
    assert {x.key for x in got} == {"t/a/x", "t/a/y"}


def test_no_delivery_to_a_non_subscriber_nor_to_oneself(pair):
    a, b = pair(A), pair(B)
    _connected(a, b)
    b.send("t/b/x", b"to a")
    a.send("t/a/x", b"to b")
    assert [x.data for x in _until(b, lambda x: isinstance(x, Message)) if isinstance(x, Message)] == [b"to b"]
    assert [x.data for x in _until(a, lambda x: isinstance(x, Message)) if isinstance(x, Message)] == [b"to a"]
    deadline = a.clock.now() + 0.3
    while (item := a.recv(deadline)) is not None:  # a never hears its own message
        assert not isinstance(item, Message), item


def test_a_message_of_the_lowlatency_limit_crosses_a_lowlatency_link_and_the_link_stays():
    """Zenoh's low-latency transport does not fragment (a too large message closes the link), so the runtime uses
    it only for runs whose messages stay within LOWLATENCY_MAX_BYTES (runconfig.read_run_config): a message of
    that size, and one after it, must arrive."""
    p = ZenohPair(lowlatency=True)
    a, b = p.open(A), p.open(B)
    try:
        _connected(a, b)
        big = bytes(range(256)) * (LOWLATENCY_MAX_BYTES // 256)
        assert len(big) == LOWLATENCY_MAX_BYTES
        a.send("t/a/x", big)
        a.send("t/a/x", b"after")
        got = [x.data for x in _until(b, lambda x: isinstance(x, Message) and x.data == b"after")
               if isinstance(x, Message)]
        assert got == [big, b"after"]
    finally:
        a.close()
        b.close()


def test_a_message_above_the_sessions_size_limit_is_dropped_on_arrival_and_the_link_stays():
    """transport.link.rx.max_message_size (sessions._base, sizes.transport_limit), on the usual transport: a
    neighbour cannot make the receiver take in a message larger than the run's bound (Zenoh's default: 1 GiB)."""
    p, q = free_ports(2)
    limit = 100_000
    b = ZenohLinks(_base([f"tcp/127.0.0.1:{p}"], [], max_message_size=limit), B)
    a = ZenohLinks(_base([f"tcp/127.0.0.1:{q}"], [f"tcp/127.0.0.1:{p}"]), A)
    try:
        tokens = [_connected(a, b), a.declare_token("t/live/a")]
        _until(b, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/a" and x.present)
        for payload in (b"x" * (limit // 2), b"y" * (3 * limit), b"after"):
            a.send("t/a/x", payload)
        got = _until(b, lambda x: isinstance(x, Message) and x.data == b"after")
        assert [len(x.data) for x in got if isinstance(x, Message)] == [limit // 2, len(b"after")]
        assert not [x for x in got if isinstance(x, LivelinessChange)]  # the link stayed: a's token never went
        del tokens
    finally:
        a.close()
        b.close()


def test_publishing_on_a_foreign_key_is_refused(pair):
    a = pair(A)
    with pytest.raises(ValueError):
        a.send("t/b/x", b"not mine")


def test_a_sender_publishes_like_send_and_refuses_a_foreign_key_at_once(pair):
    """Links.sender(key): the per-message send of a round without faults; the key is checked when it is made."""
    a, b = pair(A), pair(B)
    with pytest.raises(ValueError):
        a.sender("t/b/x")
    _connected(a, b)
    put = a.sender("t/a/x")
    for k in range(3):
        put(bytes([k]))
    got = [x for x in _until(b, lambda x: isinstance(x, Message) and x.data == bytes([2])) if isinstance(x, Message)]
    assert [(x.key, x.data) for x in got] == [("t/a/x", bytes([k])) for k in range(3)]


def test_recv_returns_none_at_the_deadline_not_before(pair):
    a = pair(A)
    start = a.clock.now()
    assert a.recv(start + 0.2) is None
    assert a.clock.now() >= start + 0.2
    assert a.recv(a.clock.now() - 1.0) is None  # a passed deadline: at once


def test_liveliness_history_undeclare_and_close(pair):
    a = pair(A)
    tok = a.declare_token("t/live/a")
    b = pair(B)  # subscribes after the token exists: it is told (history)
    _until(b, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/a" and x.present)
    tok.undeclare()
    _until(b, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/a" and not x.present)
    a.declare_token("t/live/a2")
    _until(b, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/a2" and x.present)
    a.close()  # like a process that died: its tokens disappear
    _until(b, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/a2" and not x.present)


def test_key_expressions():
    assert key_matches("momarl/r/link/*/3/nb", "momarl/r/link/12/3/nb")
    assert not key_matches("momarl/r/link/*/3/nb", "momarl/r/link/1/2/3/nb")
    assert key_matches("momarl/r/**", "momarl/r/alive/agent/3/from/9")
    assert key_matches("momarl/r/**", "momarl/r")
    assert not key_matches("momarl/r/**", "momarl/q/alive")


# ----------------------------------------------------------------------------- the fault wrapper
def test_faulty_links_decide_exactly_what_the_fault_model_decides():
    """Every agent-to-agent message's fate is FaultModel.send_fate's: the copies that arrive, and when, are the
    delays it returns (manual clock: exact), for drops, delays, jitter and duplicates together."""
    cfg = FaultConfig.model_validate({"seed": 5, "links": {"drop": 0.3, "delay_ms": 20, "jitter_ms": 30,
                                                            "duplicate": 0.2}})
    clock = ManualClock()
    net = MemoryNetwork(clock)
    model = FaultModel(cfg, 2, [(0, 1)])
    reference = FaultModel(cfg, 2, [(0, 1)])
    a = FaultyLinks(net.endpoint(A), lambda: model)
    b = net.endpoint(B)
    expected, arrivals = [], []

    def receive_until(deadline):  # the manual clock stops at each delivery, so clock.now() is its arrival time
        while (item := b.recv(deadline)) is not None:
            arrivals.append((clock.now(), int.from_bytes(item.data, "big")))

    for k in range(200):
        route = Route(0, 1, 1 + k // 50, "alg2", k % 50)
        delays = reference.fate(route.src, route.dst, route.t, route.phase, route.rnd)
        expected += [(clock.now() + d, k) for d in delays]
        a.send("t/a/x", k.to_bytes(2, "big"), route)
        receive_until(clock.now() + 0.001)
    receive_until(clock.now() + 1.0)
    assert sorted(k for _, k in arrivals) == sorted(k for _, k in expected)
    for (t_got, k_got), (t_exp, k_exp) in zip(sorted(arrivals), sorted(expected), strict=True):
        assert k_got == k_exp and abs(t_got - t_exp) < 1e-9
    assert a.dropped == sum(1 for k in range(200) if k not in {k for _, k in expected})
    assert 30 < a.dropped < 90 and len(expected) > 200 - a.dropped  # drops and duplicates both happened


def test_faulty_links_pass_env_messages_and_follow_a_live_model_change():
    net = MemoryNetwork()
    current = {"m": FaultModel(FaultConfig.model_validate({"links": {"drop": 1.0}}), 2, [(0, 1)])}
    a = FaultyLinks(net.endpoint(A), lambda: current["m"])
    b = net.endpoint(B)
    a.send("t/a/x", b"env", None)  # no route: not an agent-to-agent message, never faulted
    a.send("t/a/x", b"lost", Route(0, 1, 1, "relay", 0))
    current["m"] = None
    a.send("t/a/x", b"kept", Route(0, 1, 1, "relay", 1))
    got = []
    deadline = time.monotonic() + 1.0
    while len(got) < 2 and (item := b.recv(deadline)) is not None:
        got.append(item.data)
    assert got == [b"env", b"kept"]


def test_a_faulty_links_sender_is_a_send_without_a_route_so_never_faulted():
    net = MemoryNetwork()
    a = FaultyLinks(net.endpoint(A), lambda: FaultModel(FaultConfig.model_validate({"links": {"drop": 1.0}}), 2,
                                                      [(0, 1)]))
    b = net.endpoint(B)
    a.sender("t/a/x")(b"through")
    a.send("t/a/x", b"lost", Route(0, 1, 1, "relay", 0))
    # in memory, delivery happens within send: what is there is there at once, nothing waits
    assert b.recv(float("-inf")).data == b"through"
    assert b.recv(float("-inf")) is None and a.dropped == 1


# ----------------------------------------------------------------------------- ZenohLinks' own receive path
C = Endpoint(subscribe=("t/a/*", "t/b/*"), publish=(), liveliness="t/live/**")  # hot: t/a/*; t/b/* by callback


def _zenoh_links(spec, me, other, first):
    return ZenohLinks(_base([f"tcp/127.0.0.1:{me}"], [] if first else [f"tcp/127.0.0.1:{other}"]), spec)


def test_zenoh_a_second_subscription_and_liveliness_wake_a_receiver_blocked_on_the_hot_channel():
    """The receiver waits on Zenoh's channel of the first subscription; what the others (and liveliness) bring
    arrives on callback threads, which must wake it long before its deadline."""
    import threading

    p, q = free_ports(2)
    c = _zenoh_links(C, p, q, True)
    senders = ZenohLinks(_base([f"tcp/127.0.0.1:{q}"], [f"tcp/127.0.0.1:{p}"]),
                         Endpoint(subscribe=("t/none",), publish=("t/a/x", "t/b/x")))
    try:
        tok = senders.declare_token("t/live/s")
        _until(c, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/s" and x.present)
        for key, payload in (("t/b/x", b"side"), ("t/a/x", b"hot"), ("t/b/x", b"side2")):
            timer = threading.Timer(0.2, senders.send, (key, payload))
            start = time.monotonic()
            timer.start()
            item = c.recv(start + FAR_DEADLINE_S)
            timer.join()
            assert isinstance(item, Message) and item.data == payload
            assert time.monotonic() - start < FAR_DEADLINE_S / 2  # woken by the message, not by the deadline
        timer = threading.Timer(0.2, tok.undeclare)
        start = time.monotonic()
        timer.start()
        item = c.recv(start + FAR_DEADLINE_S)
        timer.join()
        assert isinstance(item, LivelinessChange) and item.key == "t/live/s" and not item.present
        assert time.monotonic() - start < FAR_DEADLINE_S / 2
    finally:
        senders.close()
        c.close()


def test_zenoh_every_deadline_is_kept_and_the_wake_key_never_surfaces():
    """Many short deadlines in a row (as the adaptive rounds arm them), each kept by the alarm thread; a message
    on the receiver's own wake key (here from a peer) is a wake-up, never an item."""
    from momarl.agent_node.runtime.links import wake_key

    p, q = free_ports(2)
    c = _zenoh_links(C, p, q, True)
    peer = ZenohLinks(_base([f"tcp/127.0.0.1:{q}"], [f"tcp/127.0.0.1:{p}"]),
                      Endpoint(subscribe=("t/none",), publish=(wake_key("t/a/*"), "t/a/x")))
    try:
        tok = peer.declare_token("t/live/p")
        _until(c, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/p" and x.present)
        start = time.monotonic()
        for k in range(40):
            due = time.monotonic() + 0.005 * (1 + k % 3)
            assert c.recv(due) is None
            assert time.monotonic() >= due
        assert time.monotonic() - start < HANG_S  # no recv overslept its deadline by far (0.4 s of them in all)
        peer.send(wake_key("t/a/*"), b"spoofed wake-up")  # delivered (the hot subscription matches it) ...
        peer.send("t/a/x", b"after")
        got = _until(c, lambda x: isinstance(x, Message))  # ... and never an item
        assert [x.data for x in got if isinstance(x, Message)] == [b"after"]
        del tok
    finally:
        peer.close()
        c.close()


@pytest.mark.parametrize("kind", ["timerfd", "condition"])
def test_alarm_fires_once_per_arming_also_for_the_same_time_again(kind):
    """A fire() that found the receiver not blocked yet is no wake-up: the receiver that then arms the same
    deadline again and blocks must be woken too (a lost wake-up would leave it waiting for the next message).
    Both implementations: the timerfd one (Linux, what make_alarm gives here) and the portable one."""
    from momarl.agent_node.runtime.links import _Alarm, _TimerfdAlarm, make_alarm

    fired: list[float] = []
    each = threading.Semaphore(0)  # released once per fire

    def fire() -> None:
        fired.append(time.monotonic())
        each.release()

    alarm = (_TimerfdAlarm if kind == "timerfd" else _Alarm)(fire)
    if kind == "timerfd":
        other = make_alarm(lambda: None)
        assert isinstance(other, _TimerfdAlarm)  # this machine is Linux: the runtime uses it
        other.close()
    try:
        due = time.monotonic() + 0.05
        for k in (1, 2, 3):
            alarm.arm(due)  # the same time each arming: once in the past, still one fire per arming
            assert each.acquire(timeout=HANG_S)
            assert len(fired) == k and fired[-1] >= due
        alarm.arm(-float("inf"))  # long past: at once
        assert each.acquire(timeout=HANG_S)
        assert len(fired) == 4
        alarm.arm(time.monotonic() + 0.05)
        if kind == "condition":
            alarm.disarm()  # disarmed before its time: no fire (the timerfd one's disarm does nothing, by design)
        alarm.arm(time.monotonic() + 10.0)  # a later arming replaces the earlier one: no fire at its time
        assert not each.acquire(timeout=0.2)  # negative evidence: no fire within 0.2 s, 4 times the armed 0.05 s
        alarm.arm(float("inf"))  # never
        assert not each.acquire(timeout=0.1)
        assert len(fired) == 4
    finally:
        alarm.close()


def test_zenoh_a_flood_of_wake_ups_does_not_hold_the_receiver_past_its_deadline():
    """The receiver's loop over its channel: wake-ups without end (a peer may publish on the wake key where no
    access control forbids it) still let recv return at its deadline."""
    from momarl.agent_node.runtime.links import wake_key

    class Sample:
        key_expr = wake_key(C.subscribe[0])

    class Flood:  # the hot channel, always holding another wake-up
        taken = 0

        def try_recv(self):
            self.taken += 1
            if self.taken > 1_000_000:
                raise AssertionError("recv kept taking wake-ups past its deadline")
            return Sample()

    p, q = free_ports(2)
    c = _zenoh_links(C, p, q, True)
    try:
        real, c._hot = c._hot, Flood()
        start = time.monotonic()
        assert c.recv(start + 0.05) is None
        assert time.monotonic() >= start + 0.05
        c._hot = real
    finally:
        c.close()


def test_zenoh_a_flood_on_a_callback_subscription_is_bounded_and_keeps_the_newest():
    """The queue of the callback subscriptions (an agent's observations, liveliness) holds at most SIDE_CAPACITY
    items for a receiver that does not read: a flood costs the oldest items (counted), not unbounded memory."""
    from momarl.agent_node.runtime.links import SIDE_CAPACITY

    p, q = free_ports(2)
    c = _zenoh_links(C, p, q, True)
    peer = ZenohLinks(_base([f"tcp/127.0.0.1:{q}"], [f"tcp/127.0.0.1:{p}"]),
                      Endpoint(subscribe=("t/none",), publish=("t/b/x",)))
    try:
        tok = peer.declare_token("t/live/p")
        _until(c, lambda x: isinstance(x, LivelinessChange) and x.key == "t/live/p" and x.present)
        total = SIDE_CAPACITY + 1500
        for k in range(total):
            peer.send("t/b/x", k.to_bytes(4, "big"))
        limit = time.monotonic() + 30.0
        while c.side_dropped + len(c._side) < total and time.monotonic() < limit:
            time.sleep(0.01)  # polling the callbacks' progress, not waiting for readiness
        assert len(c._side) == SIDE_CAPACITY and c.side_dropped == total - SIDE_CAPACITY
        # what the hosts count (Receiver.count_inbound_dropped), also through the fault wrapper
        assert c.inbound_dropped == FaultyLinks(c, lambda: None).inbound_dropped == total - SIDE_CAPACITY
        got = []
        while (item := c.recv(time.monotonic() + 0.2)) is not None:
            got.append(int.from_bytes(item.data, "big"))
        assert got == list(range(total - SIDE_CAPACITY, total))  # the newest, in order
        del tok
    finally:
        peer.close()
        c.close()


def test_a_receiver_counts_what_its_links_dropped_and_warns_once(caplog):
    import logging
    from types import SimpleNamespace

    from momarl.agent_node.runtime.process_frame import Counters
    from momarl.agent_node.runtime.receive import Peers, Receiver

    links = SimpleNamespace(clock=MonotonicClock(), inbound_dropped=0)
    counters, log = Counters(), logging.getLogger("test-inbound")
    r = Receiver(links, Peers("run"), counters, log, {})
    r.count_inbound_dropped()
    assert counters.delta() == {} and not caplog.records
    for n, want in ((3, 3), (7, 4), (7, 0)):
        links.inbound_dropped = n
        with caplog.at_level(logging.WARNING, logger="test-inbound"):
            r.count_inbound_dropped()
        assert counters.delta().get("inbound_dropped", 0) == want
    assert len([x for x in caplog.records if "inbound item(s) dropped" in x.getMessage()]) == 1
    assert MemoryNetwork().endpoint(Endpoint(subscribe=("a",), publish=("b",))).inbound_dropped == 0
