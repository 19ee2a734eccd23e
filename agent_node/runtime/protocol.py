"""Messages of the multi-process runtime: key expressions, pydantic schemas, encode and validate.

Three kinds (docs/PROTOCOL.md is the normative description):

  nb   agent src -> agent dst   momarl/<run>/link/<src>/<dst>/nb   one round of one phase
  act  agent i  -> env server   momarl/<run>/env/<i>/act           the actions of step h (all E episodes)
  obs  env      -> agent i      momarl/<run>/env/<i>/obs           own next state and reward (all E episodes)

Every message is a msgpack map (agent_node.runtime.wire: numpy arrays as raw bytes with dtype and shape)
with the envelope v (protocol version), kind, run (run id), src (sender; -1 = env server), t.
A receiver validates in this order and counts a rejection by its reason: size (`oversized`),
msgpack (`not_msgpack`), `version`, `run_id`, `schema` (pydantic, with the run's sizes as
context), `sender` (the sender named by the key and by the envelope must agree and be allowed
on that key), `range` (t, h, round or array values out of range).

Each kind's fields and rules are declared once (NB, ACT, OBS: fields F with their types and Rules, kind rules On and
the array and body rules, the fixed widths on the wire); the pydantic schemas, decode's dict check, the keys' order
on the wire (Kind.wire), the encoders (generated from that order at import) and the fixed-layout readers (their
constant bytes, the places of the values and their checks) all follow from that declaration.
"""

from __future__ import annotations

import math
import operator
import re
import struct
import types
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, get_args, get_origin

import msgpack
import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, field_validator, model_validator

from momarl.coordinator_free.graph import khop
from momarl.coordinator_free.schedule import (  # noqa: F401 - action_dtype, state_dtype: the generated encoders'
    PHASE_RELAY,
    PHASES,
    MessageSchedule,
    action_dtype,
    state_dtype,
)

from . import wire
from .keys import (  # noqa: F401 - the protocol's names for them
    LiveToken,
    act_key,
    act_sub_key,
    key_kind,
    link_key,
    link_sub_key,
    live_key,
    liveliness_sub_key,
    obs_key,
    parse_env_key,
    parse_link_key,
    parse_live_key,
)
from .links import Endpoint
from .sizes import RECEIVE_MARGIN, array_bound, message_bound

PROTOCOL_VERSION = wire.PROTOCOL_VERSION
ENV_SENDER = -1
TS_MAX = 1e10  # an nb message's `ts`: a monotonic clock's seconds (Linux: since boot)
REJECT_REASONS = ("oversized", "not_msgpack", "version", "run_id", "schema", "sender", "range", "key")


# ---------------------------------------------------------------------- key expressions (agent_node.runtime.keys)
def agent_endpoint(run: str, i: int, neighbours) -> Endpoint:
    """What agent i subscribes to (every link towards it, its observations, the run's liveliness) and publishes on
    (its links to its neighbours, its actions)."""
    return Endpoint(subscribe=(link_sub_key(run, i), obs_key(run, i)),
                    publish=tuple(link_key(run, i, j) for j in neighbours) + (act_key(run, i),),
                    liveliness=liveliness_sub_key(run))


def env_endpoint(run: str, n_agents: int) -> Endpoint:
    return Endpoint(subscribe=(act_sub_key(run),), publish=tuple(obs_key(run, i) for i in range(n_agents)),
                    liveliness=liveliness_sub_key(run))


# ----------------------------------------------------------------------------- validation context
@dataclass
class Context:
    """What a receiver knows about the run; the schemas check messages against it."""

    run: str
    n_agents: int
    iterations: int
    episodes: int  # E
    critic_episodes: int
    horizon: int  # H
    n_objectives: int  # M
    n_states: int
    n_actions: int
    me: int  # receiver id (ENV_SENDER for the env server)
    schedule: MessageSchedule  # the core's message schedule (phases, rounds, relay plan, dtypes) as seen by `me`
    max_bytes: int = 1 << 20
    max_arrays: int | None = None  # ext values (arrays) one message may hold (sizes.array_bound; None: any number)
    nb_layouts: dict = field(default_factory=dict, repr=False, compare=False)  # src -> _NbLayout (decode's memo)
    act_layouts: dict = field(default_factory=dict, repr=False, compare=False)  # src -> _ActLayout
    arrays: dict = field(init=False, repr=False, compare=False)  # name -> an array's rule here (_ARRAYS)
    # the schedule's declaration of a consensus body (MessageSchedule.consensus_fields), and its field names
    body_fields: tuple = field(init=False, repr=False, compare=False)
    body_names: frozenset = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.body_fields = self.schedule.consensus_fields(self.n_objectives)
        self.body_names = frozenset(name for name, _ in self.body_fields)
        self.arrays = {name: of(self) for name, of in _ARRAYS.items()}


def make_context(cfg, spec, run_id: str, me: int, max_bytes: int | None = None, graph=None) -> Context:
    """cfg: RunConfig; spec: EnvSpec; me: the receiver (ENV_SENDER for the env server); graph: needed for an agent
    (its relay expectations and the message-size bound of its neighbourhood)."""
    p = cfg.params
    e, h, m = p.episodes, p.horizon, spec.n_objectives
    n_traj = spec.n_agents if graph is None or me < 0 else len(khop(graph, me, p.kappa))
    if max_bytes is None:
        max_bytes = RECEIVE_MARGIN * message_bound(p, spec, n_traj)
    schedule = MessageSchedule.of(p, spec.n_local_states, spec.n_local_actions, graph, me if me >= 0 else None)
    return Context(
        run=run_id, n_agents=spec.n_agents, iterations=p.iterations, episodes=e,
        critic_episodes=p.critic_episodes, horizon=h, n_objectives=m, n_states=spec.n_local_states,
        n_actions=spec.n_local_actions, me=me, schedule=schedule, max_bytes=max_bytes,
        max_arrays=array_bound(n_traj),
    )


# ----------------------------------------------------------------------------- the declaration of each kind
# Each kind's fields and rules are written once (NB, ACT, OBS); from them follow the pydantic schemas (the general
# way, which names a rejection), decode's dict check (_FAST), the keys' order on the wire (Kind.wire), the encoders
# and the fixed-layout readers (both laid out by _pieces in that order) and the readers' value checks. Adding a
# field: one F in its kind, and the expression of its value in its encoder's builder (_NB_VALUES, _act_encoder,
# _obs_encoder: without it the import fails).
def _ctx(info: ValidationInfo) -> Context:
    ctx = info.context
    if not isinstance(ctx, Context):
        raise ValueError("validation needs a protocol Context")
    return ctx


