"""The adversaries of the multi-process runtime's tests: an intruder and a fuzzer.

`python tests/zenoh_tools.py intruder|fuzz ...` runs one of them as its own OS process (its own Zenoh session; a
test process itself never opens one) and prints one JSON line with what it saw (conftest.run_tool). The file
imports only the project: it also runs alone inside a container of the image (tests/test_compose.py).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime import protocol as P
from momarl.agent_node.runtime import wire
from momarl.agent_node.runtime.config import build_graph_from_config
from momarl.agent_node.runtime.runconfig import read_run_config
from momarl.agent_node.runtime.rundir import RUN_CONFIG_FILE
from momarl.agent_node.runtime.sessions import _base, open_session
from momarl.coordinator_free.schedule import PHASE_ALG2, PHASE_GRAM, MessageSchedule

TOOL = Path(__file__).resolve()  # run as a script in its own process: `python TOOL ...`


# ----------------------------------------------------------------------------- an intruder
INTRUDER_MARK = b"\xc1INTRUDER"  # 0xc1 is never used by msgpack: the payload is garbage to every receiver


def _peer_conf(connect: list[str], user: str | None, password: str | None, listen: list[str] | None = None) -> dict:
    conf = _base(listen or [], connect)
    if user is not None:
        conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}  # beside _base's settings
    return conf


def probe(conf: dict, run_id: str, subscribe: list[str], publish: list[str], duration: float,
          link_wait: float) -> dict:
    """Open a session with `conf`, subscribe to everything of the run (data and liveliness) and to `subscribe`,
    publish garbage on `publish` for `duration` s; report whether a link came up and which keys were seen.
    The body of every intruder (this file's and tests/tls_intruder.py's)."""
    import zenoh

    session = open_session(conf)
    seen: dict[str, int] = {}
    live: set[str] = set()
    try:
        def on_sample(s):
            if not s.payload.to_bytes().startswith(INTRUDER_MARK):  # not our own puts, delivered locally
                seen[str(s.key_expr)] = seen.get(str(s.key_expr), 0) + 1

        for key in [f"momarl/{run_id}/**", *subscribe]:
            session.declare_subscriber(key, on_sample)
        session.liveliness().declare_subscriber(f"momarl/{run_id}/**", lambda s: live.add(str(s.key_expr)),
                                                history=True)
        deadline = time.monotonic() + link_wait
        while not session.info.peers_zid() and time.monotonic() < deadline:
            time.sleep(0.02)  # polling for a link that (with auth) must never come up
        peers = len(session.info.peers_zid())
        pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in publish]
        sent = 0
        end = time.monotonic() + duration
        rng = random.Random(1)
        while time.monotonic() < end:
            for p in pubs:
                p.put(INTRUDER_MARK + rng.randbytes(rng.randint(1, 64)))
                sent += 1
            time.sleep(0.002)
        time.sleep(0.2)
        peers_end = len(session.info.peers_zid())
    finally:
        session.close()
    return {"peers": peers, "peers_end": peers_end, "sent": sent, "seen": dict(seen), "liveliness": sorted(live)}


def intruder(run_config: Path, connect: list[str], user: str | None, password: str | None, publish: list[str],
             duration: float, link_wait: float) -> dict:
    """Connect to `connect` with optional usrpwd credentials and probe the run (see `probe`)."""
    _cfg, net, _spec = read_run_config(run_config)
    return probe(_peer_conf(connect, user, password), net.run_id, [], publish, duration, link_wait)


# ----------------------------------------------------------------------------- a fuzzer
def _templates(cfg, spec, run: str, i: int, graph) -> dict[str, dict]:
    """One valid message of every kind towards agent i (and from it, for the env server)."""

    p = cfg.params
    e, h, m = p.episodes, p.horizon, spec.n_objectives
    j = graph.neighbours(i)[0]
    sdt = P.state_dtype(spec.n_local_states)
    phase = PHASE_ALG2 if p.consensus == "algorithm2" else PHASE_GRAM
    shape = MessageSchedule.of(p, spec.n_local_states, spec.n_local_actions).consensus_shape(m)
    if getattr(p, "consensus_protocol", "metropolis") == "ratio":
        cons = {"sy": np.ones(shape), "sz": 0.5}
    else:
        cons = {"y" if phase == PHASE_ALG2 else "G": np.ones(shape)}
    base = {"v": P.PROTOCOL_VERSION, "run": run, "t": 1}
    traj = {"s": np.zeros((e, h), sdt), "r": np.zeros((p.critic_episodes, h, m))}
    return {
        "nb": {**base, "kind": "nb", "src": j, "dst": i, "phase": phase, "rnd": 0, "body": cons},
        "relay": {**base, "kind": "nb", "src": j, "dst": i, "phase": "relay", "rnd": 0,
                  "body": {"traj": {j: traj}, "have": [j]}},
        "obs": {**base, "kind": "obs", "src": P.ENV_SENDER, "dst": i, "h": 0,
                "s": np.zeros(e, sdt), "r": np.zeros((e, m))},
        "act": {**base, "kind": "act", "src": i, "h": 0, "a": np.zeros(e, P.action_dtype(spec.n_local_actions))},
    }


def _mutations(tpl: dict, ctx, rng: random.Random) -> bytes:
    """A payload derived from a valid message `tpl` that is invalid in at least one way."""
    msg = json_free_copy(tpl)
    k = rng.randrange(16)
    if k == 0:
        return rng.randbytes(rng.randint(0, 200))  # mostly not msgpack at all
    if k == 1:
        return wire.pack(rng.choice([[1, 2, 3], 7, "x", None, b"raw", 1.5]))
    if k == 2:
        msg["v"] = rng.choice([0, P.PROTOCOL_VERSION - 1, P.PROTOCOL_VERSION + 1, str(P.PROTOCOL_VERSION), None,
                               np.zeros(2)])  # (an array: `!=` on it is an array, whose truth value raises)
    elif k == 3:
        msg["run"] = rng.choice(["", "other", msg["run"] + "x", 5, np.zeros(2)])
    elif k == 4:
        msg["kind"] = rng.choice(["obs", "act", "nb", "hello", 3, np.zeros(2)])
        if isinstance(msg["kind"], str) and msg["kind"] == tpl["kind"]:
            msg["kind"] = "bogus"
    elif k == 5:
        del msg[rng.choice([x for x in msg if x not in ("v", "run", "kind")])]
    elif k == 6:
        msg[rng.choice(["extra", "zzz"])] = 1
    elif k == 7:
        f = rng.choice([x for x in ("t", "rnd", "h", "src", "dst") if x in msg])
        msg[f] = rng.choice(["1", 1.0, True, None, [1]])
    elif k == 8:
        msg["t"] = rng.choice([0, -1, ctx.iterations + 1, 10**12])
    elif k == 9:
        if "rnd" in msg:
            msg["rnd"] = rng.choice([-1, 10**9])
        else:
            msg["h"] = rng.choice([-2, ctx.horizon, 10**9])
    elif k == 10:
        return b"\x00" * (ctx.max_bytes + 1 + rng.randint(0, 1000))  # oversized
    elif k == 11:  # a sender that may not use this key
        msg["src"] = rng.choice([x for x in range(-1, ctx.n_agents + 2) if x != tpl["src"]])
    elif k == 12 and "dst" in msg:
        msg["dst"] = rng.choice([x for x in range(-1, ctx.n_agents + 2) if x != tpl["dst"]])
    else:  # a broken array or body
        _break_array(msg, rng)
    return wire.pack(msg)


def json_free_copy(o):
    if isinstance(o, dict):
        return {k: json_free_copy(v) for k, v in o.items()}
    if isinstance(o, list):
        return [json_free_copy(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.copy()
    return o


def _break_array(msg: dict, rng: random.Random) -> None:
    if msg["kind"] == "act":
        a = msg["a"]
        msg["a"] = rng.choice([a.astype(np.int64), a[:-1], np.full_like(a, 200), a.reshape(1, -1), "x"])
    elif msg["kind"] == "obs":
        key = rng.choice(["s", "r"])
        v = msg[key]
        if key == "s":
            msg["s"] = rng.choice([v.astype(np.float64), v[:-1], np.full_like(v, 255), None])
        else:
            bad = v.copy()
            bad.flat[0] = np.nan
            msg["r"] = rng.choice([bad, v.astype(np.float32), v[:, :-1], None, [1.0]])
    elif msg["phase"] == "relay":
        body = msg["body"]
        j = next(iter(body["traj"]))
        choice = rng.randrange(6)
        if choice == 0:
            body["traj"] = {99: body["traj"][j]}  # an agent not allowed over this link
        elif choice == 1:
            body["traj"][j]["s"] = body["traj"][j]["s"][:, :-1]
        elif choice == 2:
            body["traj"][j]["r"] = np.full_like(body["traj"][j]["r"], np.inf)
        elif choice == 3:
            body["have"] = ["x"]
        elif choice == 4:
            del body["have"]  # the state machine reads it
        else:
            body["junk"] = 1
    else:
        body = msg["body"]
        key = next(iter(body))
        v = body[key]
        choice = rng.randrange(4)
        if choice == 0 and isinstance(v, np.ndarray):
            body[key] = v.astype(np.float32)
        elif choice == 1 and isinstance(v, np.ndarray):
            body[key] = np.append(v.ravel(), 1.0)
        elif choice == 2:
            body[key] = np.array([np.nan] * (v.size if isinstance(v, np.ndarray) else 3))
        else:
            body["other"] = 1.0


def build_fuzz(run_config: Path, count: int, seed: int) -> list[tuple[str, bytes]]:
    """`count` (key, payload) pairs aimed at every key of every agent and the env server of the run.
    Every payload is checked here to be rejected by its receiver's validator."""
    cfg, net, spec = read_run_config(run_config)
    graph = build_graph_from_config(cfg.env)
    run, n = net.run_id, cfg.env.n_agents
    rng = random.Random(seed)
    targets = []  # (key, kind, template, receiver context, key check)
    env_ctx = P.make_context(cfg, spec, run, P.ENV_SENDER, net.max_message_bytes)
    for i in range(n):
        ctx = P.make_context(cfg, spec, run, i, net.max_message_bytes, graph)
        tpl = _templates(cfg, spec, run, i, graph)
        non_nb = [k for k in range(n) if k != i and k not in graph.neighbours(i)]
        for j in graph.neighbours(i):
            targets.append((P.link_key(run, j, i), "nb", {**tpl["nb"], "src": j}, ctx, False))
            targets.append((P.link_key(run, j, i), "nb", {**tpl["relay"], "src": j, "body": {
                "traj": {j: next(iter(tpl["relay"]["body"]["traj"].values()))}, "have": [j]}}, ctx, False))
        for k in non_nb[:1]:
            targets.append((P.link_key(run, k, i), "nb", {**tpl["nb"], "src": k}, ctx, True))
        targets.append((P.obs_key(run, i), "obs", tpl["obs"], ctx, False))
        targets.append((P.act_key(run, i), "act", tpl["act"], env_ctx, False))
    targets.append((P.act_key(run, n + 5), "act", {**_templates(cfg, spec, run, 0, graph)["act"], "src": n + 5},
                    env_ctx, True))
    out = []
    for c in range(count):
        key, kind, tpl, ctx, key_rejects = targets[c % len(targets)]
        while True:
            data = _mutations(tpl, ctx, rng)
            if key_rejects:
                break  # the key alone is refused (non-neighbour / unknown agent)
            try:
                P.decode(data, kind, ctx)
            except P.Rejected:
                break
            # The mutation happened to leave a valid message, except for the sender/key relation the
            # receiver checks after decoding (e.g. src changed to another neighbour): only keep those.
            msg = wire.unpack(data)
            if msg.get("src") != tpl["src"]:
                break
        out.append((key, data))
    return out


