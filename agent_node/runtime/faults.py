"""Fault model of the agent-to-agent links: one definition for both engines.

Per directed link: drop probability, delay (fixed + uniform jitter), duplication; partitions (a set
of links down for an interval of iterations, then healed); agent crashes (multi-process runtime).

Every decision is a pure function of (fault seed, src, dst, t, phase, round): its random numbers are a
splitmix64 hash of exactly those values (`_uniforms`: pure Python, a few us per message). So the in-memory
transport and the Zenoh link layer take the same decision for the same message whatever order messages
are processed in, and a fault scenario replays exactly from its seed.

A message copy whose delay exceeds the round deadline (`round_timeout_ms`) misses its round; the
receiver treats it as missing (the algorithm then uses its stale-value / running-sum rules).

The fault kinds are one table (LINK_KINDS: the per-link parameters with their flags; TALLY_KINDS: what the
tally counts), read by the flags, `momarl fault`, the supervisor's fault history and the dashboard. Users: the
in-memory transport (launch.memory_exchange) and the Zenoh agents' link layer (runtime.links.FaultyLinks) both
carry out a message's fate with `FaultModel.apply`. Live changes: `<run_dir>/faults_override.json`
(`FaultOverride`, written by `momarl fault`), read at iteration boundaries through `OverrideWatcher`.
"""

from __future__ import annotations

import fcntl
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator

from momarl.coordinator_free.schedule import PHASE_CODE

from .rundir import atomic_write_json


# ----------------------------------------------------------------------------- the fault-kind table
@dataclass(frozen=True)
class LinkFaultKind:
    """One per-message fault of a link: a LinkFaults field, with its flag, help and unit. LinkFaults, the flags
    of `momarl fault` and of the training commands, and the run descriptions are all built from LINK_KINDS; what
    the fault does to a message is `FaultModel._fate`."""

    field: str
    """LinkFaults field (the key in [faults.links] / [faults.per_link."i->j"])."""
    flag: str
    """Command-line flag."""
    help: str
    unit: str
    """"probability" (0..1) or "ms" (a duration: the flag takes 20ms, 0.1s)."""
    train_flag: bool = False
    """Also a flag of train / launch / compose (otherwise only `momarl fault` and the config file)."""

    @property
    def label(self) -> str:
        return self.field.removesuffix("_ms")


@dataclass(frozen=True)
class TallyKind:
    """One key of the fault tally (FaultTally, faults.jsonl, the dashboard's per-link counts)."""

    key: str
    lost: bool
    """The copy did not arrive in its round (counted in messages_lost and the dashboard's "lost")."""


LINK_KINDS: tuple[LinkFaultKind, ...] = (
    LinkFaultKind("drop", "--drop", "Probability that a message is lost.", "probability", train_flag=True),
    LinkFaultKind("delay_ms", "--delay", "Fixed delay added to every message, milliseconds.", "ms", train_flag=True),
    LinkFaultKind("jitter_ms", "--jitter", "Extra delay drawn uniformly from [0, jitter_ms] per message.", "ms",
                  train_flag=True),
    LinkFaultKind("duplicate", "--duplicate", "Probability that a delivered message is delivered twice (a second "
                  "copy with its own delay).", "probability"),
    LinkFaultKind("reorder", "--reorder", "Probability that a message is held back by half the round deadline, so "
                  "that the link's next messages overtake it (it still arrives in its round unless its delay and "
                  "jitter exceed the other half).", "probability"),
)
TALLY_KINDS: tuple[TallyKind, ...] = (
    TallyKind("dropped", lost=True),
    TallyKind("late", lost=True),
    TallyKind("duplicated", lost=False),
    TallyKind("partitioned", lost=True),
    TallyKind("reordered", lost=False),
)
TALLY_KEYS = tuple(k.key for k in TALLY_KINDS)
LOST_KEYS = tuple(k.key for k in TALLY_KINDS if k.lost)