@dataclass(frozen=True)
class Rule:
    """A rule on one value: `test`, an expression of {v} (the value) and c (the Context), and the schema's message
    when it fails (with "outside" in it a `range` rejection, else `schema`). The dict check and the layout readers
    put the test inline; ok(v, c) is it as a function."""

    test: str
    says: Callable[[Any, Context], str]
    ok: Callable[[Any, Context], bool] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ok", _all_of("v, c", [self.on("v")]))

    def on(self, value: str) -> str:
        return f"({self.test.format(v=value)})"

    def check(self, v: Any, c: Context) -> None:
        if not self.ok(v, c):
            raise ValueError(self.says(v, c))


def _compiled(source: str, names: dict | None = None) -> Callable:
    """The function `source` defines: rules inline, one call rather than one each (docs/BENCHMARKS.md, "Codec cost
    per message")."""
    namespace = {**globals(), **(names or {})}
    exec(source, namespace)  # noqa: S102
    return namespace[source[4:source.index("(")]]


def _reads(fields: tuple[str, ...]) -> str:  # statements: m_<field> = m[<field>]
    return "".join(f"    m_{name} = m[{name!r}]\n" for name in fields)


def _all_of(params: str, tests: list[str], bind: tuple[str, ...] = ()) -> Callable:
    """The conjunction of the tests as a function of params (and of m, the fields in bind read as m_<field>)."""
    return _compiled(f"def all_of({params}):\n{_reads(bind)}    return {' and '.join(tests) or 'True'}\n")


def _fields_in(expr: str) -> tuple[str, ...]:  # the fields m_<field> expr reads
    return tuple(dict.fromkeys(re.findall(r"\bm_(\w+)", expr)))


# NaN fails every comparison, and an infinite lag or ts is outside its bounds: they need no test of finiteness.
T = Rule("1 <= {v} <= c.iterations", lambda v, c: f"t = {v} outside 1..T")
H = Rule("-1 <= {v} < c.horizon", lambda v, c: f"h = {v} outside -1..H-1")
LAG = Rule("0.0 <= {v} <= 3600.0", lambda v, c: f"lag = {v!r:.20} outside 0..3600")
TS = Rule("0.0 <= {v} <= TS_MAX", lambda v, c: f"ts = {v!r:.20} outside 0..{TS_MAX:g}")
TO_ME = Rule("{v} == c.me", lambda v, c: f"dst {v} is not this agent ({c.me})")
RELAY_ROUND = Rule("0 <= {v} < c.schedule.relay_rounds",
                   lambda v, c: f"relay round {v} outside 0..{c.schedule.relay_rounds - 1}")
ROUND = Rule("0 <= {v} < c.schedule.consensus_rounds",
             lambda v, c: f"round {v} outside 0..{c.schedule.consensus_rounds - 1}")
CONSENSUS = Rule("{v} == c.schedule.consensus_phase",
                 lambda v, c: f"phase {v} is not this run's consensus ({c.schedule.consensus_phase})")
WEIGHT = Rule("type({v}) is float and 0.0 < {v} < math.inf", lambda v, c: "a positive finite float")  # ratio's
_F64 = np.dtype(np.float64)


# The arrays' rules: in a Context c, _array's dtype, shape, finite (every value) and upper (every value below it);
# Context.arrays holds them by name.
_ARRAYS = {
    "actions": lambda c: (c.schedule.action_dtype, (c.episodes,), False, c.n_actions),
    "states": lambda c: (c.schedule.state_dtype, (c.episodes,), False, c.n_states),
    "rewards": lambda c: (_F64, (c.episodes, c.n_objectives), True, None),
    "traj_states": lambda c: (c.schedule.state_dtype, (c.episodes, c.horizon), False, c.n_states),
    "traj_rewards": lambda c: (_F64, (c.critic_episodes, c.horizon, c.n_objectives), True, None),
}


def _array(x: Any, what: str, dtype: np.dtype, shape: tuple[int, ...], finite: bool = False,
           upper: int | None = None) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{what} must be an array")
    if x.dtype != dtype:
        raise ValueError(f"{what} must have dtype {dtype}, got {x.dtype}")
    if x.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {x.shape}")
    if finite and not (_finite((x if x.ndim == 1 else x.ravel()).tolist()) if x.size <= 64 else np.isfinite(x).all()):
        raise ValueError(f"{what} has non-finite values")
    if upper is not None and x.size:
        # uint8 (states and actions of up to 256): what is left of the bytes without those below upper, no numpy
        if (upper < 256 and x.tobytes().translate(None, _BELOW[upper])) if x.dtype is _U8 else int(x.max()) >= upper:
            raise ValueError(f"{what} has values >= {upper}")
        if x.dtype.kind == "i" and int(x.min()) < 0:
            raise ValueError(f"{what} has negative values")
    return x


