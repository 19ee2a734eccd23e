"""The receive path shared by the agent host and the env-server host.

`Receiver.pump(deadline)` takes one inbound item from the Links: a liveliness change goes to `Peers`, a message is
validated (runtime.protocol.decode against the run's context, then the checks of its kind's handler) and handed
to that handler; a rejection is counted by its reason (docs/PROTOCOL.md, "Validation") and the first three of each
reason are logged. Nothing a peer sends raises out of `pump`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from . import protocol as P
from .links import HOT_CAPACITY, Links, LivelinessChange, Message
from .process_frame import Counters

# Woken this long after a deadline, the process was not running when it passed (SIGSTOP, swap, a VM pause): the
# silence it did not watch is no evidence that a peer is silent, so a watched wait starts its window again.
OVERSLEPT_S = 0.25
MAX_KEYS_MEMO = 1024
# Once its deadline has passed, a wait handles at most this many more items (about what can be queued when it
# passes: the hot ring and the side queue), so a peer that floods cannot keep it open past its deadline.
PAST_DEADLINE_ITEMS = 2 * HOT_CAPACITY
# Distinct liveliness tokens of one process (an agent id, or the env server) held at once. An honest process has
# at most alive (or alive/from/<t>), ready and done, and a restarted one's token may overlap its predecessor's for a
# moment; a peer declaring ever new tokens (alive/agent/j/from/<t> for every t) must not grow Peers or the views
# computed from it without bound: further ones are ignored while this many are present.
MAX_TOKENS_PER_PROCESS = 16
LOGGED_DEPARTURES = 5  # "left" lines logged per process (restarts included); then one note, then none
_UNSEEN = object()


class Peers:
    """Who is up, ready and done, from the liveliness tokens (parsed by protocol.parse_live_key only).

    An agent takes part in iteration t if one of its alive tokens says so: its first process declares
    alive/agent/<i> (from iteration 1), a restarted one alive/agent/<i>/from/<t>. A token disappears when its
    process dies. The env server's first process declares alive/env, its k-th restart
    alive/env/from/<t>/restart/<k> (env_newest)."""

    def __init__(self, run: str, log=None, n_agents: int | None = None):
        """n_agents: tokens naming an agent outside 0..n_agents-1 are ignored (None: any id)."""
        self.run, self.log, self.n_agents = run, log, n_agents
        self._present: Counter = Counter()  # LiveToken -> declarations present (> 0: a token gone is forgotten)
        self._held: Counter = Counter()  # agent id (None: the env server) -> distinct tokens in _present
        self.ignored = 0  # tokens refused by MAX_TOKENS_PER_PROCESS
        self._departures: Counter = Counter()  # agent id (None: the env server) -> its alive tokens gone
        self.env_done_seen = False  # sticky: the env server has stepped its last iteration
        self._done_seen: set[int | None] = set()  # sticky: who declared done (agent id, None: the env server)
        # The views below are asked on every inbound message (whom a round or a step still waits for) but change
        # only with a liveliness change: memoised, and forgotten at every update.
        self._memo: dict = {}
        self.version = 0  # counts the liveliness changes: a view computed at the same version still holds

    def update(self, change: LivelinessChange) -> P.LiveToken | None:
        tok = P.parse_live_key(change.key, self.run)
        if tok is None or (self.n_agents is not None and tok.agent is not None
                           and not 0 <= tok.agent < self.n_agents):
            return None
        n = self._present.get(tok, 0)
        if change.present:
            if n == 0:
                if self._held[tok.agent] >= MAX_TOKENS_PER_PROCESS:
                    self.ignored += 1
                    if self.ignored == 1 and self.log is not None:
                        self.log.warning("ignoring liveliness tokens of %s beyond %d at once (%s)", tok.name,
                                         MAX_TOKENS_PER_PROCESS, change.key[:120])
                    return None
                self._held[tok.agent] += 1
            self._memo.clear()
            self.version += 1
            self._present[tok] = n + 1
            if tok.state == "done":
                self._done_seen.add(tok.agent)
                self.env_done_seen = self.env_done_seen or tok.agent is None
        elif n > 0:
            self._memo.clear()
            self.version += 1
            if n == 1:
                del self._present[tok]
                self._held[tok.agent] -= 1
                if not self._held[tok.agent]:
                    del self._held[tok.agent]
            else:
                self._present[tok] = n - 1
            if tok.state == "alive" and self.log is not None:
                self._departures[tok.agent] += 1
                k = self._departures[tok.agent]  # a peer toggling its token must not grow the log without bound
                if k <= LOGGED_DEPARTURES:
                    if tok.agent in self._done_seen:  # the normal end of a run: it had sent everything
                        self.log.info("%s finished and left", tok.name)
                    else:
                        self.log.warning("%s left (liveliness token gone)%s", tok.name,
                                         "; its further departures are not logged" if k == LOGGED_DEPARTURES else "")
        return tok

    @property
    def held(self) -> int:
        """Distinct tokens present now."""
        return len(self._present)

    def has(self, state: str, agent: int | None = None) -> bool:
        k = ("has", state, agent)
        v = self._memo.get(k)
        if v is None:
            v = self._memo[k] = any(n > 0 and t.state == state and t.agent == agent for t, n in self._present.items())
        return v

    @property
    def env_alive(self) -> bool:
        return self.has("alive", None)

    def env_newest(self) -> P.LiveToken | None:
        """The alive token of the newest env-server process present (the highest restart number), if any. A
        restarted env server's token names the iteration every agent redoes (docs/PROTOCOL.md, "Crash and
        restart"); the token of the process it replaced may still be present for a moment."""
        if "env_newest" in self._memo:
            return self._memo["env_newest"]
        toks = [t for t, n in self._present.items() if n > 0 and t.state == "alive" and t.agent is None]
        v = self._memo["env_newest"] = max(toks, key=lambda t: t.restart, default=None)
        return v

    def _froms(self, i: int) -> list[int]:
        k = ("froms", i)
        v = self._memo.get(k)
        if v is None:
            v = self._memo[k] = [t.t_from for t, n in self._present.items()
                                 if n > 0 and t.state == "alive" and t.agent == i]
        return v

    def alive(self, i: int) -> bool:
        return bool(self._froms(i))

    def takes_part(self, i: int, t: int) -> bool:
        k = ("part", i, t)
        v = self._memo.get(k)
        if v is None:
            v = self._memo[k] = any(f <= t for f in self._froms(i))
        return v

    def joining(self, i: int, t: int) -> bool:
        """A restarted agent at the iteration it takes part from (t > 1): the env server does not wait for it."""
        return t > 1 and min(self._froms(i), default=0) == t

    def ready(self, i: int) -> bool:
        return self.has("ready", i)

    def done(self, i: int) -> bool:
        return self.has("done", i)


