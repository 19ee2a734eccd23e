"""Per-message cost of a fate: FaultyLinks.send (null inner links, manual clock) or the in-memory exchange.

    python -m benchmarks.bench_fate links|mem N [--print]

N sends (links) or N two-message rounds (mem) under drop, delay, jitter and duplication; --print prints the
process CPU time per send / round. Compare two trees side by side with farm-bench --vs."""
import sys
import time

import numpy as np

from momarl.agent_node.runtime.faults import FaultConfig, FaultModel, LinkFaults
from momarl.agent_node.runtime.links import FaultyLinks, ManualClock, Route
from momarl.launch.memory_exchange import InMemoryTransport


class Null:
    clock = ManualClock()
    inbound_dropped = 0
    def send(self, key, data, route=None):
        pass
    def recv(self, deadline):
        return None


what, n = sys.argv[1], int(sys.argv[2])
t0 = time.process_time()
fm = FaultModel(FaultConfig(seed=1, links=LinkFaults(drop=0.1, delay_ms=1, jitter_ms=2, duplicate=0.1)), 4, [(0, 1)])
if what == "links":
    null = Null()
    fl = FaultyLinks.__new__(FaultyLinks)
    fl.inner, fl.model, fl.delayed, fl.dropped, fl._pending = null, (lambda: fm), 0, 0, set()
    fl.recv = null.recv
    null.clock.call_at = lambda due, fn, *a: None
    for r in range(n):
        fl.send("k", b"x", Route(0, 1, 1, "alg2", r))
else:
    tr = InMemoryTransport(2, [(1,), (0,)], fm)
    p = np.zeros(3)
    for r in range(n):
        tr.exchange({0: {1: p}, 1: {0: p}}, 1, "alg2", r)

if len(sys.argv) > 3:
    unit = "send" if what == "links" else "round"
    print(f"{(time.process_time() - t0) / n * 1e6:.2f} us per {unit}")