def _finite(values) -> bool:
    """Every float finite: a finite sum has no inf or NaN in it; only one that overflows needs a test of each."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


_U8 = np.dtype(np.uint8)
_BELOW = [bytes(range(n)) for n in range(256)]


@dataclass(frozen=True)
class F:
    """A field: its name, the schema's (strict) type, whose exact types the dict check takes (no bool for int), and a
    Rule of its value alone (a field validator, reported even when another field is missing)."""

    name: str
    type: Any
    rule: Rule | None = None
    default: Any = ...  # ...: required
    doc: str | None = None
    last: bool = False  # on the wire after every field without it (nb: the part that differs per destination; act:
    # the actions, after the ints _layout_act reads)


_ENVELOPE = (F("v", Literal[PROTOCOL_VERSION]), F("run", str), F("src", int), F("t", int, T))


@dataclass(frozen=True)
class On:
    """A kind rule: field `name` by `rule` once the message has every field, if `when` (an expression of c and the
    fields as m_<field>) holds."""

    name: str
    rule: Rule
    when: str = "True"
    applies: Callable[[dict, Context], bool] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "applies", _all_of("m, c", [f"({self.when})"], _fields_in(self.when)))

    def __call__(self, m: dict, c: Context) -> None:
        if self.applies(m, c):
            self.rule.check(m[self.name], c)

    def on(self, value: str) -> str:
        return f"(not ({self.when}) or {self.rule.on(value)})" if self.when != "True" else self.rule.on(value)


def _array_rule(name: str, spec: str, s0: str | None = None) -> Callable[[dict, Context], None]:
    """The kind rule of array field `name` (rule: _ARRAYS); s0: what it carries, which h = -1 carries not (None)."""
    def rule(m: dict, c: Context) -> None:
        x = m[name]
        if s0 is not None and m["h"] < 0:
            if x is not None:
                raise ValueError(f"h = -1 carries no {s0}")
        else:
            _array(x, name, *c.arrays[spec])
    return rule


def _body(m: dict, c: Context) -> None:
    """The body as its phase has it: a relay hop's, the trajectories the relay plan routes over this link; the
    consensus's, the schedule's declaration of its fields."""
    body = m["body"]
    if body is not None:
        if m["phase"] == PHASE_RELAY:
            sch = c.schedule
            _relay_body(body, c, sch.relay_expect.get((m["src"], m["rnd"] // sch.relay_repeats), frozenset()))
        else:
            _consensus_body(body, c)


def _relay_body(body: dict, c: Context, allowed: frozenset[int]) -> None:
    if set(body) != {"traj", "have"} or not isinstance(body["traj"], dict):  # the state machine reads both
        raise ValueError("relay body must be {'traj': {j: {'s', 'r'}}, 'have': [ids]}")
    for j, tr in body["traj"].items():
        if j not in allowed:
            raise ValueError(f"trajectory of agent {j!r:.20} may not come over this link in this round")
        if not isinstance(tr, dict) or set(tr) != {"s", "r"}:
            raise ValueError(f"trajectory of {j} must be {{'s', 'r'}}")
        _array(tr["s"], f"traj[{j}].s", *c.arrays["traj_states"])
        _array(tr["r"], f"traj[{j}].r", *c.arrays["traj_rewards"])
    have = body["have"]
    if (not isinstance(have, list) or len(have) > c.n_agents
            or not all(type(x) is int and 0 <= x < c.n_agents for x in have)):
        raise ValueError("have must be a list of agent ids")


def _consensus_body(body: dict, c: Context) -> None:
    """The body's fields as the schedule declares them (Context.body_fields)."""
    if body.keys() != c.body_names:
        raise ValueError(f"{c.schedule.consensus_protocol} {c.schedule.consensus_phase} body must be "
                         f"{{{', '.join(repr(name) for name, _ in c.body_fields)}}}")
    for name, shape in c.body_fields:
        x = body[name]
        if shape is None:
            if not WEIGHT.ok(x, c):
                raise ValueError(f"{name} must be {WEIGHT.says(x, c)}")
        else:
            _array(x, name, _F64, shape, finite=True)


# a fixed width on the wire, by its struct code -> the msgpack marker before the value: uint 32, float 64
_MARKERS = {"I": b"\xce", "d": b"\xcb"}


@dataclass
class Kind:
    """A message kind: its fields in the schema's order (pydantic reports the first failing field in it, decode names
    that one's reason), its rules on the whole message in order (raising ValueError with the schema's message), and
    fast: which valid messages the dict check takes (an expression of m_<field> and c; the others: the schema)."""

    name: str
    doc: str
    fields: tuple[F, ...]
    rules: tuple[Callable[[dict, Context], None], ...]
    fast: str = "True"
    fixed: dict[str, str] = field(default_factory=dict)  # field -> its fixed width on the wire (_MARKERS); the others
    # as msgpack packs them (ints of the smallest width)
    model: type[_Envelope] = field(init=False)
    wire: tuple[str, ...] = field(init=False)  # the keys in the order the encoders write them: v, kind, then the rest

    def __post_init__(self) -> None:
        rest = [f.name for f in self.fields if f.name not in ("v", "kind") and not f.last]
        self.wire = ("v", "kind", *rest, *(f.name for f in self.fields if f.last))
        if not self.fixed.keys() <= set(self.wire) or not set(self.fixed.values()) <= _MARKERS.keys():
            raise ValueError(f"{self.name}: fixed widths {self.fixed} of no field or of no width of _MARKERS")


class _Envelope(BaseModel):
    """The schemas' base (_schema builds each from its Kind): strict, no extra fields, frozen."""

    model_config = ConfigDict(extra="forbid", strict=True, arbitrary_types_allowed=True, frozen=True)


_RELAY = f"m_phase == {PHASE_RELAY!r}"
NB = Kind("nb", """One round of one phase from agent src to its neighbour dst.

    body None: "nothing for you this round" (the state machine sent dst no payload). Every agent sends
    every neighbour one message per round, so a receiver always knows whom to wait for. Payloads:
      relay             {"traj": {j: {"s": states (E, H), "r": rewards (critic E, H, M)}}, "have": [ids]}
      alg2 / gram       schedule.consensus_fields: metropolis {"y": V} / {"G": V}; ratio {"sy": V, "sz": float > 0}
                        (V = schedule.consensus_shape(M): (M,) / (M, M), with lambda_consensus (2M,) / (M + 1, M))
    """, (*_ENVELOPE, F("kind", Literal["nb"]), F("dst", int, last=True), F("phase", Literal[PHASES]), F("rnd", int),
          F("body", dict | None, last=True),
          F("lag", float, LAG, 0.0, "Seconds the sender's previous round stayed open waiting for messages that did "
            "not come: a receiver's adaptive deadline subtracts it from the measured arrival time, so one agent's "
            "wait does not inflate its neighbours' deadlines (agent_node.agent_host.RoundScheduler)."),
          F("ts", float, TS, 0.0, "The sender's clock when it sent the message (seconds, any origin): the receiver's "
            "arrival time minus it is the link's one-way delay up to a constant offset, whose changes tell a link "
            "that got slower from a sender that waited (agent_node.adaptive.RetransmitTimer.late).")),
          (On("dst", TO_ME), On("rnd", RELAY_ROUND, _RELAY), On("phase", CONSENSUS, f"not {_RELAY}"),
           On("rnd", ROUND, f"not {_RELAY}"), _body),
          fast=f"not {_RELAY}",  # a relay round (large, rare): the schema
          fixed={"t": "I", "rnd": "I", "lag": "d", "ts": "d"})  # the layout's (_NbLayout), one struct call
ACT = Kind("act", "Agent src's actions for step h of iteration t (h = -1: ask for s_0, no actions).",
           (*_ENVELOPE, F("kind", Literal["act"]), F("h", int), F("a", Any, last=True)),
           (On("h", H), _array_rule("a", "actions", "actions")))
