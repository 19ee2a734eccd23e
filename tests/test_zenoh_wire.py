"""Wire format, message schemas and the run-config file of the Zenoh runtime (no processes started)."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime import wire
from momarl.agent_node.runtime.config import UserError, build_graph_from_config, load_config
from momarl.agent_node.runtime.netmodels import Deadlines, NetworkConfig
from momarl.agent_node.runtime.runconfig import LOWLATENCY_MAX_BYTES, default_network, read_run_config, write_run_config
from momarl.agent_node.runtime.sessions import agent_session_config, env_session_config
from momarl.agent_node.runtime.sizes import largest_message_bound
from momarl.coordinator_free.graph import build_graph, khop
from momarl.coordinator_free.schedule import MessageSchedule, relay_expectations, relay_plan
from momarl.env_server.factory import build_env, env_spec_of

pytestmark = pytest.mark.zenoh

RUN = "testrun"


def _old_pack(obj) -> bytes:
    return msgpack.packb(obj, default=wire._default, use_bin_type=True)


@pytest.mark.parametrize("obj", [
    {"sy": np.arange(3.0), "sz": 0.25},
    {"traj": {np.int64(3): {"s": np.zeros((4, 5), np.uint8), "r": np.ones((2, 5, 3))}}, "have": [1, np.int32(2)]},
    (1, 2.5, "x", b"y", None, True, [np.float32(1.5), np.int16(-3)]),
    {"G": np.eye(3)[:, ::2]},  # not contiguous
    np.zeros((0, 3)),
])
def test_pack_is_byte_identical_to_the_default_hook(obj):
    assert wire.pack(obj) == _old_pack(obj)


def test_unpack_takes_at_most_max_arrays_arrays():
    data = wire.pack({"a": [np.arange(3)] * 4, "b": np.zeros((2, 2))})
    assert len(wire.unpack(data, max_arrays=5)["a"]) == 4
    with pytest.raises(wire.TooManyArrays):
        wire.unpack(data, max_arrays=4)
    assert wire.unpack(data)["b"].shape == (2, 2)  # no bound


def test_the_array_bound_covers_the_largest_relay_message():
    """An agent's relay message carries at most its kappa-hop neighbourhood's trajectories, two arrays each."""
    cfg, env, ctx = _ctx({"env": {"n_agents": 6, "graph": "complete"}, "params": {"kappa": 2}})
    traj = {"s": np.zeros((ctx.episodes, ctx.horizon), ctx.schedule.state_dtype),
            "r": np.zeros((ctx.critic_episodes, ctx.horizon, ctx.n_objectives))}
    largest = wire.pack({"traj": dict.fromkeys(range(6), traj), "have": list(range(6))})
    assert len(wire.unpack(largest, max_arrays=ctx.max_arrays)["traj"]) == 6
    assert ctx.max_arrays >= 2 * 6 + 2


def test_pack_still_refuses_object_arrays_and_unknown_types():
    for bad in (np.array([object()]), {"x": object()}):
        with pytest.raises(TypeError):
            wire.pack(bad)


ENVELOPE_KEYS = sorted(set(P.NeighbourMsg.model_fields) | set(P.ActMsg.model_fields) | set(P.ObsMsg.model_fields))


def _ctx(cfg_over=None, me=1):
    cfg = load_config(None, cfg_over or {"env": {"n_agents": 4}, "params": {"horizon": 3, "actor_episodes": 2,
                                                                          "critic_episodes": 2, "iterations": 5}})
    env = build_env(cfg.env)
    spec = env_spec_of(env)
    return cfg, env, P.make_context(cfg, spec, RUN, me, None, env.graph)


def _cons_body(cfg, m=3):
    shape = MessageSchedule.of(cfg.params, 2, 2).consensus_shape(m)  # (2M,) with lambda_consensus
    if cfg.params.consensus_protocol == "ratio":
        return {"sy": np.ones(shape), "sz": 0.5}
    return {"y": np.ones(shape)}


def test_valid_messages_decode_and_broken_ones_are_rejected_by_reason():
    cfg, env, ctx = _ctx()
    body = _cons_body(cfg)
    ok = P.encode_nb(RUN, 0, 1, 1, "alg2", 3, body)
    msg = P.decode(ok, "nb", ctx)
    assert msg.src == 0 and msg.rnd == 3
    assert P.decode(P.encode_nb(RUN, 0, 1, 1, "alg2", 3, None), "nb", ctx).body is None

    def reason(data, kind="nb"):
        with pytest.raises(P.Rejected) as e:
            P.decode(data, kind, ctx)
        return e.value.reason

    obj = wire.unpack(ok)
    assert reason(b"\xc1garbage") == "not_msgpack"
    assert reason(b"\x00" * (ctx.max_bytes + 1)) == "oversized"
    assert reason(wire.pack({**obj, "v": P.PROTOCOL_VERSION + 1})) == "version"
    assert reason(wire.pack({**obj, "run": "other"})) == "run_id"
    assert reason(wire.pack({**obj, "kind": "obs"})) == "schema"
    assert reason(wire.pack({**obj, "t": 0})) == "range"
    assert reason(wire.pack({**obj, "t": True})) == "schema"
    assert reason(wire.pack({**obj, "dst": 2})) == "schema"
    assert reason(wire.pack({**obj, "extra": 1})) == "schema"
    assert reason(wire.pack({**obj, "body": {k: (np.full(v.shape, np.nan) if isinstance(v, np.ndarray) else v)
                                             for k, v in body.items()}})) == "schema"
    assert reason(wire.pack({**obj, "phase": "gram"})) == "schema"
    # more arrays than any honest message holds (sizes.array_bound): refused before the rest is decoded
    many = wire.pack({**obj, "body": {"traj": {0: [np.zeros(0)] * (ctx.max_arrays + 1)}, "have": []}})
    assert len(many) <= ctx.max_bytes and reason(many) == "oversized"
    assert reason(wire.pack({**obj, "body": [np.zeros(0)] * ctx.max_arrays})) == "schema"  # decoded, then refused
    assert reason(wire.pack([1, 2])) == "schema"
    deep = b"\x91" * 1000 + b"\xc0"  # [[[...[None]...]]]: msgpack unpacks up to 1024 levels, and repr of it passes
    for key, why in (("v", "version"), ("run", "run_id"), ("kind", "schema")):  # Python 3.11's recursion limit
        entries = b"".join(wire.pack(k) + (deep if k == key else wire.pack(x)) for k, x in obj.items())
        assert reason(b"\xde" + len(obj).to_bytes(2, "big") + entries) == why
    # relay: only the agents the plan routes over this link in this hop
    e, h, m = cfg.params.episodes, cfg.params.horizon, 3
    traj = {"s": np.zeros((e, h), np.uint8), "r": np.zeros((cfg.params.critic_episodes, h, m))}
    assert P.decode(P.encode_nb(RUN, 0, 1, 1, "relay", 0, {"traj": {0: traj}, "have": [0]}), "nb", ctx)
    assert reason(P.encode_nb(RUN, 0, 1, 1, "relay", 0, {"traj": {2: traj}, "have": [0]})) == "schema"
    bad = {"s": np.full((e, h), 18, np.uint8), "r": traj["r"]}
    assert reason(P.encode_nb(RUN, 0, 1, 1, "relay", 0, {"traj": {0: bad}, "have": [0]})) == "schema"
    # the state machine reads both keys of a relay body: one without "have" would raise a KeyError in it
    assert reason(P.encode_nb(RUN, 0, 1, 1, "relay", 0, {"traj": {}})) == "schema"
    assert reason(P.encode_nb(RUN, 0, 1, 1, "relay", 0, {"traj": {0: traj}})) == "schema"
    # an array (wire's ext type) where the envelope has an int or a str: compared with `!=`, its truth value raised
    for field, why in (("v", "version"), ("run", "run_id"), ("kind", "schema")):
        for kind in ("nb", "act", "obs"):
            assert reason(wire.pack({**obj, field: np.zeros(2)}), kind) == why
    # obs and act
    obs = P.encode_obs(RUN, 1, 2, 0, np.zeros(e, np.int64), np.zeros((e, m)), 18)
    assert P.decode(obs, "obs", ctx).h == 0
    assert reason(P.encode_obs(RUN, 1, 2, -1, np.zeros(e, np.int64), np.zeros((e, m)), 18), "obs") == "schema"
    act = P.encode_act(RUN, 1, 2, 0, np.zeros(e, np.int64), 4)
    assert P.decode(act, "act", ctx).a.dtype == np.uint8
    assert reason(P.encode_act(RUN, 1, 2, 0, np.full(e, 7), 4), "act") == "schema"


_LEAVES = (st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(max_size=8)
           | st.builds(np.zeros, st.integers(0, 3))  # wire's ext arrays (`==` on one is an array)
           | st.sampled_from([P.PROTOCOL_VERSION, RUN, "nb", "act", "obs", "relay", "alg2"]))  # past the envelope
_VALUES = st.recursive(_LEAVES, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c,
                                                                                     max_size=5), max_leaves=20)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300) | st.builds(wire.pack, _VALUES)
       | st.builds(wire.pack, st.fixed_dictionaries({}, optional={k: _LEAVES | _VALUES for k in ENVELOPE_KEYS})))
def test_decode_never_raises_anything_but_rejected(data):
    """Any bytes, any msgpack value, and maps with any of the envelope's keys holding any value (arrays too)."""
    _cfg, _env, ctx = _ctx()
    for kind in ("nb", "obs", "act"):
        try:
            P.decode(data, kind, ctx)
        except P.Rejected:
            pass


