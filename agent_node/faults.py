"""Fault model of the agent-to-agent links: one definition for both engines.

Per directed link: drop probability, delay (fixed + uniform jitter), duplication; partitions (a set
of links down for an interval of iterations, then healed); agent crashes (multi-process runtime).

Every decision is a pure function of (fault seed, src, dst, t, phase, round): its random numbers come
from a generator seeded with exactly those values. So the in-memory transport and the Zenoh link
layer take the same decision for the same message whatever order messages are processed in, and a
fault scenario replays exactly from its seed.

A message copy whose delay exceeds the round deadline (`round_timeout_ms`) misses its round; the
receiver treats it as missing (the algorithm then uses its stale-value / running-sum rules).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

PHASE_CODES = {"relay": 0, "alg2": 1, "gram": 2}


class LinkFaults(BaseModel):
    """Faults of one directed agent-to-agent link."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    drop: float = Field(0.0, ge=0.0, le=1.0)
    """Probability that a message is lost."""
    delay_ms: float = Field(0.0, ge=0.0)
    """Fixed delay added to every message, milliseconds."""
    jitter_ms: float = Field(0.0, ge=0.0)
    """Extra delay drawn uniformly from [0, jitter_ms] per message."""
    duplicate: float = Field(0.0, ge=0.0, le=1.0)
    """Probability that a delivered message is delivered twice (a second copy with its own delay)."""

    @property
    def active(self) -> bool:
        return self.drop > 0 or self.delay_ms > 0 or self.jitter_ms > 0 or self.duplicate > 0


class Partition(BaseModel):
    """Links down for iterations start <= t < end, then healed."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    start: int = Field(ge=1)
    """First iteration with the links down."""
    end: int = Field(ge=1)
    """First iteration with the links healed again."""
    halves: bool = False
    """Cut every edge between agents 0..N/2-1 and N/2..N-1 (a ring splits into two lines)."""
    links: list[tuple[int, int]] = []
    """Undirected edges to cut (both directions)."""

    @model_validator(mode="after")
    def _check(self) -> Partition:
        if self.end <= self.start:
            raise ValueError(f"partition end ({self.end}) must be after start ({self.start})")
        if not self.halves and not self.links:
            raise ValueError("a partition needs halves = true or a list of links")
        return self


class Crash(BaseModel):
    """Kill an agent process (SIGKILL) at an iteration and start it again (multi-process runtime)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    agent: int = Field(ge=0)
    """Agent id."""
    at_iteration: int = Field(ge=1)
    """Kill when the run reaches this iteration."""
    restart_after_s: float | None = Field(1.0, ge=0.0)
    """Seconds until the same command starts it again; None = never restarted."""


class FaultConfig(BaseModel):
    """Everything injected into a run; empty = no faults."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    seed: int = Field(0, ge=0)
    """Seed of every fault decision (independent of the run's seed)."""
    links: LinkFaults = LinkFaults()
    """Faults of every agent-to-agent link."""
    per_link: dict[str, LinkFaults] = {}
    """Overrides for directed links, keyed "src->dst" (e.g. "0->1")."""
    partitions: list[Partition] = []
    """Scheduled partitions."""
    crashes: list[Crash] = []
    """Scheduled crashes (multi-process runtime only)."""
    round_timeout_ms: float = Field(200.0, gt=0.0)
    """Round deadline: a copy delayed beyond it misses its round."""

    @model_validator(mode="after")
    def _keys(self) -> FaultConfig:
        for key in self.per_link:
            parts = key.split("->")
            if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
                raise ValueError(f"per_link key {key!r} must look like '3->4'")
        return self

    @property
    def active(self) -> bool:
        return (self.links.active or any(v.active for v in self.per_link.values()) or bool(self.partitions)
                or bool(self.crashes))


@dataclass
class FaultTally:
    """What was injected, per directed link, since the last `take`."""

    dropped: dict[tuple[int, int], int] = field(default_factory=dict)
    late: dict[tuple[int, int], int] = field(default_factory=dict)
    duplicated: dict[tuple[int, int], int] = field(default_factory=dict)
    partitioned: dict[tuple[int, int], int] = field(default_factory=dict)

    def add(self, kind: str, link: tuple[int, int]) -> None:
        d = getattr(self, kind)
        d[link] = d.get(link, 0) + 1

    def total(self, kind: str) -> int:
        return sum(getattr(self, kind).values())

    def to_json(self) -> dict:
        return {k: [[a, b, n] for (a, b), n in sorted(getattr(self, k).items())]
                for k in ("dropped", "late", "duplicated", "partitioned")}


class FaultModel:
    def __init__(self, config: FaultConfig, n_agents: int, edges: list[tuple[int, int]] | tuple = ()):
        self.config = config
        self.n_agents = n_agents
        self._per_link = {tuple(int(x) for x in k.split("->")): v for k, v in config.per_link.items()}
        self._cuts = [self._cut_set(p, edges) for p in config.partitions]
        self.tally = FaultTally()

    def _cut_set(self, p: Partition, edges) -> frozenset[tuple[int, int]]:
        cut = set()
        if p.halves:
            half = self.n_agents // 2
            cut.update((i, j) for i, j in edges if (i < half) != (j < half))
        cut.update((min(i, j), max(i, j)) for i, j in p.links)
        return frozenset(cut)

    def link_faults(self, src: int, dst: int) -> LinkFaults:
        return self._per_link.get((src, dst), self.config.links)

    def partitioned(self, src: int, dst: int, t: int) -> bool:
        e = (min(src, dst), max(src, dst))
        return any(p.start <= t < p.end and e in cut for p, cut in zip(self.config.partitions, self._cuts,
                                                                       strict=True))

    def fate(self, src: int, dst: int, t: int, phase: str, rnd: int) -> tuple[float, ...]:
        """Delays (seconds) of the copies of this message that are delivered; () = lost."""
        link = (src, dst)
        if self.partitioned(src, dst, t):
            self.tally.add("partitioned", link)
            return ()
        lf = self.link_faults(src, dst)
        if not lf.active:
            return (0.0,)
        rng = np.random.default_rng([self.config.seed, src, dst, t, PHASE_CODES.get(phase, 9), rnd])
        u_drop, u_jit, u_dup, u_jit2 = rng.random(4)
        if u_drop < lf.drop:
            self.tally.add("dropped", link)
            return ()
        delays = [(lf.delay_ms + lf.jitter_ms * u_jit) / 1000.0]
        if u_dup < lf.duplicate:
            self.tally.add("duplicated", link)
            delays.append((lf.delay_ms + lf.jitter_ms * u_jit2) / 1000.0)
        return tuple(delays)

    def delivered_in_round(self, src: int, dst: int, t: int, phase: str, rnd: int) -> int:
        """Copies that reach dst before the round deadline (0 = the receiver sees it as missing)."""
        deadline = self.config.round_timeout_ms / 1000.0
        delays = self.fate(src, dst, t, phase, rnd)
        on_time = sum(1 for d in delays if d <= deadline)
        if delays and on_time < len(delays):
            self.tally.add("late", (src, dst))
        return on_time

    def take_tally(self) -> FaultTally:
        out, self.tally = self.tally, FaultTally()
        return out