OBS = Kind("obs", "The env server's reply to agent dst for step h: own next local states and rewards.",
           (*_ENVELOPE, F("kind", Literal["obs"]), F("dst", int), F("h", int), F("s", Any), F("r", Any)),
           (On("dst", TO_ME), On("h", H), _array_rule("s", "states"), _array_rule("r", "rewards", "rewards")))
KINDS = {k.name: k for k in (NB, ACT, OBS)}


def _schema(kind: Kind, name: str) -> type[_Envelope]:
    """The pydantic model of a kind: its fields, each F's rule as a field validator, the kind's rules after."""
    def field_rule(cls, v: Any, info: ValidationInfo) -> Any:
        by_name[info.field_name].rule.check(v, _ctx(info))
        return v

    def kind_rules(self, info: ValidationInfo) -> _Envelope:
        for rule in kind.rules:
            rule(self.__dict__, _ctx(info))
        return self

    by_name = {f.name: f for f in kind.fields}
    validators = {"kind_rules": model_validator(mode="after")(kind_rules)}
    ruled = [f.name for f in kind.fields if f.rule is not None]
    if ruled:
        validators["field_rules"] = field_validator(*ruled)(field_rule)
    kind.model = pydantic.create_model(name, __base__=_Envelope, __module__=__name__, __doc__=kind.doc,
                                       __validators__=validators, **{f.name: (f.type, pydantic.Field(
                                           f.default, description=f.doc)) for f in kind.fields})
    return kind.model


NeighbourMsg = _schema(NB, "NeighbourMsg")
ActMsg = _schema(ACT, "ActMsg")
ObsMsg = _schema(OBS, "ObsMsg")
SCHEMAS: dict[str, type[_Envelope]] = {name: k.model for name, k in KINDS.items()}


# ----------------------------------------------------------------------------- the dict check of decode
# The messages of a run's schedule, checked by their kind's declaration without pydantic's machinery (most of a small
# message's decode; docs/BENCHMARKS.md, "Codec cost per message"). It takes a subset of what the schema takes: the
# exact field set and types, every rule; it gives the schema's model, or None for anything else (a relay round, a
# missing `lag`, anything invalid), which the schema then rejects by reason. tests/test_zenoh_wire.py: both agree.
def _exact(tp: Any) -> tuple[tuple[type, ...] | None, frozenset | None]:
    """The types the dict check takes for the schema's type tp (None: any), and a Literal's values."""
    if tp is Any:
        return None, None
    if get_origin(tp) is Literal:
        return tuple({type(x) for x in get_args(tp)}), frozenset(get_args(tp))
    if isinstance(tp, types.UnionType):
        return get_args(tp), None
    return (tp,), None


def _dict_check(kind: Kind) -> Callable[[dict, Context], _Envelope | None]:
    """The dict check of a kind (_FAST). decode calls it once it has compared v, run and kind (their types too)."""
    names, model = frozenset(f.name for f in kind.fields), kind.model
    on = [r for r in kind.rules if isinstance(r, On)]  # inline; the other rules called, ValueError: None
    rules = tuple(r for r in kind.rules if not isinstance(r, On))
    tests, objects = [], {}  # every field's type and rules as one expression of m and c; the objects it names
    for k, f in enumerate(kind.fields):
        if f.name in ("v", "run", "kind"):
            continue
        exact, values = _exact(f.type)
        v = f"m_{f.name}"
        if exact is not None:
            objects[f"_t{k}"] = exact[0] if len(exact) == 1 else exact
            tests.append(f"type({v}) is _t{k}" if len(exact) == 1 else f"type({v}) in _t{k}")
        if values is not None:
            objects[f"_v{k}"] = values
            tests.append(f"{v} in _v{k}")
        ruled = [r for r in on if r.name == f.name] + ([f.rule] if f.rule is not None else [])
        assert not ruled or (exact is not None and len(exact) == 1), "a rule on a field of one type"
        tests += [rule.on(v) for rule in ruled]
    bound = tuple(f.name for f in kind.fields if f.name not in ("v", "run", "kind"))
    objects.update({f"_r{k}": rule for k, rule in enumerate(rules)}, _names=names, _cls=model)
    return _compiled(
        f"def fast(m, c):\n    if m.keys() != _names:\n        return None\n{_reads(bound)}"
        f"    if not ({' and '.join([*tests, f'({kind.fast})'])}):\n        return None\n"
        "    try:\n" + "".join(f"        _r{k}(m, c)\n" for k in range(len(rules))) + "        pass\n"
        "    except ValueError:\n        return None\n    return _model(_cls, m)\n", objects)


def _model(cls: type[_Envelope], obj: dict) -> _Envelope:
    """What cls.model_validate(obj) gives for an obj (just decoded, owned by nobody else) whose keys are the fields
    of cls and that has been checked against every rule: cls.model_construct, less its overhead (the slots set
    through their descriptors)."""
    m = _new(cls)
    _setattr(m, "__dict__", obj)
    _set_fields(m, _ALL_FIELDS[cls])
    _set_extra(m, None)
    _set_private(m, None)
    return m


_new, _setattr = object.__new__, object.__setattr__
_set_fields, _set_extra, _set_private = (BaseModel.__dict__[k].__set__ for k in (
    "__pydantic_fields_set__", "__pydantic_extra__", "__pydantic_private__"))
# Every field is set in a message decode builds: one set per class, shared by its messages (frozen models, so
# pydantic never adds to it; model_copy copies it before an update).
_ALL_FIELDS = {k.model: set(k.model.model_fields) for k in KINDS.values()}
_FAST = {name: _dict_check(k) for name, k in KINDS.items()}

# ----------------------------------------------------------------------------- a kind's layout on the wire
# A msgpack map is its entries one after the other: a message is the map's head (its size), then each field's packed
# key and value in its kind's key order (Kind.wire). _pieces lays a message out in that order, with the values an
# encoder knows ahead packed (the envelope's constants, the run and sender, an nb message's phase, a destination)
# and the others named. The encoders are generated from it once, at import (as the dict check is), and write per
# message the values between its constant bytes, held in caches _pieces fills; the fixed-layout readers take their
# constant bytes and the places of the values from the same _pieces. So both follow the declared order, by
# construction, and cannot drift apart.
def _packb(x) -> bytes:
    """wire.pack for plain values and ext-encoded arrays (no numpy left inside): the same bytes."""
    return msgpack.packb(x, use_bin_type=True)