def _schema_decode(data: bytes, kind: str, ctx):
    """decode as it was before its fast path: every message through the pydantic schema."""
    fast = P._FAST[kind]
    P._FAST[kind] = lambda obj, c: None
    try:
        return P.decode(data, kind, ctx)
    finally:
        P._FAST[kind] = fast


@pytest.mark.parametrize("protocol,consensus", [("ratio", "algorithm2"), ("metropolis", "algorithm2"),
                                                ("ratio", "gram")])
def test_the_fast_path_of_decode_agrees_with_the_schemas(protocol, consensus):
    """The same result (the model, or the rejection reason) with and without the fast path, on valid messages of
    every kind and on thousands of broken ones (the fuzzer's mutations)."""
    import random

    from zenoh_tools import _mutations, _templates

    cfg, env, ctx = _ctx({"env": {"n_agents": 4}, "params": {
        "horizon": 3, "actor_episodes": 2, "critic_episodes": 2, "iterations": 5, "consensus_protocol": protocol,
        "consensus": consensus}})
    env_ctx = P.make_context(cfg, env_spec_of(env), RUN, P.ENV_SENDER, None)
    tpl = _templates(cfg, env_spec_of(env), RUN, 1, env.graph)
    tpl["relay"]["body"] = {"traj": {0: tpl["relay"]["body"]["traj"].pop(next(iter(tpl["relay"]["body"]["traj"])))},
                            "have": [0]}
    tpl["obs0"] = {**tpl["obs"], "h": -1, "r": None}
    tpl["act0"] = {**tpl["act"], "h": -1, "a": None}
    tpl["empty"] = {**tpl["nb"], "body": None, "lag": 0.25, "ts": 12.5}
    tpl["nb"]["lag"], tpl["relay"]["lag"] = 0.0, 0.0
    tpl["nb"]["ts"], tpl["relay"]["ts"] = 3.0, 3.0
    nb, act, obs = {**tpl["nb"], "src": 0}, tpl["act"], tpl["obs"]
    body = nb["body"]
    key = next(iter(body))
    edge = [  # borders of the rules, each a valid message with one thing changed (or not)
        {**act, "h": -1}, {**tpl["act0"], "a": np.zeros(2, np.uint8)}, {**obs, "h": -1},
        {**tpl["obs0"], "r": np.zeros((2, 3))}, {**obs, "h": 2}, {**obs, "h": 3}, {**act, "h": 2},
        {**nb, "lag": 0}, {**nb, "lag": -0.0}, {**nb, "lag": 3600.0}, {**nb, "lag": 3600.5},
        {**nb, "lag": float("inf")}, {**nb, "lag": float("nan")},
        {k: v for k, v in nb.items() if k != "lag"}, {**nb, "ts": 0}, {**nb, "ts": 0.0}, {**nb, "ts": 1e10},
        {**nb, "ts": 1.5e10}, {**nb, "ts": -1e-300}, {**nb, "ts": float("inf")}, {**nb, "ts": float("nan")},
        {k: v for k, v in nb.items() if k != "ts"}, {**nb, "v": True}, {**nb, "t": True}, {**nb, "dst": True},
        {**nb, "src": True}, {**nb, "t": 5}, {**nb, "t": 6}, {**nb, "rnd": ctx.schedule.consensus_rounds - 1},
        {**nb, "rnd": ctx.schedule.consensus_rounds}, {**nb, "phase": "relay"}, {**nb, "body": {**body, "x": 1}},
        {**nb, "body": {key: body[key].astype(np.float32), **{k: v for k, v in body.items() if k != key}}},
        {**nb, "body": {**body, key: np.full_like(body[key], np.inf)}}, {**nb, "body": []}, {**nb, "run": "other"},
    ]
    if protocol == "ratio":
        edge += [{**nb, "body": {**body, "sz": 1}}, {**nb, "body": {**body, "sz": 0.0}},
                 {**nb, "body": {**body, "sz": float("inf")}}, {**nb, "body": {**body, "sz": -0.5}}]
    tpl.update({f"edge{k}": e for k, e in enumerate(edge)})
    rng = random.Random(3)
    took: list[str] = []
    for name, t in tpl.items():
        kind = t["kind"] if isinstance(t.get("kind"), str) else "nb"
        c = env_ctx if kind == "act" else ctx
        t = {**t, "src": 0} if kind == "nb" and not name.startswith("edge") else t
        for k in range(1 if name.startswith("edge") else 400):
            try:
                data = wire.pack(t) if k == 0 else _mutations(t, c, rng)
            except (AttributeError, TypeError, ValueError):  # a mutation made for h >= 0 on an h = -1 message
                data = wire.pack({**t, "h": rng.choice([-2, -1, 0, c.horizon])})
            try:
                want = _schema_decode(data, kind, c)
            except P.Rejected as e:
                want = e.reason
            fast = P._FAST[kind]
            P._FAST[kind] = lambda obj, c, fast=fast, name=name, k=k: (
                took.append(f"{name}/{k}") if (m := fast(obj, c)) is not None else None) or m
            try:
                got = P.decode(data, kind, c)
            except P.Rejected as e:
                got = e.reason
            finally:
                P._FAST[kind] = fast
            if isinstance(want, str) or isinstance(got, str):
                assert got == want, (name, k)
                continue
            assert type(got) is type(want) and got.model_fields_set == want.model_fields_set, (name, k)
            for f in type(want).model_fields:
                assert wire.pack(getattr(got, f)) == wire.pack(getattr(want, f)), (name, k, f)
    # every valid message but the relay one takes the fast path, and so do some mutated ones that stay valid
    assert {f"{n}/0" for n in ("nb", "obs", "act", "obs0", "act0", "empty")} <= set(took)
    assert "relay/0" not in took


