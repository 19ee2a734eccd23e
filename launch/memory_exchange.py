"""In-memory transport for the in-process engine: delivers one round of neighbour messages.

Every payload goes through the wire codec (agent_node.runtime.wire), so byte counts are real and the
receiver gets exactly what a network peer would.
"""

from __future__ import annotations

import numpy as np

from momarl.agent_node.runtime import wire


class InMemoryTransport:
    def __init__(self, n_agents: int, neighbours: list[tuple[int, ...]], fault_model=None):
        self.n_agents = n_agents
        self.fault_model = fault_model  # agent_node.runtime.faults.FaultModel or None
        self._neighbours = [set(nb) for nb in neighbours]
        self.messages_sent = np.zeros(n_agents, dtype=np.int64)
        self.bytes_sent = np.zeros(n_agents, dtype=np.int64)

    def exchange(self, outgoing: dict[int, dict[int, object]], t: int = 0, phase: str = "",
                 rnd: int = 0) -> dict[int, dict[int, object]]:
        """outgoing[i][j] = payload from i to j -> inbox[j][i] = decoded payload (absent if lost)."""
        faults = self.fault_model
        inbox: dict[int, dict[int, object]] = {i: {} for i in outgoing}
        if faults is not None:
            deadline = faults.config.round_timeout_ms / 1000.0

            def deliver(i: int, j: int, data: bytes) -> None:
                box = inbox.setdefault(j, {})
                if i not in box:  # a second copy is the same message
                    box[i] = wire.unpack(data)

            def delayed(d: float, i: int, j: int, data: bytes) -> None:
                if d <= deadline:  # a copy delayed past the deadline: the receiver's round closes without it
                    deliver(i, j, data)
        for i, per_dest in outgoing.items():
            encoded: dict[int, bytes] = {}  # a payload broadcast to several neighbours is encoded once
            for j, payload in per_dest.items():
                if j not in self._neighbours[i]:
                    raise ValueError(f"agent {i} tried to send to non-neighbour {j}")
                data = encoded.get(id(payload))
                if data is None:
                    data = encoded[id(payload)] = wire.pack(payload)
                self.messages_sent[i] += 1
                self.bytes_sent[i] += len(data)
                if faults is None:
                    inbox.setdefault(j, {})[i] = wire.unpack(data)
                else:  # lost, partitioned or late: the receiver's round closes without it
                    faults.apply(i, j, t, phase, rnd, deliver, delayed, i, j, data)
        return inbox