def _pieces(kind: Kind, known: dict[str, Any], part: str = "all") -> list[bytes | str]:
    """A message of kind in Kind.wire order: bytes for the map's head, the keys and the values known (the envelope's
    v and kind always), a field's name where its value goes (after its marker if kind.fixed gives it a fixed width);
    consecutive bytes joined. part: "all", or "common" (the fields without F.last, with the map's head) or "last"
    (those with it: nb's part per destination)."""
    last = {f.name for f in kind.fields if f.last}
    known = {"v": PROTOCOL_VERSION, "kind": kind.name, **known}
    out: list[bytes | str] = [bytes([0x80 | len(kind.wire)])] if part != "last" else []
    for name in kind.wire:
        if part == "all" or (name in last) == (part == "last"):
            out.append(_packb(name))
            if name in known:
                out.append(_packb(known[name]))
            elif name in kind.fixed:
                out += [_MARKERS[kind.fixed[name]], name]
            else:
                out.append(name)
    return _joined(out)


def _joined(pieces) -> list:
    out: list = []
    for p in pieces:
        if type(p) is bytes and out and type(out[-1]) is bytes:
            out[-1] += p
        else:
            out.append(p)
    return out


def _format(pieces: list, codes: dict[str, str]) -> str:
    """The struct format of pieces: bytes as themselves (`s`), a name by its code, an int as that many bytes
    skipped."""
    return ">" + "".join(f"{len(p)}s" if type(p) is bytes else f"{p}x" if type(p) is int else codes[p] for p in pieces)


def _getter(indices: list[int]) -> Callable[[tuple], tuple]:  # the items at indices, as a tuple
    return operator.itemgetter(*indices) if len(indices) > 1 else lambda v, i=indices[0]: (v[i],)


# ----------------------------------------------------------------------------- the consensus round's fixed layout
# encode_nb_many writes every neighbour message in one layout of the msgpack map: the keys in NB.wire order, the
# fields of NB.fixed at their fixed widths (t and rnd uint32, lag and ts float64), a body as the schema declares it
# (schedule.consensus_fields: the array's ext value, then a ratio weight's float64). Any msgpack decoder reads it as
# the same map, so every rule and the schema path stay as they are; a receiver that knows the layout of a sender's
# consensus messages (run, sender, receiver, phase and body shape fixed) takes t, rnd, lag, ts, the array and the
# weight at their offsets in one struct call, compares the constant bytes between them, and checks the values by the
# kind's declared rules (_NB_READ_OK). Anything else (another layout, a relay round, a value outside a rule) goes the
# general way: msgpack, then the dict check or the schema, which gives the rejection reason. The cost of both paths:
# docs/BENCHMARKS.md, "Codec cost per message".


@dataclass(frozen=True)
class _NbLayout:
    """The byte layout of src's consensus messages to me: constant parts and the struct that reads the values."""

    body: struct.Struct  # the constant parts and the values with a body; the array's bytes skipped (read in place)
    empty: struct.Struct  # the same for body None
    consts: tuple[bytes, ...]  # the constant parts with a body
    consts_of: Callable[[tuple], tuple]  # those of what body unpacks
    empty_consts: tuple[bytes, ...]  # the constant parts with body None
    empty_consts_of: Callable[[tuple], tuple]  # those of what empty unpacks
    at: dict[str, int]  # where the values are in what body unpacks (t, rnd, lag, ts, a ratio body's weight: _WEIGHT)
    empty_at: dict[str, int]  # in what empty unpacks
    array_at: int  # offset of the array's raw bytes in a message with a body
    array: struct.Struct  # its values, native float64 (the layout is that of a native float64 array, as decoded)
    count: int
    shape: tuple[int, ...]
    array_key: str
    float_key: str | None  # a ratio body's weight


_WEIGHT = "body's weight"  # its name in a layout's pieces (no field's)


def _nb_layout(run: str, src: int, dst: int, phase: str, fields: tuple, kind: Kind = NB) -> _NbLayout:
    """fields: the schedule's consensus_fields, an array and optionally a positive float (ValueError otherwise)."""
    (array_key, shape), *rest = fields
    float_key = rest[0][0] if rest else None
    if shape is None or len(rest) > 1 or (rest and rest[0][1] is not None):
        raise ValueError(f"no fixed layout for a body of {fields}")
    # the encoder's own pieces (encode_nb_many's: _nb_common, _nb_last, _pack_body), so the two cannot drift apart
    n = int(np.prod(shape))
    zeros = wire.pack_array(np.zeros(shape))
    ext_head = zeros[:len(zeros) - 8 * n]
    if float_key is not None:
        head, _, tail = _array_float_parts(array_key, float_key)
        body = [head + ext_head, 8 * n, tail, _WEIGHT]
    else:
        body = [b"\x81" + _packb(array_key) + ext_head, 8 * n]
    common, last = _nb_common(kind, run, src, phase), _nb_last(kind, dst)
    full = _joined([*common, *(q for p in last for q in (body if p == "body" else (p,)))])
    empty = _joined([*common, *(_NIL if p == "body" else p for p in last)])
    codes = {**kind.fixed, _WEIGHT: "d"}
    (st, consts, consts_of, at, array_at), (est, econsts, econsts_of, eat, _) = (_reading(full, codes),
                                                                                  _reading(empty, codes))
    return _NbLayout(st, est, consts, consts_of, econsts, econsts_of, at, eat, array_at, struct.Struct(f"={n}d"), n,
                     shape, array_key, float_key)


def _reading(pieces: list, codes: dict[str, str]) -> tuple:
    """The struct that reads a message laid out as pieces (bytes compared, names read by their codes, an int skipped),
    its constant bytes, their getter from what it unpacks, the names' places in that, the offset of the skipped
    bytes."""
    at, consts, skip_at, k = {}, [], None, 0
    for i, p in enumerate(pieces):
        if type(p) is int:
            skip_at = struct.calcsize(_format(pieces[:i], codes))
            continue
        if type(p) is bytes:
            consts.append(k)
        else:
            at[p] = k
        k += 1
    return (struct.Struct(_format(pieces, codes)), tuple(p for p in pieces if type(p) is bytes), _getter(consts), at,
            skip_at)


# the rules of the values the layout reads (w: a ratio body's weight; 1.0, which passes, without one)
_NB_READ_OK = _all_of("t, rnd, lag, ts, w, c", [T.on("t"), ROUND.on("rnd"), LAG.on("lag"), TS.on("ts"), WEIGHT.on("w")])