def _byte_mutations(base: list[bytes], seed: int, count: int = 3000) -> dict[str, bytes]:
    """mut0..: copies of the base messages with 1-3 bytes replaced, cut short, or with up to 9 bytes appended."""
    import random

    rng = random.Random(seed)
    out = {}
    for k in range(count):
        d = bytearray(rng.choice(base))
        op = rng.random()
        if op < 0.6:
            for _ in range(rng.randint(1, 3)):
                d[rng.randrange(len(d))] = rng.randrange(256)
        elif op < 0.8:
            del d[rng.randrange(len(d)):]
        else:
            d += bytes(rng.randrange(256) for _ in range(rng.randint(1, 9)))
        out[f"mut{k}"] = bytes(d)
    return out


@pytest.mark.parametrize("protocol,consensus", [("ratio", "algorithm2"), ("metropolis", "algorithm2"),
                                                ("ratio", "gram")])
def test_the_fixed_layout_path_agrees_with_the_general_path(protocol, consensus, monkeypatch):
    """decode(..., src) reads a consensus message in encode_nb's fixed layout at its offsets: on valid messages, on
    every border of the rules and on thousands of byte mutations it gives what the general way (decode without a
    sender: msgpack, then the dict checks or the schema) gives (the same model, or the same rejection reason), and it
    takes every valid one."""
    cfg, env, ctx = _ctx({"env": {"n_agents": 4}, "params": {
        "horizon": 3, "actor_episodes": 2, "critic_episodes": 2, "iterations": 5, "consensus_protocol": protocol,
        "consensus": consensus}})
    sch = ctx.schedule
    phase, rounds = sch.consensus_phase, sch.consensus_rounds
    good = _cons_body(cfg)
    key = next(iter(good))

    def with_value(v):
        return {**good, key: np.full_like(good[key], v)}

    msgs = {"valid": P.encode_nb(RUN, 0, 1, 2, phase, 3, good, 0.25),
            "empty": P.encode_nb(RUN, 2, 1, 5, phase, 0, None)}
    borders = [(t, r, lag) for t in (0, 1, 5, 6) for r in (0, rounds - 1, rounds) for lag in (0.0, 3600.0)]
    borders += [(1, 0, lag) for lag in (-0.0, -1e-300, 3600.5, float("inf"), float("nan"))]
    for k, (t, r, lag) in enumerate(borders):
        msgs[f"border{k}"] = P.encode_nb(RUN, 0, 1, t, phase, r, good, lag)
    for k, ts in enumerate((0.0, 1e10, -0.0, -1e-300, 1.5e10, float("inf"), float("nan"))):
        msgs[f"ts{k}"] = P.encode_nb(RUN, 0, 1, 1, phase, 0, good, 0.0, ts)
    for k, v in enumerate((float("inf"), -float("inf"), float("nan"), 1e308, -0.0)):
        msgs[f"value{k}"] = P.encode_nb(RUN, 0, 1, 1, phase, 0, with_value(v))
    if protocol == "ratio":
        for k, sz in enumerate((0.0, -0.5, float("inf"), float("nan"), 5e-324, 1e308)):
            msgs[f"sz{k}"] = P.encode_nb(RUN, 0, 1, 1, phase, 0, {**good, "sz": sz})
    msgs["other_src"] = P.encode_nb(RUN, 2, 1, 1, phase, 0, good)  # on 0's key: the layout of 0 does not match
    msgs["other_dst"] = P.encode_nb(RUN, 0, 3, 1, phase, 0, good)
    msgs["other_run"] = P.encode_nb("another", 0, 1, 1, phase, 0, good)
    msgs["relay_phase"] = P.encode_nb(RUN, 0, 1, 1, "relay", 0, None)
    msgs["float32"] = P.encode_nb(RUN, 0, 1, 1, phase, 0, {**good, key: good[key].astype(np.float32)})
    msgs["minimal_ints"] = wire.pack({**wire.unpack(msgs["valid"])})  # the same map, t and rnd packed shortest
    msgs.update(_byte_mutations([msgs["valid"], msgs["empty"]], seed=5))
    layout = P._layout_nb
    took: list[str] = []
    for name, data in msgs.items():
        try:
            want = P.decode(data, "nb", ctx)  # no sender named: the general way only
        except P.Rejected as e:
            want = e.reason
        monkeypatch.setitem(P._LAYOUTS, "nb", lambda d, c, s, name=name: (
            took.append(name) if (m := layout(d, c, s)) is not None else None) or m)
        try:
            got = P.decode(data, "nb", ctx, 0 if name != "empty" else 2)
        except P.Rejected as e:
            got = e.reason
        if isinstance(want, str) or isinstance(got, str):
            assert got == want, name
            continue
        assert got.model_fields_set == want.model_fields_set, name
        for f in type(want).model_fields:
            assert wire.pack(getattr(got, f)) == wire.pack(getattr(want, f)), (name, f)
    assert {"valid", "empty", "border9", "border13", "value3", "value4"} <= set(took)  # borders of t, rnd, lag; 1e308
    assert {"ts0", "ts1", "ts2"} <= set(took) and not {"ts3", "ts4", "ts5", "ts6"} & set(took)  # ts in 0..1e10
    assert not {"other_src", "other_dst", "other_run", "relay_phase", "float32", "minimal_ints"} & set(took)
    assert len([n for n in took if n.startswith("mut")]) > 0  # mutations inside the array or a value stay valid


