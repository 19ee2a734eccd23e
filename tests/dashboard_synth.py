"""Synthetic run directories for the dashboard tests: the files `momarl train` / `momarl launch` write, written
line by line by the test (no training), in the formats of launch/run.py, env_server/process.py,
agent_node/process.py and launch/supervise.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

M = 3


def config(n: int = 4, iterations: int = 6, graph: str = "ring", drop: float = 0.0, crashes=(), **env) -> dict:
    return {
        "algorithm": "distributed", "seed": 0,
        "env": {"name": "path_network", "n_agents": n, "graph": graph, "graph_radius": env.get("graph_radius"),
                "graph_seed": env.get("graph_seed", 0), "edges_file": env.get("edges_file"), "p_block": 0.5,
                "bonuses": [0.5, 1.5, 1.0], "gamma": [0.9, 0.9, 0.9]},
        "params": {"kappa": 1, "iterations": iterations, "horizon": 20, "actor_episodes": 10, "critic_episodes": 10,
                   "consensus": "algorithm2", "consensus_rounds": 40},
        "faults": {"seed": 0, "links": {"drop": drop, "delay_ms": 0.0, "jitter_ms": 0.0, "duplicate": 0.0},
                   "per_link": {}, "partitions": [], "crashes": list(crashes), "round_timeout_ms": 200.0},
        "out": "runs", "run_name": None, "progress": False,
    }


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj))
    tmp.replace(path)


def append(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(obj) + "\n")


class TrainRun:
    """An in-process run directory (momarl train)."""

    def __init__(self, run_dir: Path, n: int = 4, iterations: int = 6, drop: float = 0.0, seed: int = 0):
        self.dir = Path(run_dir)
        self.n, self.iterations = n, iterations
        self.rng = np.random.default_rng(seed)
        self.lines: list[dict] = []
        self.tallies: list[dict] = []
        write_json(self.dir / "config.json", config(n, iterations, drop=drop))

    def iteration(self, t: int, dropped: dict[tuple[int, int], int] | None = None) -> dict:
        r = self.rng
        line = {"t": t, "j_mean": (-2 + r.random(M)).tolist(), "j_se": (0.1 * r.random(M)).tolist(),
                "g_norm": float(r.random()), "lam_mean": (r.dirichlet(np.ones(M))).tolist(),
                "lam_disagreement": float(10.0 ** -r.integers(2, 16)), "wall_time": 0.06, "samples": 400,
                "messages_per_agent": 804.0, "bytes_per_agent": 62607.0, "messages_lost": 0, "values_missing": 0,
                "lam_hat_mean": [0.3, 0.3, 0.4], "consensus_disagreement": 0.0}
        self.lines.append(line)
        if dropped is not None:
            tally = {"t": t, "dropped": sorted([a, b, c] for (a, b), c in dropped.items()), "late": [],
                     "duplicated": [], "partitioned": []}
            self.tallies.append(tally)
            append(self.dir / "faults.jsonl", tally)
        append(self.dir / "metrics.jsonl", line)
        return line

    def finish(self) -> None:
        write_json(self.dir / "summary.json", {"final_J": [-2.0] * M, "final_J_se": [0.01] * M, "wall_time_s": 1.0,
                                               "final_eval": {"episodes": 500}})


class LaunchRun:
    """A multi-process run directory (momarl launch; compose=True: without the launcher's files)."""

    def __init__(self, run_dir: Path, n: int = 4, iterations: int = 6, drop: float = 0.0, crashes=(),
                 compose: bool = False, seed: int = 0, graph: str = "ring", **env):
        self.dir = Path(run_dir)
        self.n, self.iterations = n, iterations
        self.rng = np.random.default_rng(seed)
        self.reports: dict[int, dict[int, dict]] = {}  # t -> agent -> report
        cfg = config(n, iterations, graph=graph, drop=drop, crashes=crashes, **env)
        write_json(self.dir / "run_config.json", {**cfg, "network": {"run_id": "abc"}})
        if not compose:
            write_json(self.dir / "config.json", cfg)
            (self.dir / "logs").mkdir()
            write_json(self.dir / "pids.json", {"env_server": 1, **{f"agent_{i}": 2 + i for i in range(n)}})

    def ready(self) -> None:
        write_json(self.dir / "ready.json", {"run_id": "abc", "agents": self.n, "ready_after_s": 0.1, "time": 1e9})

    def env(self, t: int) -> dict:
        r = self.rng
        line = {"t": t, "j_mean": (-2 + r.random(M)).tolist(), "j_se": (0.1 * r.random(M)).tolist(), "samples": 400,
                "env_wall_time": 0.1, "begin_epoch": 1e9 + t, "first_step_epoch": 1e9 + t, "messages_sent": 84,
                "bytes_sent": 46492, "received": 84, "rejected": {}, "rejected_total": 0, "stale": 0,
                "duplicate": 0, "overflow": 0, "missing_actions": 0}
        append(self.dir / "env_metrics.jsonl", line)
        return line

    def report(self, i: int, t: int, dropped: dict[int, int] | None = None, missing_by: dict | None = None) -> dict:
        """Agent i's report of iteration t (and its fault tally: dropped[j] = messages i -> j dropped); missing_by:
        its missing messages by reason (default: 3 late)."""
        r = self.rng
        rep = {"t": t, "agent_id": i, "lambda_hat": r.dirichlet(np.ones(M)).tolist(),
               "lam": r.dirichlet(np.ones(M)).tolist(), "g_sq_norm": float(r.random() * 1e-3),
               "g_obj_sq_norms": [0.001] * M, "critic_keys": 92, "consensus_value": [0.018] * M,
               "missing": {"alg2": 3}, "agent": i, "wall_time": 1.0, "messages_sent": 804, "bytes_sent": 114096,
               "env_messages_sent": 21, "env_bytes_sent": 1544, "received": 684, "rejected": {},
               "rejected_total": 0, "stale": 0, "duplicate": 0, "overflow": 0, "round_deadline_misses": 2,
               "missing_messages": 3, "missing_by_reason": {"drop": 0, "late": 3, "gone": 0}}
        if missing_by is not None:
            rep["missing_by_reason"] = {"drop": 0, "late": 0, "gone": 0, **missing_by}
            rep["missing_messages"] = sum(missing_by.values())
        self.reports.setdefault(t, {})[i] = rep
        if dropped is not None:
            append(self.dir / "agents" / f"faults_{i}.jsonl",
                   {"t": t, "agent": i, "dropped": sorted([i, j, c] for j, c in dropped.items()), "late": [],
                    "duplicated": [], "partitioned": []})
        append(self.dir / "agents" / f"agent_{i}.jsonl", rep)
        return rep

    def skipped(self, i: int, t: int, restored_from: int) -> None:
        append(self.dir / "agents" / f"agent_{i}.jsonl",
               {"t": t, "agent": i, "skipped": True, "restored_from": restored_from})

    def event(self, rec: dict) -> None:
        append(self.dir / "faults.jsonl", {**rec, "time": 1e9 + 100})

    def crash(self, i: int, t: int, restart_after_s=2.0) -> None:
        self.event({"t": t, "event": "crash", "agent": i, "scheduled": True, "signal": "SIGKILL", "pid": 99,
                    "restart_after_s": restart_after_s})

    def restart(self, i: int, t: int) -> None:
        self.event({"t": t, "event": "restart", "agent": i, "pid": 100, "attempt": 1})

    def agent_done(self, i: int, lost: bool = False) -> None:
        write_json(self.dir / "agents" / f"agent_{i}.summary.json", {"agent": i, "lost": lost} if lost else
                   {"agent": i, "t_hat": 3, "counters": {}, "rejected": {}, "startup_s": 0.1})

    def env_done(self) -> None:
        write_json(self.dir / "env_server.summary.json", {"wall_time_s": 10.0, "rejected": {}, "counters": {}})

    def finish(self) -> None:
        write_json(self.dir / "summary.json", {"final_J": [-2.0] * M, "final_J_se": [0.01] * M, "wall_time_s": 10.0,
                                               "final_eval": {"episodes": 500}})

    def full_iteration(self, t: int, dropped: dict[tuple[int, int], int] | None = None, absent=()) -> None:
        """The env line and every agent's report of iteration t (dropped: per directed link)."""
        self.env(t)
        for i in range(self.n):
            if i in absent:
                continue
            mine = None
            if dropped is not None:
                mine = {b: c for (a, b), c in dropped.items() if a == i}
            self.report(i, t, mine)