def fuzz(run_config: Path, count: int, seed: int) -> dict:
    """Connect straight to every agent and the env server (the run must have auth off) and push `count`
    malformed payloads at all their keys."""
    import zenoh

    _cfg, net, _spec = read_run_config(run_config)
    items = build_fuzz(run_config, count, seed)
    session = open_session(_peer_conf(list(net.agents) + [net.env_server], None, None))
    try:
        deadline = time.monotonic() + 20.0
        while len(session.info.peers_zid()) < len(net.agents) + 1:  # Zenoh tells no event of a new link: polled
            if time.monotonic() > deadline:
                raise TimeoutError("timed out after 20 s waiting for links to every process")
            time.sleep(0.02)
        pubs: dict[str, object] = {}
        start = time.monotonic()
        by_key: dict[str, int] = {}
        for key, data in items:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(data)
            by_key[key] = by_key.get(key, 0) + 1
        elapsed = time.monotonic() - start
        time.sleep(0.3)  # let the last puts leave before the session closes
    finally:
        session.close()
    return {"sent": len(items), "seconds": elapsed, "keys": len(by_key), "by_key": by_key}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python tests/zenoh_tools.py")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("intruder")
    p.add_argument("--run-config", type=Path, required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--user")
    p.add_argument("--password")
    p.add_argument("--publish", action="append", default=[])
    p.add_argument("--duration", type=float, default=1.0)
    p.add_argument("--link-wait", type=float, default=1.0)
    p = sub.add_parser("fuzz")
    p.add_argument("--run-config", type=Path, required=True)
    p.add_argument("--count", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.cmd == "intruder":
        res = intruder(a.run_config, a.connect, a.user, a.password, a.publish, a.duration, a.link_wait)
    else:
        res = fuzz(a.run_config, a.count, a.seed)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["RUN_CONFIG_FILE", "build_fuzz"]