def test_the_act_layout_reader_takes_only_what_decode_takes():
    """decode's fast way for an act message (protocol._layout_act, used when the key names the sender) on valid act
    messages, on every border of the rules and on thousands of byte mutations: whatever it takes, the general way
    (decode without a sender) takes with the same model; whatever that rejects, it leaves (None); and it takes every
    valid message in encode_act's layout."""
    cfg, env, _ = _ctx()
    ctx = P.make_context(cfg, env_spec_of(env), RUN, P.ENV_SENDER)
    e, n_actions, horizon = ctx.episodes, ctx.n_actions, ctx.horizon
    ok = np.arange(e) % n_actions
    msgs = {"valid": P.encode_act(RUN, 0, 2, 1, ok, n_actions), "s0": P.encode_act(RUN, 0, 1, -1, None, n_actions)}
    for t in (0, 1, 5, 6, 200, 70000, 2**32, -1):
        for h in (-2, -1, 0, horizon - 1, horizon):
            msgs[f"t{t}h{h}"] = wire.pack({"v": 2, "kind": "act", "run": RUN, "src": 0, "t": t, "h": h,
                                           "a": None if h < 0 else ok.astype(np.uint8)})
    for v in (n_actions - 1, n_actions, 255):
        msgs[f"value{v}"] = wire.pack({"v": 2, "kind": "act", "run": RUN, "src": 0, "t": 1, "h": 0,
                                       "a": np.full(e, v, np.uint8)})
    msgs["s0_with_actions"] = P.encode_act(RUN, 0, 1, -1, ok, n_actions)
    msgs["short"] = P.encode_act(RUN, 0, 1, 0, ok[:-1], n_actions)
    msgs["int64"] = wire.pack({"v": 2, "kind": "act", "run": RUN, "src": 0, "t": 1, "h": 0, "a": ok})
    msgs["other_src"] = P.encode_act(RUN, 1, 1, 0, ok, n_actions)  # read as 0's: the layout of 0 does not match
    msgs["other_run"] = P.encode_act("another", 0, 1, 0, ok, n_actions)
    msgs["wide_ints"] = msgs["valid"].replace(b"\xa1t\x02", b"\xa1t\xce\x00\x00\x00\x02")  # t as uint32
    msgs["bool_t"] = msgs["valid"].replace(b"\xa1t\x02", b"\xa1t\xc3")
    msgs.update(_byte_mutations([msgs["valid"], msgs["s0"]], seed=7))
    took = []
    for name, data in msgs.items():
        try:
            want = P.decode(data, "act", ctx)
        except P.Rejected:
            want = None
        got = P._layout_act(data, ctx, 0) if len(data) <= ctx.max_bytes else None  # decode checks the size first
        if got is None:
            continue
        took.append(name)
        assert want is not None and want.src == 0, name
        assert type(got) is type(want) and got.model_fields_set == want.model_fields_set, name
        for f in type(want).model_fields:
            assert wire.pack(getattr(got, f)) == wire.pack(getattr(want, f)), (name, f)
    assert {"valid", "s0", "t1h-1", "t5h0", f"t5h{horizon - 1}", "wide_ints", f"value{n_actions - 1}"} <= set(took)
    assert not {"t0h0", "t6h0", "t1h-2", f"t1h{horizon}", "t-1h0", f"value{n_actions}", "value255", "s0_with_actions",
                "short", "int64", "other_src", "other_run", "bool_t"} & set(took)
    assert len([n for n in took if n.startswith("mut")]) > 0  # mutations of the actions' bytes in range stay valid


