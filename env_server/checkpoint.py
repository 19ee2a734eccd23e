"""The env server's checkpoint: crash and restart of the env server, and resuming a whole run (docs/PROTOCOL.md,
"Crash and restart").

The env server's checkpoint, `<run_dir>/env_checkpoint.msgpack`, is written (temp file + fsync + rename) once
every agent's s_0 request of iteration t has come and before the server steps t: the RNG state of its
EnvServerCore before t, t itself, its env_metrics.jsonl line of t - 1 (so that a kill between the checkpoint and
that line loses nothing) and how often it was restarted. Since an agent sends its s_0 request of t only after its
own checkpoint of t - 1 is on disk, that checkpoint names an iteration every process can redo: each agent holds
its state after t - 1 (as its newest checkpoint or the one before it).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime import wire
from momarl.agent_node.runtime.checkpoint_format import rng_state_text, unpack_checkpoint, version_stamp
from momarl.agent_node.runtime.rundir import atomic_write

ENV_CHECKPOINT_FORMAT = 1


def write_env_checkpoint(path: Path, run_id: str, next_t: int, rng: np.random.Generator, line: dict | None,
                         restarts: int) -> None:
    atomic_write(Path(path), wire.pack({
        "format": ENV_CHECKPOINT_FORMAT, "version": version_stamp(), "run_id": run_id, "next_t": int(next_t),
        "rng": rng_state_text(rng), "line": None if line is None else json.dumps(line), "restarts": int(restarts)}))


def load_env_checkpoint(path: Path, run_id: str) -> dict | None:
    """The env server's checkpoint, None if there is none. Raises ValueError if it is unreadable or belongs to
    another run or version."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    ck = unpack_checkpoint(data, str(path), "env", ENV_CHECKPOINT_FORMAT, "next_t")
    if ck.get("run_id") != run_id:
        raise ValueError(f"{path} belongs to run {ck.get('run_id')}, not {run_id}")
    ck["line"] = None if ck.get("line") is None else json.loads(ck["line"])
    return ck
