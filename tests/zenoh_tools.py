"""Test and benchmark tools for the multi-process runtime: a launched run, an intruder, a fuzzer, ping-pong.

`python tests/zenoh_tools.py intruder|fuzz|pingpong|floor|sizes ...` runs one of them as its own OS process (its
own Zenoh session; a test process itself never opens one) and prints one JSON line with what it saw.
`LaunchedRun` starts `momarl launch` as a child process group and always ends it (and every process
it started, by pid) on exit.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from momarl.agent_node import protocol as P
from momarl.agent_node import wire
from momarl.agent_node.config import build_graph_from_config
from momarl.agent_node.netconfig import _base, free_ports, open_session, read_run_config
from momarl.agent_node.rundir import RUN_CONFIG_FILE
from momarl.agent_node.runtime import configure_zenoh_runtime
from momarl.coordinator_free.schedule import PHASE_ALG2, PHASE_GRAM, MessageSchedule

TOOL = Path(__file__).resolve()  # run as a script in its own process: `python TOOL ...`


# ----------------------------------------------------------------------------- process helpers
def pid_alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def wait_for(pred, timeout: float, what: str, poll: float = 0.02, check=None):
    """Poll pred() until true (returns its value); raise TimeoutError after `timeout` s.
    check(): called every poll, may raise (e.g. when a process died)."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if check is not None:
            check()
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


class LaunchedRun:
    """`momarl launch ARGS` in its own process group; ended (with every pid it started) on exit."""

    def __init__(self, args: list[str], run_dir: Path, log_path: Path | None = None, cwd: Path | None = None,
                 launcher_default: bool = False):
        """cwd: where to run it (a git worktree's root: its packages are then the ones imported); launcher_default:
        the launcher's own round schedule (else lockstep unless args name one)."""
        # Tests compare launched runs with `momarl train` bit for bit, which the lockstep round schedule
        # guarantees also under faults; a test of the adaptive schedule says so with --round-schedule adaptive.
        self.args = (list(args) if "--round-schedule" in args or "--resume" in args or launcher_default
                     else [*args, "--round-schedule", "lockstep"])
        self.run_dir = Path(run_dir)
        self.log_path = Path(log_path) if log_path else self.run_dir.parent / (self.run_dir.name + ".launcher.log")
        self.proc: subprocess.Popen | None = None
        self._log = None
        self.cwd = cwd

    def __enter__(self) -> LaunchedRun:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "momarl.launch.cli", "launch", *self.args],
                                     stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     start_new_session=True, cwd=self.cwd)
        return self

    def _check_running(self) -> None:
        if self.proc.poll() is not None:
            raise RuntimeError(f"momarl launch exited with {self.proc.returncode}:\n{self.output()}")

    def wait_ready(self, timeout: float = 60.0) -> dict:
        path = self.run_dir / "ready.json"
        wait_for(path.exists, timeout, "ready.json", check=self._check_running)
        return json.loads(path.read_text())

    def wait_iterations(self, k: int, timeout: float = 60.0) -> None:
        path = self.run_dir / "env_metrics.jsonl"

        def enough():
            return path.exists() and path.read_bytes().count(b"\n") >= k

        wait_for(enough, timeout, f"{k} iterations", check=self._check_running)

    def wait(self, timeout: float = 120.0) -> int:
        return self.proc.wait(timeout=timeout)

    def output(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def pids(self) -> dict[str, int]:
        try:
            return json.loads((self.run_dir / "pids.json").read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=8)
            except subprocess.TimeoutExpired:
                pass
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=5)
        for pid in self.pids().values():  # whatever the launcher started, should it have failed to end it
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        if self._log is not None:
            self._log.close()