def test_act_and_obs_encoders_give_the_bytes_of_packing_the_map():
    """encode_act / encode_obs assemble packed pieces; the bytes are those of wire.pack of the whole map."""
    rng = np.random.default_rng(0)
    for n_states, n_actions in ((5, 4), (300, 300)):
        for t, h, src in ((1, -1, 0), (300, 19, 7), (70000, 5, 130)):
            a = rng.integers(0, n_actions, 20)
            s = rng.integers(0, n_states, (20, 3))[:, 1]  # a strided column, as the env server's reply slices it
            r = rng.normal(size=(20, 3, 3))[:, 1]
            for acts in (a, None):
                want = wire.pack({"v": P.PROTOCOL_VERSION, "kind": "act", "run": RUN, "src": src, "t": t, "h": h,
                                  "a": None if acts is None else acts.astype(P.action_dtype(n_actions))})
                assert P.encode_act(RUN, src, t, h, acts, n_actions) == want
            for rew in (r, None):
                want = wire.pack({"v": P.PROTOCOL_VERSION, "kind": "obs", "run": RUN, "src": P.ENV_SENDER, "t": t,
                                  "dst": src, "h": h,
                                  "s": s.astype(P.state_dtype(n_states)),
                                  "r": None if rew is None else np.asarray(rew, dtype=np.float64)})
                assert P.encode_obs(RUN, src, t, h, s, rew, n_states) == want


def test_the_encoders_write_the_declared_key_order_and_the_bytes_they_always_wrote():
    """Kind.wire (from the kinds' declaration) is the order of the keys every encoder writes (they are generated from
    it; the next test changes it); two nb messages of the fixed layout pinned byte for byte (act and obs: the bytes
    of wire.pack of the map, the test above)."""
    nb = P.encode_nb("r1", 2, 3, 5, "alg2", 7, {"sy": np.arange(4.0), "sz": 0.5}, 0.25, 12.5)
    assert nb.hex() == (
        "8ba17602a46b696e64a26e62a372756ea27231a373726302a174ce00000005a57068617365a4616c6732a3726e64ce00000007a36c6167"
        "cb3fd0000000000000a27473cb4029000000000000a364737403a4626f647982a27379c7290193a33c66389104c4200000000000000000"
        "000000000000f03f00000000000000400000000000000840a2737acb3fe0000000000000")
    assert P.encode_nb("r1", 2, 3, 5, "gram", 7, None).hex() == (
        "8ba17602a46b696e64a26e62a372756ea27231a373726302a174ce00000005a57068617365a46772616da3726e64ce00000007a36c6167"
        "cb0000000000000000a27473cb0000000000000000a364737403a4626f6479c0")
    act = P.encode_act("r1", 2, 5, 1, np.zeros(3, int), 4)
    obs = P.encode_obs("r1", 2, 5, 1, np.zeros(3, int), np.zeros((3, 2)), 5)
    for kind, data in (("nb", nb), ("act", act), ("obs", obs)):
        assert tuple(wire.unpack(data)) == P.KINDS[kind].wire
        assert tuple(P.SCHEMAS[kind].model_fields) == tuple(f.name for f in P.KINDS[kind].fields)


def _reordered(kind: P.Kind, order: tuple[str, ...]) -> P.Kind:
    """kind with its fields declared in `order`, the rest of its declaration as it is."""
    by_name = {f.name: f for f in kind.fields}
    return dataclasses.replace(kind, fields=tuple(by_name[name] for name in order))


