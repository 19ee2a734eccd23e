"""Fault model of the agent-to-agent links: one definition for both engines.

Per directed link: drop probability, delay (fixed + uniform jitter), duplication; partitions (a set
of links down for an interval of iterations, then healed); agent crashes (multi-process runtime).

Every decision is a pure function of (fault seed, src, dst, t, phase, round): its random numbers are a
splitmix64 hash of exactly those values (`_uniforms`: pure Python, a few us per message). So the in-memory
transport and the Zenoh link layer take the same decision for the same message whatever order messages
are processed in, and a fault scenario replays exactly from its seed.

A message copy whose delay exceeds the round deadline (`round_timeout_ms`) misses its round; the
receiver treats it as missing (the algorithm then uses its stale-value / running-sum rules).

Users: the in-memory transport (agent_node.transport) and the Zenoh agents' link layer (agent_node.process,
agent_node.linkfaults) both call `FaultModel.send_fate`. Live changes: `<run_dir>/faults_override.json`
(`FaultOverride`, written by `momarl fault`), read at iteration boundaries through `OverrideWatcher`.
"""

from __future__ import annotations

import fcntl
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from coordinator_free.schedule import PHASE_CODE

from .rundir import atomic_write_json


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
    """Kill an agent process or the env server (SIGKILL) at an iteration and start it again (multi-process
    runtime)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    agent: int | None = Field(None, ge=0)
    """Agent id (process = agent)."""
    at_iteration: int = Field(ge=1)
    """Kill when the run reaches this iteration."""
    restart_after_s: float | None = Field(1.0, ge=0.0)
    """Seconds until the same command starts it again; None (in TOML: "never") = never restarted (agents only)."""
    process: Literal["agent", "env_server"] = "agent"
    """What is killed: agent `agent`, or the env server (it restores its checkpoint and every agent redoes the
    iteration it was in, so theta ends as in an uninterrupted run)."""

    @field_validator("restart_after_s", mode="before")
    @classmethod
    def _never(cls, v):
        return None if v == "never" else v

    @model_validator(mode="after")
    def _which(self) -> Crash:
        if self.process == "agent" and self.agent is None:
            raise ValueError("a crash needs agent = <id> (or process = \"env_server\")")
        if self.process == "env_server" and self.agent is not None:
            raise ValueError("a crash of the env server names no agent")
        if self.process == "env_server" and self.restart_after_s is None:
            raise ValueError("the env server must be restarted (restart_after_s: seconds, not never)")
        return self


class FaultConfig(BaseModel):
    """Everything injected into a run; empty = no faults."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    seed: int = Field(0, ge=0)
    """Seed of every fault decision; not given in a run config: the run's seed (agent_node.config.RunConfig), so
    each seed of a sweep meets its own fault realization."""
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


_M64 = (1 << 64) - 1