def _nb_reader(kind: Kind = NB) -> Callable[[bytes, Context, int], NeighbourMsg | None]:
    """_layout_nb for kind's layout: where the values are in what its structs unpack is the same in every layout of
    the kind (a sample's: the run, the sender, the phase and the body's shape change the constant bytes, not their
    places)."""
    ratio, metropolis = (_nb_layout("", 0, 0, "", fields, kind) for fields in ((("x", (1,)), ("w", None)),
                                                                              (("x", (1,)),)))
    read = ("t", "rnd", "lag", "ts")
    places = [tuple(at[k] for k in read) for at in (ratio.at, metropolis.at, ratio.empty_at)]
    if places.count(places[0]) != len(places):
        raise ValueError(f"the values of the nb layout of {kind.wire} are not in the same places with every body")
    (i_t, i_rnd, i_lag, i_ts), i_w = places[0], ratio.at[_WEIGHT]

    def _layout_nb(data: bytes, c: Context, src: int) -> NeighbourMsg | None:
        """The model of a consensus message from src in the fixed layout that passes every rule, else None (then the
        general way decides, and names the rejection). decode has checked the size."""
        sch = c.schedule
        lay = c.nb_layouts.get(src)
        if lay is None:
            if not 0 <= src < c.n_agents:
                return None
            lay = c.nb_layouts[src] = _nb_layout(c.run, src, c.me, sch.consensus_phase, c.body_fields, kind)
        n = len(data)
        if n == lay.body.size:
            v = lay.body.unpack_from(data)
            if lay.consts_of(v) != lay.consts:
                return None
            values = lay.array.unpack_from(data, lay.array_at)
            if not _finite(values):
                return None
            arr = np.array(values, _F64)  # (from the values read: fewer numpy calls than a copy of the bytes)
            if len(lay.shape) > 1:
                arr = arr.reshape(lay.shape)
            if lay.float_key is not None:
                w = v[i_w]
                body = {lay.array_key: arr, lay.float_key: w}
            else:
                w, body = 1.0, {lay.array_key: arr}
        elif n == lay.empty.size:
            v = lay.empty.unpack_from(data)
            if lay.empty_consts_of(v) != lay.empty_consts:
                return None
            w, body = 1.0, None
        else:
            return None
        t, rnd, lag, ts = v[i_t], v[i_rnd], v[i_lag], v[i_ts]
        if not _NB_READ_OK(t, rnd, lag, ts, w, c):
            return None
        return _model(NeighbourMsg, {"v": PROTOCOL_VERSION, "kind": "nb", "run": c.run, "src": src, "t": t,
                                     "phase": sch.consensus_phase, "rnd": rnd, "lag": lag, "ts": ts, "dst": c.me,
                                     "body": body})

    return _layout_nb


# ----------------------------------------------------------------------------- an act message's layout
# encode_act writes a sender's act messages as the same bytes but for t's and h's values (msgpack ints of the
# smallest width) and the actions' raw bytes. decode's fast way for an act message from the sender its key names
# (_layout_act) compares the constant parts (_pieces: the same as the encoder's), reads the ints in their order on
# the wire and the array in place, and checks them by the declared rules; anything else (another layout, a value
# outside a rule) goes the general way, which names the rejection.
@dataclass(frozen=True)
class _ActLayout:
    head: bytes  # the message up to the first int's value (the map's head, v, kind, run, src, ..., its key)
    mid: bytes  # the bytes between the two ints' values (t's and h's, in their order on the wire)
    tail: bytes  # the bytes between the second int's value and the actions' (the key "a")
    array_head: bytes  # the actions' ext value up to their raw bytes (dtype, shape (E,))
    dtype: np.dtype
    count: int  # E
    nbytes: int
    actions: tuple  # the actions' rule (Context.arrays)


def _act_order(pieces: list) -> list[str]:
    """The values of an act message laid out as pieces, in their order; ValueError for a layout _layout_act does not
    read (it reads two ints, t and h in either order, then the actions, last)."""
    names = pieces[1::2]
    if names[-1:] != ["a"] or sorted(names[:-1]) != ["h", "t"] or not all(type(p) is bytes for p in pieces[::2]):
        raise ValueError(f"no act layout reader for the order {names}")
    return names


def _act_layout(c: Context, src: int, kind: Kind = ACT) -> _ActLayout:
    dtype = c.schedule.action_dtype
    zeros = np.zeros(c.episodes, dtype)
    packed = wire.pack_array(zeros)
    pieces = _pieces(kind, {"run": c.run, "src": src})
    _act_order(pieces)
    return _ActLayout(pieces[0], pieces[2], pieces[4], packed[:len(packed) - zeros.nbytes], dtype, c.episodes,
                      zeros.nbytes, c.arrays["actions"])


_UINT_WIDTH = {0xcc: 1, 0xcd: 2, 0xce: 4}  # msgpack's uint 8 / 16 / 32 markers


def _msgpack_int(data: bytes, i: int) -> tuple[int, int]:
    """The msgpack int at data[i] in the encodings msgpack writes for -32..2**32-1 (fixints, uint 8/16/32) and the
    index after it; ValueError for anything else."""
    b = data[i]
    if b < 0x80:
        return b, i + 1
    if b >= 0xe0:
        return b - 0x100, i + 1
    n = _UINT_WIDTH.get(b)
    if n is None or i + 1 + n > len(data):
        raise ValueError("not an int of the layout")
    return int.from_bytes(data[i + 1:i + 1 + n], "big"), i + 1 + n


_ACT_READ_OK = _all_of("t, h, c", [T.on("t"), H.on("h")])  # (the actions': _ARRAYS)


def _act_reader(kind: Kind = ACT) -> Callable[[bytes, Context, int], ActMsg | None]:
    """_layout_act for kind's layout (t or h first, as its order has them)."""
    t_first = _act_order(_pieces(kind, {"run": "", "src": 0}))[0] == "t"

    def _layout_act(data: bytes, c: Context, src: int) -> ActMsg | None:
        """The model of an act message from src in encode_act's layout that passes every rule, else None (then the
        general way decides, and names the rejection). decode has checked the size."""
        lay = c.act_layouts.get(src)
        if lay is None:
            if not 0 <= src < c.n_agents:
                return None
            lay = c.act_layouts[src] = _act_layout(c, src, kind)
        if not data.startswith(lay.head):
            return None
        try:
            x, i = _msgpack_int(data, len(lay.head))
            if not data.startswith(lay.mid, i):
                return None
            y, i = _msgpack_int(data, i + len(lay.mid))
        except (ValueError, IndexError):
            return None
        if t_first:
            t, h = x, y
        else:
            t, h = y, x
        if not (_ACT_READ_OK(t, h, c) and data.startswith(lay.tail, i)):
            return None
        i += len(lay.tail)
        if h < 0:
            if len(data) != i + 1 or data[i] != 0xc0:
                return None
            a = None
        else:
            if len(data) != i + len(lay.array_head) + lay.nbytes or not data.startswith(lay.array_head, i):
                return None
            a = np.frombuffer(data, lay.dtype, lay.count, i + len(lay.array_head)).copy()
            try:
                _array(a, "a", *lay.actions)
            except ValueError:
                return None
        return _model(ActMsg, {"v": PROTOCOL_VERSION, "kind": "act", "run": c.run, "src": src, "t": t, "h": h,
                               "a": a})

    return _layout_act