def _same_map(a: bytes, b: bytes) -> bool:
    """The same msgpack map, whatever the order of its keys."""
    pa, pb = ({k: wire.pack(v) for k, v in wire.unpack(x).items()} for x in (a, b))
    return pa == pb


@pytest.mark.parametrize("protocol", ["ratio", "metropolis"])
def test_the_encoders_and_the_layout_readers_follow_the_declared_key_order(protocol):
    """The encoders and the fixed-layout readers are built from each kind's declaration (Kind.wire): with the fields
    declared in another order, the encoders write the same maps with the keys in the new order, the readers built
    from it take those bytes as the messages decode gives for the declared order's, and not the declared order's."""
    cfg, env, ctx = _ctx({"env": {"n_agents": 4}, "params": {
        "horizon": 3, "actor_episodes": 2, "critic_episodes": 2, "iterations": 5, "consensus_protocol": protocol}})
    env_ctx = P.make_context(cfg, env_spec_of(env), RUN, P.ENV_SENDER, None)
    phase, e, m = ctx.schedule.consensus_phase, ctx.episodes, ctx.n_objectives

    def same_model(got, want):
        assert got is not None and type(got) is type(want)
        for f in type(want).model_fields:
            assert wire.pack(getattr(got, f)) == wire.pack(getattr(want, f)), f

    nb = _reordered(P.NB, ("ts", "body", "rnd", "kind", "t", "dst", "src", "lag", "phase", "run", "v"))
    assert nb.wire == ("v", "kind", "ts", "rnd", "t", "src", "lag", "phase", "run", "body", "dst")
    encode_nb_many, layout_nb = P._nb_encoder(nb), P._nb_reader(nb)
    for body in (_cons_body(cfg, m), None):
        got = encode_nb_many(RUN, 0, 2, phase, 3, {ctx.me: body, 3: body}, 0.25, 7.5)
        want = P.encode_nb_many(RUN, 0, 2, phase, 3, {ctx.me: body, 3: body}, 0.25, 7.5)
        for dst in (ctx.me, 3):
            assert tuple(wire.unpack(got[dst])) == nb.wire and tuple(wire.unpack(want[dst])) == P.NB.wire
            assert got[dst] != want[dst] and len(got[dst]) == len(want[dst]) and _same_map(got[dst], want[dst])
        same_model(layout_nb(got[ctx.me], ctx, 0), P.decode(want[ctx.me], "nb", ctx))
        assert layout_nb(want[ctx.me], ctx, 0) is None

    act = _reordered(P.ACT, ("a", "h", "src", "t", "kind", "run", "v"))
    assert act.wire == ("v", "kind", "h", "src", "t", "run", "a")  # (a: F.last)
    encode_act, layout_act = P._act_encoder(act), P._act_reader(act)
    for t, h, actions in ((1, -1, None), (5, 2, np.arange(e) % ctx.n_actions)):
        got, want = (enc(RUN, 3, t, h, actions, ctx.n_actions) for enc in (encode_act, P.encode_act))
        assert tuple(wire.unpack(got)) == act.wire and got != want and _same_map(got, want)
        same_model(layout_act(got, env_ctx, 3), P.decode(want, "act", env_ctx))
        assert layout_act(want, env_ctx, 3) is None
    with pytest.raises(ValueError, match="no act layout reader"):  # the actions before the ints: not the reader's
        P._act_reader(dataclasses.replace(act, fields=(P.F("a", Any), *act.fields[1:])))

    obs = _reordered(P.OBS, ("r", "s", "h", "dst", "t", "src", "run", "kind", "v"))
    encode_obs = P._obs_encoder(obs)
    for h, rewards in ((-1, None), (2, np.ones((e, m)))):
        got, want = (enc(RUN, ctx.me, 4, h, np.zeros(e, int), rewards, ctx.n_states) for enc in (encode_obs,
                                                                                                P.encode_obs))
        assert tuple(wire.unpack(got)) == obs.wire == ("v", "kind", "r", "s", "h", "dst", "t", "src", "run")
        assert got != want and _same_map(got, want)
        same_model(P.decode(got, "obs", ctx), P.decode(want, "obs", ctx))


@pytest.mark.parametrize("protocol", ["ratio", "metropolis"])
def test_the_dict_check_and_the_schema_agree_on_every_declared_rules_borders(protocol):
    """Every field with a Rule (its own or the kind's On), set to the values at and around its bounds (and of another
    type): decode gives the same model or the same reason with the dict check and without it."""
    cfg, env, ctx = _ctx({"env": {"n_agents": 4}, "params": {
        "horizon": 3, "actor_episodes": 2, "critic_episodes": 2, "iterations": 5, "consensus_protocol": protocol}})
    env_ctx = P.make_context(cfg, env_spec_of(env), RUN, P.ENV_SENDER, None)
    sch, e, m = ctx.schedule, ctx.episodes, ctx.n_objectives
    valid = {
        "nb": {"v": 2, "kind": "nb", "run": RUN, "src": 0, "t": 2, "phase": sch.consensus_phase, "rnd": 1,
               "lag": 0.5, "ts": 3.0, "dst": 1, "body": _cons_body(cfg, m)},
        "act": {"v": 2, "kind": "act", "run": RUN, "src": 0, "t": 2, "h": 1, "a": np.zeros(e, np.uint8)},
        "obs": {"v": 2, "kind": "obs", "run": RUN, "src": -1, "t": 2, "dst": 1, "h": 1, "s": np.zeros(e, np.uint8),
                "r": np.zeros((e, m))},
    }
    borders = {"t": (0, 1, 5, 6, True, 2.0), "h": (-2, -1, 2, 3, True), "lag": (-0.0, -1e-300, 0, 3600.0, 3600.5,
               float("inf"), float("nan")), "ts": (0.0, -1e-300, 1e10, 1.5e10, float("nan"), 1),
               "dst": (0, 1, 2, True), "rnd": (-1, 0, sch.consensus_rounds - 1, sch.consensus_rounds),
               "src": (0, True, "0"), "phase": ("relay", "alg2", "gram", "x")}
    took = 0
    for kind, msg in valid.items():
        c = env_ctx if kind == "act" else ctx
        ruled = {f.name for f in P.KINDS[kind].fields if f.rule is not None}
        ruled |= {r.name for r in P.KINDS[kind].rules if isinstance(r, P.On)}
        assert ruled <= set(borders)
        for name in ruled | {"src"}:
            for value in borders[name]:
                data = wire.pack({**msg, name: value})
                try:
                    want = _schema_decode(data, kind, c)
                except P.Rejected as err:
                    want = err.reason
                try:
                    got = P.decode(data, kind, c)
                except P.Rejected as err:
                    got = err.reason
                if isinstance(want, str) or isinstance(got, str):
                    assert got == want, (kind, name, value)
                    continue
                took += 1
                for f in type(want).model_fields:
                    assert wire.pack(getattr(got, f)) == wire.pack(getattr(want, f)), (kind, name, value, f)
    assert took > 10