def _mix(s: int) -> tuple[int, int]:
    """One splitmix64 step: (new state, output)."""
    s = (s + 0x9E3779B97F4A7C15) & _M64
    z = ((s ^ (s >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return s, z ^ (z >> 31)


def _uniforms(key: tuple[int, ...], n: int = 4) -> list[float]:
    """n uniforms in [0, 1) determined by the non-negative integers in key (splitmix64 over the key)."""
    s = 0
    for k in key:
        _, s = _mix(s ^ (k & _M64))
    out = []
    for _ in range(n):
        s, z = _mix(s)
        out.append((z >> 11) * (1.0 / (1 << 53)))
    return out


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

    def can_drop(self, src: int, dst: int, t: int) -> bool:
        """Whether this model may lose a message of link src -> dst in iteration t (partitioned, or a drop
        probability above 0). A pure function of the configuration: every agent answers alike."""
        return self.link_faults(src, dst).drop > 0 or self.partitioned(src, dst, t)

    def dropped(self, src: int, dst: int, t: int, phase: str, rnd: int) -> bool:
        """Whether `fate` loses this message (dropped or partitioned), without counting it in the tally: what a
        receiver computes to tell an injected loss from a late message."""
        return not self._fate(src, dst, t, phase, rnd, None)

    def fate(self, src: int, dst: int, t: int, phase: str, rnd: int) -> tuple[float, ...]:
        """Delays (seconds) of the copies of this message that are delivered; () = lost."""
        return self._fate(src, dst, t, phase, rnd, self.tally)

    def _fate(self, src: int, dst: int, t: int, phase: str, rnd: int, tally: FaultTally | None) -> tuple[float, ...]:
        link = (src, dst)
        if self.partitioned(src, dst, t):
            if tally is not None:
                tally.add("partitioned", link)
            return ()
        lf = self.link_faults(src, dst)
        if not lf.active:
            return (0.0,)
        u_drop, u_jit, u_dup, u_jit2 = _uniforms((self.config.seed, src, dst, t, PHASE_CODE[phase], rnd))
        if u_drop < lf.drop:
            if tally is not None:
                tally.add("dropped", link)
            return ()
        delays = [(lf.delay_ms + lf.jitter_ms * u_jit) / 1000.0]
        if u_dup < lf.duplicate:
            if tally is not None:
                tally.add("duplicated", link)
            delays.append((lf.delay_ms + lf.jitter_ms * u_jit2) / 1000.0)
        return tuple(delays)

    def send_fate(self, src: int, dst: int, t: int, phase: str, rnd: int) -> tuple[float, ...]:
        """`fate` plus the tally of copies delayed beyond the round deadline ("late").

        What a sender does with one message: the in-memory transport (delivered_in_round) and the Zenoh link
        layer (agent_node.linkfaults) both call this, so both record the same history for the same scenario.
        """
        delays = self.fate(src, dst, t, phase, rnd)
        deadline = self.config.round_timeout_ms / 1000.0
        if any(d > deadline for d in delays):
            self.tally.add("late", (src, dst))
        return delays

    def delivered_in_round(self, src: int, dst: int, t: int, phase: str, rnd: int) -> int:
        """Copies that reach dst before the round deadline (0 = the receiver sees it as missing)."""
        deadline = self.config.round_timeout_ms / 1000.0
        return sum(1 for d in self.send_fate(src, dst, t, phase, rnd) if d <= deadline)

    def take_tally(self) -> FaultTally:
        out, self.tally = self.tally, FaultTally()
        return out


# ----------------------------------------------------------------------------- live changes
class FaultOverride(BaseModel):
    """`<run_dir>/faults_override.json`: the fault configuration that replaces the run's from the next
    iteration boundary on (written by `momarl fault`, read by the agents and by the in-process engine)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    version: int = Field(ge=1)
    """Incremented by every change; a reader applies a version greater than the one it has."""
    from_iteration: int = Field(1, ge=1)
    """Applied at the first iteration boundary t >= from_iteration (at once if that has passed), so that every
    agent switches at the same iteration; `momarl fault` sets it a few iterations ahead of the run's progress."""
    written_at: float = 0.0
    """Unix time of the change."""
    faults: FaultConfig
    """The whole fault configuration in force from this version on (crashes are not re-read)."""


def read_override(path: Path) -> FaultOverride | None:
    """The current override (RunDir.faults_override), or None. Raises ValueError on a malformed file."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return None
    try:
        return FaultOverride.model_validate(json.loads(text))
    except Exception as e:  # noqa: BLE001 - JSON or schema error: reported as one line
        raise ValueError(f"{Path(path).name}: {str(e).splitlines()[0]}") from None


def write_override(path: Path, change, base: FaultConfig, from_iteration: int = 1) -> FaultOverride:
    """Apply change(current FaultConfig) -> FaultConfig and write the next version atomically.

    current = the last override's faults, or `base` (the run's configured faults) if there is none. A lock
    file serialises concurrent writers, so versions never repeat.
    """
    path = Path(path)
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        prev = read_override(path)
        current = prev.faults if prev is not None else base
        new = FaultOverride(version=(prev.version if prev is not None else 0) + 1, written_at=time.time(),
                            from_iteration=from_iteration,
                            faults=FaultConfig.model_validate(change(current).model_dump()))
        atomic_write_json(path, json.loads(new.model_dump_json()))
    return new


def changed_faults(current: FaultConfig, *, drop: float | None = None, delay_ms: float | None = None,
                   jitter_ms: float | None = None, duplicate: float | None = None,
                   partition_halves: tuple[int, int] | None = None, round_timeout_ms: float | None = None,
                   seed: int | None = None, clear: bool = False) -> FaultConfig:
    """The `momarl fault` flags applied to a fault configuration.

    clear first removes every link fault, per-link override and partition (crashes stay: they are the
    launcher's schedule); then drop / delay / jitter / duplicate set the faults of every link, a partition of
    the graph into halves for iterations START <= t < END is added, and the round deadline or seed replaced.
    """
    data = current.model_dump()
    if clear:
        data.update(links={}, per_link={}, partitions=[])
    links = dict(data["links"])
    for key, v in (("drop", drop), ("delay_ms", delay_ms), ("jitter_ms", jitter_ms), ("duplicate", duplicate)):
        if v is not None:
            links[key] = v
    data["links"] = links
    if partition_halves is not None:
        data["partitions"] = list(data["partitions"]) + [{"start": partition_halves[0], "end": partition_halves[1],
                                                           "halves": True}]
    if round_timeout_ms is not None:
        data["round_timeout_ms"] = round_timeout_ms
    if seed is not None:
        data["seed"] = seed
    return FaultConfig.model_validate(data)


class OverrideWatcher:
    """Polls the override file (RunDir.faults_override) for a newer version (one stat per call while nothing
    changed)."""

    def __init__(self, path: Path, version: int = 0):
        self.path = Path(path)
        self.version = version
        self.pending: FaultOverride | None = None  # read, waiting for its from_iteration
        self._stamp = None
        self.error: str | None = None

    def _read(self) -> None:
        try:
            st = self.path.stat()
        except OSError:
            return
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        if stamp == self._stamp:
            return
        self._stamp = stamp
        try:
            ov = read_override(self.path)
        except (ValueError, OSError) as e:
            self.error = str(e)
            return
        if ov is not None and ov.version > max(self.version, self.pending.version if self.pending else 0):
            self.pending = ov  # a newer version supersedes one still waiting

    def poll(self, t: int) -> FaultOverride | None:
        """At the boundary before iteration t: the override to apply now, else None (never raises)."""
        self._read()
        ov = self.pending
        if ov is None or t < ov.from_iteration:
            return None
        self.pending = None
        self.version = ov.version
        return ov