class Rejected(Exception):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _shown(x) -> str:
    """A peer's value in a rejection: a scalar's repr (at most 40 characters), else its type. repr of a container
    is built whole before it is cut, and msgpack nests up to 1024 levels, past Python 3.11's recursion limit."""
    if x is None or type(x) in (bool, int, float):
        return repr(x)[:40]
    if type(x) in (str, bytes):
        return repr(x[:40])[:40]
    return type(x).__name__


def decode(data: bytes, kind: str, ctx: Context, src: int | None = None) -> _Envelope:
    """bytes -> validated message of `kind`, or raise Rejected(reason). Never raises anything else. The only way
    in: every receiver calls it.

    src: the sender the key names. A message of that sender in its kind's fixed layout (an nb consensus round, an
    act) is read at its offsets (_LAYOUTS); anything else goes the general way (msgpack, _FAST or the schema), which
    names the rejection."""
    if len(data) > ctx.max_bytes:
        raise Rejected("oversized", f"{len(data)} bytes")
    if src is not None:
        layout = _LAYOUTS.get(kind)
        if layout is not None:
            try:
                msg = layout(data, ctx, src)
            except Exception:  # noqa: BLE001 - anything odd: the general path decides
                msg = None
            if msg is not None:
                return msg
    return _decode_general(data, kind, ctx)


def _decode_general(data: bytes, kind: str, ctx: Context) -> _Envelope:
    """decode without the fixed layouts (size checked)."""
    try:
        obj = wire.unpack(data, max_arrays=ctx.max_arrays)
    except wire.TooManyArrays as e:
        raise Rejected("oversized", str(e)) from None
    except Exception as e:  # noqa: BLE001 - any decoding failure is a rejection
        raise Rejected("not_msgpack", type(e).__name__) from None
    if not isinstance(obj, dict):
        raise Rejected("schema", "not a map")
    # the types first: `!=` on an array (wire's ext type, anywhere in the map) is an array, whose truth value raises
    v, run, k = obj.get("v"), obj.get("run"), obj.get("kind")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise Rejected("version", _shown(v))
    if type(run) is not str or run != ctx.run:
        raise Rejected("run_id", _shown(run))
    if type(k) is not str or k != kind:
        raise Rejected("schema", f"kind {_shown(k)} on a {kind} key")
    try:
        msg = _FAST[kind](obj, ctx)
    except Exception:  # noqa: BLE001 - an odd value the fast check did not foresee: the schema decides
        msg = None
    if msg is not None:
        return msg
    try:
        return SCHEMAS[kind].model_validate(obj, context=ctx)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        raise Rejected("range" if "outside" in first["msg"] else "schema", f"{loc}: {first['msg']}"[:200]) from None
    except Exception as e:  # noqa: BLE001 - e.g. a comparison on an odd object inside a validator
        raise Rejected("schema", type(e).__name__) from None


# ----------------------------------------------------------------------------- encoders
# Generated at import from each kind's layout (_pieces, Kind.wire order): per message, the values between constant
# bytes held in a cache filled by _pieces, one struct call for nb's fixed widths, concatenation.
def encode_nb(run: str, src: int, dst: int, t: int, phase: str, rnd: int, body: dict | None,
              lag: float = 0.0, ts: float = 0.0) -> bytes:
    return encode_nb_many(run, src, t, phase, rnd, {dst: body}, lag, ts)[dst]


def _nb_common(kind: Kind, run: str, src: int, phase: str) -> list[bytes | str]:
    """An nb message up to its part per destination (_pieces): run, src and phase known, the others named."""
    return _pieces(kind, {"run": run, "src": src, "phase": phase}, "common")


def _nb_last(kind: Kind, dst: int) -> list[bytes | str]:
    """An nb message's part per destination (_pieces): dst known, the body named."""
    return _pieces(kind, {"dst": dst}, "last")


# encode_nb_many's expression of the value of each field it writes per message (its argument of the field's name,
# or as here)
_NB_VALUES = {"t": "t", "rnd": "rnd", "lag": "float(lag)", "ts": "float(ts)"}


def _nb_encoder(kind: Kind = NB) -> Callable:
    """encode_nb_many for kind's layout: the part before the destination's (_nb_common) in one struct call, from the
    constant bytes of its run, sender and phase (packed once) and the fixed-width values; for each destination its
    part (_nb_last, packed once per destination) with the packed body in its place."""
    # which pieces are bytes is the same whatever the values: the layout's shape
    common, last = _nb_common(kind, "", 0, ""), _nb_last(kind, 0)
    named = [p for p in common if type(p) is str]
    if not set(named) <= kind.fixed.keys() & _NB_VALUES.keys() or [p for p in last if type(p) is str] != ["body"]:
        raise ValueError(f"no nb encoder for the key order {kind.wire} (the fixed widths {kind.fixed})")
    consts = iter(f"k{i}" for i in range(len(common)))
    args = [next(consts) if type(p) is bytes else _NB_VALUES[p] for p in common]
    dsts = iter(f"d{i}" for i in range(len(last)))
    tail = [next(dsts) if type(p) is bytes else "b" for p in last]
    wide = [p for p in named if kind.fixed[p] == "I"]
    parts: dict[tuple[str, int, str], tuple] = {}
    per_dst: dict[int, tuple[bytes, ...]] = {}

    def part(run: str, src: int, phase: str) -> tuple:
        pieces = _nb_common(kind, run, src, phase)
        got = (struct.Struct(_format(pieces, kind.fixed)), *(p for p in pieces if type(p) is bytes))
        if len(parts) < 4096:
            parts[(run, src, phase)] = got
        return got

    def dst_part(dst: int) -> tuple[bytes, ...]:
        got = tuple(p for p in _nb_last(kind, dst) if type(p) is bytes)
        if len(per_dst) < 4096:
            per_dst[dst] = got
        return got

    return _compiled(
        "def encode_nb_many(run: str, src: int, t: int, phase: str, rnd: int, bodies: dict[int, dict | None],\n"
        "                   lag: float = 0.0, ts: float = 0.0) -> dict[int, bytes]:\n"
        f"    if not ({' and '.join(f'0 <= {k} < {1 << 32}' for k in wide) or 'True'}):\n"
        f"        raise ValueError(f\"{', '.join(f'{k} = {{{k}}}' for k in wide)}: outside the uint32 of the "
        "layout\")\n"
        f"    fields, {', '.join(a for a, p in zip(args, common, strict=True) if type(p) is bytes)}, = "
        "_parts.get((run, src, phase)) or _part(run, src, phase)\n"
        f"    common = fields.pack({', '.join(args)})\n"
        "    packed = {}\n"
        "    out = {}\n"
        "    for dst, body in bodies.items():\n"
        "        b = packed.get(id(body))\n"
        "        if b is None:\n"
        "            b = packed[id(body)] = _pack_body(body)\n"
        f"        {', '.join(d for d in tail if d != 'b')}, = _per_dst.get(dst) or _dst_part(dst)\n"
        f"        out[dst] = common + {' + '.join(tail)}\n"
        "    return out\n", {"_parts": parts, "_part": part, "_per_dst": per_dst, "_dst_part": dst_part})