def test_encode_nb_many_decodes_like_encode_nb():
    body = {"sy": np.arange(3.0), "sz": 0.5}
    many = P.encode_nb_many(RUN, 3, 2, "alg2", 7, {2: body, 4: body, 5: None})
    assert set(many) == {2, 4, 5}
    for dst, data in many.items():
        a = wire.unpack(data)
        b = wire.unpack(P.encode_nb(RUN, 3, dst, 2, "alg2", 7, body if dst != 5 else None))
        assert a.keys() == b.keys()
        for k in a:
            if k == "body" and a[k] is not None:
                assert np.array_equal(a[k]["sy"], b[k]["sy"]) and a[k]["sz"] == b[k]["sz"]
            else:
                assert a[k] == b[k]


@pytest.mark.parametrize("kind,n,kappa", [("ring", 10, 1), ("line", 6, 2), ("grid", 9, 2), ("complete", 5, 1),
                                          ("ring", 8, 3)])
def test_relay_schedule_against_shortest_paths(kind, n, kappa):
    """The schedule's relay plan against an independent rule (breadth-first distances): neighbour k sends i the
    trajectory of j in hop r exactly when d(k, j) = r and d(i, j) = r + 1 <= kappa; the receiver-side expectations
    are the senders' plans; and flooding by the plan hands every agent exactly the trajectories of N_i^kappa."""
    graph = build_graph(kind, n)

    def bfs(src):
        dist, frontier = {src: 0}, [src]
        while frontier:
            nxt = []
            for u in frontier:
                for v in graph.neighbours(u):
                    if v not in dist:
                        dist[v] = dist[u] + 1
                        nxt.append(v)
            frontier = nxt
        return dist

    d = {i: bfs(i) for i in range(n)}
    plans = {k: relay_plan(graph, k, kappa) for k in range(n)}
    held = {i: {i} for i in range(n)}
    for hop in range(kappa):
        for k in range(n):
            for i, js in plans[k][hop].items():
                assert set(js) == {j for j in range(n) if d[k][j] == hop and d[i][j] == hop + 1 <= kappa}
                assert set(js) <= held[k]  # k forwards only what it already holds
        for k in range(n):  # deliver hop `hop` after every agent planned it
            for i, js in plans[k][hop].items():
                held[i] |= set(js)
    for i in range(n):
        assert held[i] == set(khop(graph, i, kappa))
        exp = relay_expectations(graph, i, kappa)
        assert exp == {(k, hop): frozenset(plans[k][hop][i]) for k in graph.neighbours(i)
                       for hop in range(kappa) if i in plans[k][hop]}


def test_run_config_roundtrip_and_session_configs(tmp_path):
    cfg = load_config(None, {"env": {"n_agents": 4}})
    net = default_network(4, run_id="abc", auth=True, deadlines=Deadlines(env_step_timeout_s=3))
    path = tmp_path / "run_config.json"
    spec = env_spec_of(build_env(cfg.env))
    write_run_config(path, cfg, net, spec)
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    cfg2, net2, spec2 = read_run_config(path)
    assert net.lowlatency is None  # decided when read: the default run's messages fit the low-latency transport
    assert cfg2 == cfg and net2 == net.model_copy(update={"lowlatency": True}) and spec2 == spec
    data = json.loads(path.read_text())
    assert set(data) == set(json.loads(cfg.model_dump_json())) | {"network", "env_spec"}
    graph = build_graph("ring", 4)
    conf, dict_file = agent_session_config(net, 2, graph.neighbours(2), tmp_path)
    assert conf["mode"] == "peer" and conf["gateway"] == {"south": []}
    assert conf["scouting"]["multicast"]["enabled"] is False and conf["scouting"]["gossip"]["enabled"] is False
    assert conf["listen"]["endpoints"] == [net.agents[2]]
    assert conf["connect"]["endpoints"] == [net.agents[1], net.env_server]  # lower-index neighbours + env
    users = dict(ln.split(":", 1) for ln in dict_file.read_text().splitlines())
    assert set(users) == {"agent-1", "agent-3"}  # only its neighbours may open a link to agent 2
    conf, dict_file = env_session_config(net, tmp_path)
    assert conf["connect"]["endpoints"] == []
    assert len(dict_file.read_text().splitlines()) == 4