def run_tool(args: list[str], timeout: float, tool: Path = TOOL) -> dict:
    """`python TOOL ARGS` (this file by default) in its own process group; its JSON line. Killed on timeout."""
    proc = subprocess.Popen([sys.executable, str(tool), *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    if proc.returncode != 0:
        raise RuntimeError(f"{Path(tool).name} {args[0]} exited with {proc.returncode}: {err[-2000:]}")
    return json.loads(out.strip().splitlines()[-1])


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
        wait_for(lambda: len(session.info.peers_zid()) == len(net.agents) + 1, 20.0, "links to every process")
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


# ----------------------------------------------------------------------------- message sizes over a transport
def sizes(sizes_: list[int], lowlatency: bool, settle_s: float = 1.0) -> dict:
    """For each size: a fresh pair of sessions on loopback (with Zenoh's low-latency transport or the usual one),
    a message of that size and a small one after it. -> per size: whether each arrived (a link that the large
    message closed loses the small one too). Why netconfig.LOWLATENCY_MAX_BYTES is what it is."""
    import zenoh

    configure_zenoh_runtime()
    out = {}
    for n in sizes_:
        p, q = free_ports(2)
        a = open_session(_base([f"tcp/127.0.0.1:{p}"], [], lowlatency))
        b = open_session(_base([f"tcp/127.0.0.1:{q}"], [f"tcp/127.0.0.1:{p}"], lowlatency))
        try:
            got: list[int] = []
            a.declare_subscriber("sizes/x", zenoh.handlers.Callback(
                lambda s, got=got: got.append(len(s.payload.to_bytes()))))
            token = a.liveliness().declare_token("sizes/a")  # noqa: F841 (kept alive while linking)
            linked = b.liveliness().declare_subscriber("sizes/a", zenoh.handlers.FifoChannel(4), history=True)
            deadline = time.monotonic() + 10.0
            while linked.try_recv() is None:
                if time.monotonic() > deadline:
                    raise RuntimeError("the two sessions did not link")
                time.sleep(0.02)
            pub = b.declare_publisher("sizes/x", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
            time.sleep(settle_s)  # the subscription's declaration reaches b
            pub.put(bytes(n))
            pub.put(b"after")
            deadline = time.monotonic() + 5.0
            while len(got) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            out[str(n)] = {"arrived": n in got, "small_after_arrived": len(b"after") in got}
        finally:
            b.close()
            a.close()
    return {"lowlatency": lowlatency, "sizes": out}


# ----------------------------------------------------------------------------- ping-pong (the floor)
def pingpong(role: str, listen: str, connect: str, count: int, size: int, express: bool) -> dict:
    """Raw Zenoh round trips between two processes, with the runtime's session settings."""
    import queue

    import zenoh

    configure_zenoh_runtime()  # the agents' runtime settings
    session = open_session(_base([listen], [connect] if role == "ping" else []))
    q: queue.SimpleQueue = queue.SimpleQueue()
    try:
        mine, other = ("pp/ping", "pp/pong") if role == "ping" else ("pp/pong", "pp/ping")
        session.declare_subscriber(mine, zenoh.handlers.Callback(lambda s: q.put(s.payload.to_bytes())))
        live: queue.SimpleQueue = queue.SimpleQueue()
        session.liveliness().declare_subscriber(f"pp/alive/{'pong' if role == 'ping' else 'ping'}",
                                                zenoh.handlers.Callback(lambda s: live.put(1)), history=True)
        token = session.liveliness().declare_token(f"pp/alive/{role}")  # noqa: F841 (kept alive)
        live.get(timeout=20)
        pub = session.declare_publisher(other, congestion_control=zenoh.CongestionControl.BLOCK, express=express)
        payload = b"x" * size
        if role == "pong":
            while True:
                m = q.get(timeout=30)
                if m == b"stop":
                    return {"role": "pong"}
                pub.put(m)
        for _ in range(50):  # warm-up (also makes sure the pong side's subscriber is known)
            pub.put(payload)
            q.get(timeout=10)
        rtts = []
        for _ in range(count):
            t0 = time.perf_counter()
            pub.put(payload)
            q.get(timeout=10)
            rtts.append(time.perf_counter() - t0)
        pub.put(b"stop")
        time.sleep(0.1)
        a = np.asarray(rtts)
        return {"role": "ping", "n": count, "size": size, "p50_s": float(np.percentile(a, 50)),
                "p90_s": float(np.percentile(a, 90)), "p99_s": float(np.percentile(a, 99)), "mean_s": float(a.mean())}
    finally:
        session.close()


def floor(kind: str, i: int, endpoints: list[str], count: int, size: int, lowlatency: bool = True) -> dict:
    """The transport floor of the runtime's two exchange patterns, with minimal Python around Zenoh.

    kind "ring": processes 0..n-1 on a ring do `count` sequential rounds, each sending `size` bytes to both
    neighbours and waiting for both (a consensus round without the algorithm). kind "env": process 0 is a
    server that waits for one message from each of processes 1..n-1 and answers each (an env step without the
    env); `count` steps. Same session settings as the runtime (with Zenoh's low-latency transport, as a default run
    has it: netconfig.read_run_config; lowlatency=False for the usual one). -> per-round (per-step) seconds,
    measured by 0, with 0's CPU time per round (all threads, and its main thread's).
    """
    import queue

    import zenoh

    configure_zenoh_runtime()
    n = len(endpoints)
    if kind == "ring":
        peers = sorted({(i - 1) % n, (i + 1) % n} - {i})
        connect = [endpoints[j] for j in peers if j < i]
    else:
        peers = list(range(1, n)) if i == 0 else [0]
        connect = [] if i == 0 else [endpoints[0]]
    session = open_session(_base([endpoints[i]], connect, lowlatency))
    q: queue.SimpleQueue = queue.SimpleQueue()
    live: queue.SimpleQueue = queue.SimpleQueue()
    try:
        session.declare_subscriber(f"floor/*/{i}", zenoh.handlers.Callback(
            lambda s: q.put((str(s.key_expr), s.payload.to_bytes()))))
        session.liveliness().declare_subscriber("floor/alive/*", zenoh.handlers.Callback(
            lambda s: live.put(str(s.key_expr))), history=True)
        token = session.liveliness().declare_token(f"floor/alive/{i}")  # noqa: F841 (kept alive)
        need = {f"floor/alive/{j}" for j in peers}
        seen: set[str] = set()
        while not need <= seen:
            seen.add(live.get(timeout=30))
        pubs = {j: session.declare_publisher(f"floor/{i}/{j}", congestion_control=zenoh.CongestionControl.BLOCK,
                                             express=True) for j in peers}
        pad = b"x" * size
        buf: dict[int, int] = {}

        def wait_round(r: int, k: int) -> None:
            while buf.get(r, 0) < k:
                _key, d = q.get(timeout=30)
                rr = int.from_bytes(d[:4], "little")
                buf[rr] = buf.get(rr, 0) + 1
            del buf[r]

        warm = 20
        start = cpu0 = main0 = 0.0
        for r in range(count + warm):
            if r == warm:
                start, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
            head = r.to_bytes(4, "little")
            if kind == "ring":
                for p in pubs.values():
                    p.put(head + pad)
                wait_round(r, len(peers))
            elif i == 0:
                wait_round(r, len(peers))
                for p in pubs.values():
                    p.put(head + pad)
            else:
                pubs[0].put(head + pad)
                wait_round(r, 1)
        per = (time.perf_counter() - start) / count
        cpu, main = (time.process_time() - cpu0) / count, (time.thread_time() - main0) / count
        time.sleep(0.3)  # let the neighbours finish their last round before this session goes
    finally:
        session.close()
    # cpu: this process's CPU time (every thread: Zenoh's as well) per round, main_cpu: its main thread's
    return {"kind": kind, "n": n, "i": i, "count": count, "per_round_s": per, "cpu_per_round_s": cpu,
            "main_cpu_per_round_s": main}


def run_floor(kind: str, n: int, count: int = 1000, size: int = 128, timeout: float = 120.0,
              lowlatency: bool = True) -> dict:
    """Spawn the n processes of `floor(kind, ...)`; the result of process 0."""

    eps = ",".join(f"tcp/127.0.0.1:{p}" for p in free_ports(n))
    procs = [subprocess.Popen([sys.executable, str(TOOL), "floor", "--kind", kind, "--i", str(i),
                               "--endpoints", eps, "--count", str(count), "--size", str(size)]
                              + ([] if lowlatency else ["--usual-transport"]),
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                              start_new_session=True, text=True) for i in range(n)]
    try:
        out, _ = procs[0].communicate(timeout=timeout)
        for p in procs[1:]:
            p.wait(timeout=30)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
    return json.loads(out.strip().splitlines()[-1])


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
    p = sub.add_parser("pingpong")
    p.add_argument("--role", choices=["ping", "pong"], required=True)
    p.add_argument("--listen", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--no-express", action="store_true")
    p = sub.add_parser("sizes")
    p.add_argument("sizes", type=int, nargs="+")
    p.add_argument("--usual-transport", action="store_true", help="without Zenoh's low-latency transport")
    p = sub.add_parser("floor")
    p.add_argument("--kind", choices=["ring", "env"], required=True)
    p.add_argument("--i", type=int, required=True)
    p.add_argument("--endpoints", required=True, help="comma-separated, one per process")
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--usual-transport", action="store_true", help="without Zenoh's low-latency transport")
    a = ap.parse_args(argv)
    if a.cmd == "floor":
        res = floor(a.kind, a.i, a.endpoints.split(","), a.count, a.size, not a.usual_transport)
    elif a.cmd == "sizes":
        res = sizes(a.sizes, not a.usual_transport)
    elif a.cmd == "intruder":
        res = intruder(a.run_config, a.connect, a.user, a.password, a.publish, a.duration, a.link_wait)
    elif a.cmd == "fuzz":
        res = fuzz(a.run_config, a.count, a.seed)
    else:
        res = pingpong(a.role, a.listen, a.connect, a.count, a.size, not a.no_express)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["LaunchedRun", "RUN_CONFIG_FILE", "build_fuzz", "pid_alive", "run_tool", "wait_for"]
