"""Adaptive round deadlines: the retransmission-timer arithmetic of TCP (RFC 6298), one timer per incoming link.

A receiver cannot tell a lost message from a late one. It measures, per neighbour, how long after the start of a
round that neighbour's message arrives (0 if it was there before the round started) and waits for it at most

    RTO = SRTT + max(G, 4 * RTTVAR),  clamped to [floor, ceiling]

(RFC 6298 section 2: SRTT <- (1 - 1/8) SRTT + 1/8 R, RTTVAR <- (1 - 1/4) RTTVAR + 1/4 |SRTT - R|, the first sample
sets SRTT = R, RTTVAR = R / 2; before it the RTO is the initial one, 1 s by default as in section 2.1: a first
deadline below the link's delay makes both ends wait alike for the first messages, and samples less the sender's
own wait then teach a deadline far below the delay, which the bounded back-off below cannot leave). A round that
closes without the neighbour's message doubles its RTO (section 5.5,
"back off the timer"), up to MAX_BACKOFF times the last measured RTO (before the first measurement: up to the
ceiling); the next measured arrival recomputes it from SRTT and RTTVAR. A neighbour that stops sending costs a
bounded wait instead of a fixed long one.

Three departures from TCP, all because rounds are chained: (1) the sample is the arrival time minus the sender's
own `lag` (how long its previous round waited for messages that did not come, carried in the message), so a
neighbour that waited for a lost message does not teach its neighbours to wait as long, which would make the
deadlines grow around the graph without bound; (2) the back-off is bounded, at 2x: with running-sum consensus a
message that misses its round is not lost (it is absorbed later), so waiting on has little value, and waiting
longer for a message that is lost is the cost of a lossy link (an unbounded doubling makes the expected wait per
round infinite at loss rates of 50 % and more); (3) so that the deadline still follows delays that grow by more
than the back-off covers, a message that comes after its round closed is evidence too, read from its one-way
delay: arrival time minus the sender's clock `ts` at sending (an unknown but constant offset between the two
clocks cancels in its changes, as in LEDBAT, RFC 6817). Its smoothed value and variation (the same arithmetic as
SRTT and RTTVAR) are kept over every arrival; a late message whose one-way delay exceeds the smoothed one by more
than K variations (and the clock granularity) shows that the link got slower, by that much, so SRTT is moved by
it (`late`). A late message whose one-way delay is the usual one came late because its sender sent late (it
waited, or was not scheduled): no evidence about the link, and no change, which is what keeps loss from raising
the deadlines (the timing of a late message's arrival does not enter: sampled as an arrival, it fed back into the
deadlines and ran away at 50 % drop).
"""

from __future__ import annotations

from dataclasses import dataclass

ALPHA = 1.0 / 8.0
BETA = 1.0 / 4.0
K = 4.0
MAX_BACKOFF = 2.0


@dataclass
class RetransmitTimer:
    floor_s: float
    ceiling_s: float
    initial_s: float
    granularity_s: float = 1e-4  # G: the clock's resolution term of RFC 6298
    srtt: float | None = None
    rttvar: float = 0.0
    rto: float = 0.0
    base_rto: float = 0.0  # the RTO of the last measurement (before any back-off)
    samples: int = 0
    backoffs: int = 0
    owd: float | None = None  # smoothed one-way delay (arrival minus the sender's `ts`: any constant offset)
    owdvar: float = 0.0
    shifts: int = 0  # late messages that showed a slower link

    def __post_init__(self) -> None:
        self.rto = self.base_rto = self._clamp(self.initial_s)

    def _clamp(self, x: float) -> float:
        return min(max(x, self.floor_s), self.ceiling_s)

    def sample(self, r: float) -> None:
        """A measured arrival, r seconds after the round started (>= 0)."""
        r = max(0.0, r)
        if self.srtt is None:
            self.srtt, self.rttvar = r, r / 2.0
        else:
            self.rttvar = (1.0 - BETA) * self.rttvar + BETA * abs(self.srtt - r)
            self.srtt = (1.0 - ALPHA) * self.srtt + ALPHA * r
        self.rto = self.base_rto = self._clamp(self.srtt + max(self.granularity_s, K * self.rttvar))
        self.samples += 1

    def one_way(self, d: float) -> None:
        """A message's one-way delay (arrival minus its `ts`), on time or late: RFC 6298's smoothing of it."""
        if self.owd is None:
            self.owd = d  # the first one is an offset as much as a delay: no variation from it
        else:
            self.owdvar = (1.0 - BETA) * self.owdvar + BETA * abs(self.owd - d)
            self.owd = (1.0 - ALPHA) * self.owd + ALPHA * d

    def late(self, d: float) -> bool:
        """A message of this link came after its round closed, with one-way delay d: if d is beyond the usual one
        (by more than K variations), the link got slower by the excess, and SRTT moves by it (True)."""
        shifted = False
        if self.owd is not None and self.srtt is not None:
            excess = d - self.owd
            if excess > max(self.granularity_s, K * self.owdvar):
                self.sample(self.srtt + excess)
                self.shifts += 1
                shifted = True
        self.one_way(d)
        return shifted

    def state(self) -> dict:
        """What the timer has learned (seconds; None before the first sample), for a run's summary."""
        return {"srtt": self.srtt, "rttvar": self.rttvar, "rto": self.rto, "base_rto": self.base_rto,
                "owd_var": self.owdvar, "samples": self.samples, "backoffs": self.backoffs, "shifts": self.shifts}

    def miss(self) -> None:
        """The round closed without this link's message: back off."""
        bound = MAX_BACKOFF * self.base_rto if self.samples else self.ceiling_s
        self.rto = self._clamp(min(2.0 * self.rto, bound))
        self.backoffs += 1