Handler = Callable[[Message], None]  # raises protocol.Rejected for a message it refuses


class Receiver:
    """Dispatches what the Links deliver; `handlers` maps a message kind ("nb", "act", "obs") to its handler."""

    def __init__(self, links: Links, peers: Peers, counters: Counters, log, handlers: dict[str, Handler]):
        self.links, self.peers, self.counters, self.log, self.handlers = links, peers, counters, log, handlers
        self.run = peers.run
        self.on_item: Callable[[], None] | None = None  # called after every item (e.g. the env server's barrier)
        self._kinds: dict[str, str | None] = {}  # key -> P.key_kind(key, run), for the keys seen (bounded)
        self._now = links.clock.now
        self._past_left = PAST_DEADLINE_ITEMS  # items a wait may still take after its deadline (reset before it)
        self.flood_stopped = False  # the last pump returned False for PAST_DEADLINE_ITEMS, not for silence

    def _kind(self, key: str) -> str | None:
        kind = self._kinds.get(key, _UNSEEN)
        if kind is _UNSEEN:
            kind = P.key_kind(key, self.run)
            if len(self._kinds) < MAX_KEYS_MEMO:  # a peer sending on ever new keys must not grow it
                self._kinds[key] = kind
        return kind

    def handle(self, item) -> None:
        if isinstance(item, LivelinessChange):
            self.peers.update(item)
        else:
            self.counters.c["received"] += 1
            try:
                kind = self._kinds.get(item.key, _UNSEEN)
                if kind is _UNSEEN:
                    kind = self._kind(item.key)
                handler = self.handlers.get(kind)
                if handler is None:
                    raise P.Rejected("key", item.key[:80])
                handler(item)
            except P.Rejected as e:
                self.counters.add(f"rejected.{e.reason}")
                if self.counters.c[f"rejected.{e.reason}"] <= 3:
                    self.log.warning("rejected a message on %s: %s", item.key[:120], e)
        if self.on_item is not None:
            self.on_item()

    def count_inbound_dropped(self) -> None:
        """Links.inbound_dropped into the counters as `inbound_dropped` (warned the first time)."""
        n = self.links.inbound_dropped
        if self.counters.catch_up("inbound_dropped", n):
            self.log.warning("the receive queue was full: %d inbound item(s) dropped (counted as inbound_dropped)", n)

    def pump(self, deadline: float) -> bool:
        """Handle one inbound item; False once the deadline has passed with nothing, or once PAST_DEADLINE_ITEMS
        items in a row came after it (a flood: the count starts again before a deadline or when nothing is there)."""
        past = self._now() >= deadline
        if not past:
            self._past_left = PAST_DEADLINE_ITEMS
        elif self._past_left <= 0:
            self.flood_stopped = True
            return False
        item = self.links.recv(deadline)
        if item is None:
            self._past_left = PAST_DEADLINE_ITEMS  # nothing queued: no flood
            return False
        if past:
            self._past_left -= 1
        self.handle(item)
        return True

    def pump_watched(self, deadline: float, window_s: float) -> float | None:
        """Handle one inbound item; return the deadline to wait on (moved to now + window_s if the process was
        asleep when it passed), or None once it passed with nothing while the process was running, or under a
        flood (PAST_DEADLINE_ITEMS items past it: the time went to handling them, which is no sleep)."""
        while True:
            self.flood_stopped = False
            if self.pump(deadline):
                return deadline
            if self.flood_stopped:
                return None
            now = self.links.clock.now()
            if now - deadline <= OVERSLEPT_S:
                return None
            deadline = now + window_s

    def drain(self) -> None:
        """Handle everything already there (under a flood, at most PAST_DEADLINE_ITEMS)."""
        self._past_left = PAST_DEADLINE_ITEMS
        while self.pump(float("-inf")):
            pass

    def wait_until(self, cond: Callable[[], bool], deadline: float) -> bool:
        """Pump until cond() holds (True) or the deadline passes (False)."""
        while not cond():
            if not self.pump(deadline):
                return cond()
        return True