def _largest_relay_message(cfg, spec, graph) -> int:
    """The bytes of the largest relay message the run can send: a sender passes on every trajectory of its kappa-hop
    neighbourhood, each at its full size, with the largest agent ids and round number."""
    p = cfg.params
    n = spec.n_agents
    dtype = np.dtype(P.state_dtype(spec.n_local_states))
    traj = {"s": np.full((p.episodes, p.horizon), spec.n_local_states - 1, dtype),
            "r": np.full((p.critic_episodes, p.horizon, spec.n_objectives), -1.2345678)}
    biggest = 0
    for i in range(n):
        members = sorted(khop(graph, i, p.kappa))
        body = {"traj": {j: traj for j in members}, "have": members}
        for j in graph.neighbours(i):
            biggest = max(biggest, len(P.encode_nb(RUN, i, j, p.iterations, "relay", 10**6, body)))
    return biggest


@pytest.mark.parametrize("over, lowlatency", [
    ({}, True),  # the default run
    ({"env": {"graph": "complete"}}, False),  # every agent relays all 10 trajectories
    ({"params": {"actor_episodes": 100, "critic_episodes": 100}}, False),
])
def test_lowlatency_is_decided_by_the_runs_largest_message(tmp_path, over, lowlatency):
    cfg = load_config(None, over)
    spec = env_spec_of(build_env(cfg.env))
    graph = build_graph_from_config(cfg.env)
    largest = largest_message_bound(cfg.params, spec, graph)
    assert _largest_relay_message(cfg, spec, graph) <= largest  # the bound bounds what is sent
    assert (largest <= LOWLATENCY_MAX_BYTES) == lowlatency
    path = tmp_path / "run_config.json"
    n = cfg.env.n_agents
    write_run_config(path, cfg, default_network(n, run_id="abc"), spec)
    net = read_run_config(path).net
    assert net.lowlatency is lowlatency
    unicast = agent_session_config(net, 0, tuple(graph.neighbours(0)))[0]["transport"].get("unicast")
    assert unicast == ({"lowlatency": True, "qos": {"enabled": False}} if lowlatency else None)
    for asked in (True, False):
        write_run_config(path, cfg, default_network(n, run_id="abc").model_copy(update={"lowlatency": asked}), spec)
        if asked and not lowlatency:  # it would close the link of its first large relay message
            with pytest.raises(UserError, match=f"lowlatency is true, but this run's messages can reach {largest}"):
                read_run_config(path)
        else:
            assert read_run_config(path).net.lowlatency is asked


def test_network_config_rejects_bad_values(tmp_path):
    with pytest.raises(ValueError):
        NetworkConfig(run_id="bad id", agents=["tcp/127.0.0.1:1"], env_server="tcp/127.0.0.1:2")
    with pytest.raises(ValueError):
        NetworkConfig(run_id="a", agents=["tcp/127.0.0.1:1", "tcp/127.0.0.1:1"], env_server="tcp/127.0.0.1:2")
    with pytest.raises(ValueError):
        NetworkConfig(run_id="a", agents=["127.0.0.1:1"], env_server="tcp/127.0.0.1:2")
    path = tmp_path / "run_config.json"
    path.write_text(json.dumps(json.loads(load_config(None, {}).model_dump_json())))
    with pytest.raises(UserError, match="network"):
        read_run_config(path)


def test_keys_parse_what_they_build_and_the_access_rules_name_the_same_keys():
    """agent_node.runtime.keys is the one layout: each parser inverts its builder, refuses another run's keys, and the
    access-control rules' put keys are the protocol's endpoint keys (both built there)."""
    from momarl.agent_node.runtime import keys as K
    from momarl.agent_node.runtime.sessions import agent_access_control, env_access_control

    assert K.parse_link_key(K.link_key(RUN, 3, 7), RUN) == (3, 7) and K.key_kind(K.link_key(RUN, 3, 7), RUN) == "nb"
    assert K.parse_link_key(K.link_key("other", 3, 7), RUN) is None and K.key_kind(K.link_key(RUN, 3, 7), "x") is None
    for kind, build in (("act", K.act_key), ("obs", K.obs_key)):
        assert K.parse_env_key(build(RUN, 4), RUN, kind) == 4 and K.key_kind(build(RUN, 4), RUN) == kind
        assert K.parse_env_key(build(RUN, "*"), RUN, kind) is None
    for tok in (K.LiveToken("alive", None), K.LiveToken("alive", 2, 5), K.LiveToken("ready", 2),
                K.LiveToken("done", None), K.LiveToken("alive", None, 7, 2)):
        assert K.parse_live_key(K.live_key(RUN, tok.state, tok.agent, tok.t_from, tok.restart), RUN) == tok
    assert K.parse_live_key(K.live_key(RUN, "ready", None), RUN) is None  # the env server has no ready token

    def puts(acl, flow):
        return {k for r in acl["rules"] if r["messages"] == ["put"] and r["flows"] == [flow] for k in r["key_exprs"]}

    ep = P.agent_endpoint(RUN, 1, (0, 2))
    acl = agent_access_control(RUN, 1, (0, 2))
    assert puts(acl, "egress") == set(ep.publish)
    assert puts(acl, "ingress") == {K.link_key(RUN, 0, 1), K.link_key(RUN, 2, 1), K.obs_key(RUN, 1)}
    env = P.env_endpoint(RUN, 3)
    assert puts(env_access_control(RUN, 3), "egress") == set(env.publish)