def _env_encoder(kind: Kind, signature: str, prelude: tuple[str, ...], key: str, known: dict[str, str],
                 values: dict[str, str]) -> Callable:
    """The encoder of an act or obs message for kind's layout (_pieces): the constant bytes between the values, packed
    once per cache key (an expression of the arguments: known's values, the expressions of the fields it packs
    ahead), and each other field's packed value, the expression values gives, after the prelude's statements."""
    if set(kind.wire) != {"v", "kind", *known, *values}:
        raise ValueError(f"{kind.name}: the encoder writes {sorted({*known, *values})}, the kind has {kind.wire}")
    layout = _pieces(kind, dict.fromkeys(known, 0))  # the layout's shape (the same whatever the values)
    consts = iter(f"k{i}" for i in range(len(layout)))
    args = [next(consts) if type(p) is bytes else values[p] for p in layout]
    cache: dict = {}

    def fill(key, known: dict[str, Any]) -> tuple[bytes, ...]:
        got = tuple(p for p in _pieces(kind, known) if type(p) is bytes)
        if len(cache) < 4096:
            cache[key] = got
        return got

    return _compiled(
        f"def {signature}:\n" + "".join(f"    {line}\n" for line in prelude)
        + f"    {', '.join(a for a, p in zip(args, layout, strict=True) if type(p) is bytes)}, = _cache.get({key}) or "
        f"_fill({key}, {{{', '.join(f'{k!r}: {e}' for k, e in known.items())}}})\n"
        f"    return {' + '.join(args)}\n", {"_cache": cache, "_fill": fill})


def _pack_body(body: dict | None) -> bytes:
    """wire.pack(body), the same bytes; a body {name: float64 array, name: float} (ratio consensus) without the
    general packer."""
    if type(body) is dict and len(body) == 2:
        k0, k1 = body
        x, w = body[k0], body[k1]
        if (type(x) is np.ndarray and x.dtype == _F64 and x.ndim and x.flags.c_contiguous and isinstance(w, float)
                and type(k0) is str and type(k1) is str):
            head, st, tail = _array_float_parts(k0, k1)
            return head + wire.pack_array(x) + st.pack(tail, w)
    return wire.pack(body)


def _array_float_parts(k0: str, k1: str) -> tuple[bytes, struct.Struct, bytes]:
    """The map {k0: array, k1: float64} up to the array's ext value; the struct that packs the key k1 with the
    float64 marker and the float; that key with its marker."""
    parts = _ARRAY_FLOAT_PARTS.get((k0, k1))
    if parts is None:
        tail = _packb(k1) + b"\xcb"
        parts = (b"\x82" + _packb(k0), struct.Struct(f">{len(tail)}sd"), tail)
        if len(_ARRAY_FLOAT_PARTS) < 64:
            _ARRAY_FLOAT_PARTS[(k0, k1)] = parts
    return parts


_ARRAY_FLOAT_PARTS: dict[tuple[str, str], tuple[bytes, struct.Struct, bytes]] = {}
_NIL = _packb(None)


def _act_encoder(kind: Kind = ACT) -> Callable:
    """encode_act for kind's layout: the run's and sender's bytes packed once, t and h as msgpack packs them."""
    return _env_encoder(
        kind, "encode_act(run: str, src: int, t: int, h: int, actions: np.ndarray | None, n_actions: int) -> bytes",
        ("src = int(src)",
         "a = _NIL if actions is None else wire.pack_array(np.asarray(actions).astype(action_dtype(n_actions)))"),
        "(run, src)", {"run": "run", "src": "src"}, {"t": "_packb(int(t))", "h": "_packb(int(h))", "a": "a"})


def _obs_encoder(kind: Kind = OBS) -> Callable:
    """encode_obs for kind's layout: the run's bytes packed once (the sender: the env server's)."""
    return _env_encoder(
        kind, "encode_obs(run: str, dst: int, t: int, h: int, states: np.ndarray, rewards: np.ndarray | None, "
        "n_states: int) -> bytes",
        ("s = wire.pack_array(np.asarray(states).astype(state_dtype(n_states)))",
         "r = _NIL if rewards is None else wire.pack_array(np.ascontiguousarray(rewards, dtype=np.float64))"),
        "run", {"run": "run", "src": "ENV_SENDER"},
        {"t": "_packb(int(t))", "dst": "_packb(int(dst))", "h": "_packb(int(h))", "s": "s", "r": "r"})


encode_nb_many = _nb_encoder()
encode_nb_many.__doc__ = """One neighbour message per destination, in the fixed layout (see _NbLayout); a body object
    shared by several destinations is packed once. Generated from NB's layout (_nb_encoder)."""
encode_act, encode_obs = _act_encoder(), _obs_encoder()
_layout_nb, _layout_act = _nb_reader(), _act_reader()
# kind -> its fixed-layout reader (data, ctx, the sender the key names) -> the model, or None: the general way
_LAYOUTS = {"nb": _layout_nb, "act": _layout_act}