class _LinkFaultsBase(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @property
    def active(self) -> bool:
        return any(getattr(self, k.field) > 0 for k in LINK_KINDS)


LinkFaults = create_model(
    "LinkFaults", __base__=_LinkFaultsBase, __module__=__name__, __doc__="Faults of one directed agent-to-agent link.",
    **{k.field: (float, Field(0.0, ge=0.0, le=1.0 if k.unit == "probability" else None, description=k.help))
       for k in LINK_KINDS})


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


def crash_points(crashes: list[Crash], agent: int | None) -> frozenset[int]:
    """The iterations at which agent `agent` (None: the env server) is to crash: the process kills itself early in
    each, once it has finished the one before (multi-process runtime; process_frame.scheduled_crash)."""
    process = "env_server" if agent is None else "agent"
    return frozenset(c.at_iteration for c in crashes if c.process == process and c.agent == agent)


class FaultConfig(BaseModel):
    """Everything injected into a run; empty = no faults."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, frozen=True)

    seed: int = Field(0, ge=0)
    """Seed of every fault decision; not given in a run config: the run's seed (agent_node.runtime.config.RunConfig), so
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


class FaultTally:
    """What was injected, per directed link, since the last `take`: one counter dict per TALLY_KEYS key."""

    __slots__ = ("counts",)

    def __init__(self):
        self.counts: dict[str, dict[tuple[int, int], int]] = {k: {} for k in TALLY_KEYS}

    def add(self, kind: str, link: tuple[int, int]) -> None:
        d = self.counts[kind]
        d[link] = d.get(link, 0) + 1

    def total(self, kind: str) -> int:
        return sum(self.counts[kind].values())

    def lost(self) -> int:
        """Copies that did not arrive in their round (the LOST_KEYS kinds)."""
        return sum(self.total(k) for k in LOST_KEYS)

    def to_json(self) -> dict:
        return {k: [[a, b, n] for (a, b), n in sorted(d.items())] for k, d in self.counts.items()}


class FaultModel:
    def __init__(self, config: FaultConfig, n_agents: int, edges: list[tuple[int, int]] | tuple = ()):
        self.config = config
        self.n_agents = n_agents
        self._per_link = {tuple(int(x) for x in k.split("->")): v for k, v in config.per_link.items()}
        # (faults, active) per link: `active` is evaluated once here, not per message
        self._per_link_active = {k: (v, v.active) for k, v in self._per_link.items()}
        self._default_active = (config.links, config.links.active)
        self._deadline = config.round_timeout_ms / 1000.0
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
        lf, active = self._per_link_active.get(link, self._default_active)
        if not active:
            return (0.0,)
        key = (self.config.seed, src, dst, t, PHASE_CODE[phase], rnd)
        if lf.reorder > 0:  # a fifth number: the first four, hence the other kinds' decisions, stay as they were
            u_drop, u_jit, u_dup, u_jit2, u_reo = _uniforms(key, 5)
        else:
            u_drop, u_jit, u_dup, u_jit2 = _uniforms(key)
            u_reo = 1.0
        if u_drop < lf.drop:
            if tally is not None:
                tally.add("dropped", link)
            return ()
        hold = 0.0
        if u_reo < lf.reorder:
            hold = self.config.round_timeout_ms / 2.0
            if tally is not None:
                tally.add("reordered", link)
        delays = [(lf.delay_ms + lf.jitter_ms * u_jit + hold) / 1000.0]
        if u_dup < lf.duplicate:
            if tally is not None:
                tally.add("duplicated", link)
            delays.append((lf.delay_ms + lf.jitter_ms * u_jit2 + hold) / 1000.0)
        return tuple(delays)

    def send_fate(self, src: int, dst: int, t: int, phase: str, rnd: int) -> tuple[float, ...]:
        """`fate` plus the tally of copies delayed beyond the round deadline ("late").

        What a sender does with one message (through `apply`, which both engines call), so both record the same
        history for the same scenario.
        """
        delays = self.fate(src, dst, t, phase, rnd)
        deadline = self.config.round_timeout_ms / 1000.0
        if any(d > deadline for d in delays):
            self.tally.add("late", (src, dst))
        return delays

    def apply(self, src: int, dst: int, t: int, phase: str, rnd: int, send: Callable[..., object],
              send_later: Callable[..., object], *args) -> int:
        """Apply the fate of one message (`send_fate`): send(*args) for each copy without delay,
        send_later(delay_s, *args) for each delayed one. Returns the number of copies (0 = lost). The one place a
        fate is carried out: the Zenoh agents' links (agent_node.runtime.links.FaultyLinks) and the in-memory exchange
        (launch.memory_exchange); `args` rather than a closure per message keeps it cheap."""
        delays = self._fate(src, dst, t, phase, rnd, self.tally)  # send_fate, inlined: it runs per message
        deadline = self._deadline
        late = False
        for d in delays:
            if d <= 0.0:
                send(*args)
            else:
                late = late or d > deadline
                send_later(d, *args)
        if late:
            self.tally.add("late", (src, dst))
        return len(delays)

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


def changed_faults(current: FaultConfig, *, partition_halves: tuple[int, int] | None = None,
                   round_timeout_ms: float | None = None, seed: int | None = None, clear: bool = False,
                   **links: float | None) -> FaultConfig:
    """The `momarl fault` flags applied to a fault configuration.

    clear first removes every link fault, per-link override and partition (crashes stay: they are the
    launcher's schedule); then the LINK_KINDS fields given in `links` (drop=, delay_ms=, ...; None = unchanged)
    set the faults of every link, a partition of the graph into halves for iterations START <= t < END is added,
    and the round deadline or seed replaced.
    """
    data = current.model_dump()
    if clear:
        data.update(links={}, per_link={}, partitions=[])
    unknown = set(links) - {k.field for k in LINK_KINDS}
    if unknown:
        raise TypeError(f"changed_faults: unknown link fault(s) {sorted(unknown)}")
    data["links"] = {**data["links"], **{k: v for k, v in links.items() if v is not None}}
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
