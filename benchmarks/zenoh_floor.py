"""The transport floor of the multi-process runtime: raw Zenoh between processes, with its session settings.

`python benchmarks/zenoh_floor.py pingpong|floor|sizes ...` runs one of them as its own OS process (its own Zenoh
session) and prints one JSON line with what it measured; `run_floor` (imported by benchmarks/bench_zenoh.py)
spawns the processes of one floor. This file imports nothing of benchmarks/: it runs as a script.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime.process_frame import configure_zenoh_runtime
from momarl.agent_node.runtime.runconfig import free_ports
from momarl.agent_node.runtime.sessions import _base, open_session

TOOL = Path(__file__).resolve()  # run as a script in its own process: `python TOOL ...`


# ----------------------------------------------------------------------------- message sizes over a transport
def sizes(sizes_: list[int], lowlatency: bool, settle_s: float = 1.0) -> dict:
    """For each size: a fresh pair of sessions on loopback (with Zenoh's low-latency transport or the usual one),
    a message of that size and a small one after it. -> per size: whether each arrived (a link that the large
    message closed loses the small one too). Why runconfig.LOWLATENCY_MAX_BYTES is what it is."""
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
    has it: runconfig.read_run_config; lowlatency=False for the usual one). -> per-round (per-step) seconds,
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
    ap = argparse.ArgumentParser(prog="python benchmarks/zenoh_floor.py")
    sub = ap.add_subparsers(dest="cmd", required=True)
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
    else:
        res = pingpong(a.role, a.listen, a.connect, a.count, a.size, not a.no_express)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
