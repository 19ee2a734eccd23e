"""Adaptive round deadlines: the retransmission-timer arithmetic of TCP (RFC 6298), one timer per incoming link.

A receiver cannot tell a lost message from a late one. It measures, per neighbour, how long after the start of a
round that neighbour's message arrives (0 if it was there before the round started) and waits for it at most

    RTO = SRTT + max(G, 4 * RTTVAR),  clamped to [floor, ceiling]

(RFC 6298 section 2: SRTT <- (1 - 1/8) SRTT + 1/8 R, RTTVAR <- (1 - 1/4) RTTVAR + 1/4 |SRTT - R|, the first sample
sets SRTT = R, RTTVAR = R / 2). A round that closes without the neighbour's message doubles its RTO (section 5.5,
"back off the timer"), up to MAX_BACKOFF times the last measured RTO and the ceiling; the next measured arrival
recomputes it from SRTT and RTTVAR. So the deadline follows a delay distribution that shifts, and a neighbour that
stops sending costs a growing but bounded wait instead of a fixed long one.

Two departures from TCP, both because rounds are chained: (1) the sample is the arrival time minus the sender's
own `lag` (how long its previous round waited for messages that did not come, carried in the message), so a
neighbour that waited for a lost message does not teach its neighbours to wait as long, which would make the
deadlines grow around the graph without bound; (2) the back-off is bounded (MAX_BACKOFF): with running-sum
consensus a message that misses its round is not lost (it is absorbed later), so waiting on has little value, and
an unbounded doubling would make the expected wait per round infinite at loss rates of 50 % and more.
"""

from __future__ import annotations

from dataclasses import dataclass

ALPHA = 1.0 / 8.0
BETA = 1.0 / 4.0
K = 4.0
MAX_BACKOFF = 8.0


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

    def miss(self) -> None:
        """The round closed without this link's message: back off."""
        self.rto = self._clamp(min(2.0 * self.rto, MAX_BACKOFF * self.base_rto))
        self.backoffs += 1
