"""The iteration record (one line of metrics.jsonl) and the merger that builds it from a run's own files.

`build_iteration_record` is the one place the record is computed: the in-process engines call it with their agents'
reports; a multi-process run's record comes from the env server's line of env_metrics.jsonl and the agents' lines
of agents/agent_<i>.jsonl through `launched_record`, which the launcher and `momarl finalize` (`MetricsMerger`) and
the dashboard use alike. `merge_iteration` adds the network line of net_metrics.jsonl; `network_totals` the
"network" section of summary.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from momarl.agent_node.runtime.process_frame import MISSING_REASONS
from momarl.agent_node.runtime.rundir import JsonlTail, RunDir


@dataclass
class IterationRecord:
    """One line of metrics.jsonl."""

    t: int
    j_mean: list[float]  # per objective: estimate of J^m(theta_t) from the B actor episodes
    j_se: list[float]  # its standard error
    g_norm: float  # ||g_t||_2 over all agents, g_t = sum_m lambda_t^m g_t^m
    lam_mean: list[float]  # mean over agents of lambda_{i,t}
    lam_disagreement: float  # max_i ||lambda_hat_i - mean_j lambda_hat_j||_1
    wall_time: float  # seconds spent in this iteration
    samples: int  # joint environment steps used in this iteration
    messages_per_agent: float  # agent-to-agent messages sent per agent in this iteration (mean)
    bytes_per_agent: float  # agent-to-agent payload bytes sent per agent in this iteration (mean)
    messages_lost: int = 0  # messages dropped, partitioned or late (injected faults) in this iteration
    values_missing: int = 0  # neighbour values an agent had to do without at a round deadline (all agents)
    lam_hat_mean: list[float] | None = None  # mean over agents of lambda-hat_{i,t}
    consensus_disagreement: float = 0.0  # max_i |v_i - mean v|_inf / |mean v|_inf of the last averaged value
    lam_spread: float = 0.0  # max_i ||lambda_{i,t} - mean_j lambda_{j,t}||_1: how far the agents' own weights agree

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def build_iteration_record(t: int, j_mean, j_se, samples: int, reports: list[dict], wall_time: float,
                           messages_per_agent: float, bytes_per_agent: float, messages_lost: int) -> IterationRecord:
    """One metrics line from the env server's returns and every agent's report (both engines use this).

    reports[i]: lambda_hat, lam, g_sq_norm, missing (dict of counts), consensus_value (or None).
    """
    lam_hat = np.array([r["lambda_hat"] for r in reports], dtype=np.float64)
    lam = np.array([r["lam"] for r in reports], dtype=np.float64)
    return IterationRecord(
        t=t,
        j_mean=[float(x) for x in j_mean],
        j_se=[float(x) for x in j_se],
        g_norm=float(np.sqrt(sum(float(r["g_sq_norm"]) for r in reports))),
        lam_mean=lam.mean(axis=0).tolist(),
        lam_disagreement=float(np.abs(lam_hat - lam_hat.mean(axis=0)).sum(axis=1).max()),
        wall_time=float(wall_time),
        samples=int(samples),
        messages_per_agent=float(messages_per_agent),
        bytes_per_agent=float(bytes_per_agent),
        messages_lost=int(messages_lost),
        values_missing=int(sum(sum(r["missing"].values()) for r in reports)),
        lam_hat_mean=lam_hat.mean(axis=0).tolist(),
        consensus_disagreement=consensus_disagreement([r.get("consensus_value") for r in reports]),
        lam_spread=float(np.abs(lam - lam.mean(axis=0)).sum(axis=1).max()),
    )


def consensus_disagreement(values: list) -> float:
    """Relative spread of what the agents agreed on: max_i |v_i - mean v|_inf / |mean v|_inf."""
    if not values or any(v is None for v in values):
        return 0.0
    v = np.stack([np.asarray(x, dtype=np.float64).ravel() for x in values])
    mean = v.mean(axis=0)
    scale = float(np.abs(mean).max())
    return float(np.abs(v - mean).max() / scale) if scale > 0 else 0.0


class MetricsMerger:
    """Follows a launched run's process files (env_metrics.jsonl, agents/agent_<i>.jsonl) and joins the env server's
    line and the N agent reports of each iteration into one IterationRecord (the launcher, `momarl finalize`).
    What the processes have got to (env_t, reported) is the launcher's supervisor's view too."""

    def __init__(self, run_dir: Path, n: int):
        self.n = n
        files = RunDir(run_dir)
        self.env_tail = JsonlTail(files.env_metrics)
        self.agent_tails = [JsonlTail(files.agent_report(i)) for i in range(n)]
        self.env: dict[int, dict] = {}
        self.agents: dict[int, dict[int, dict]] = {}
        self.next_t = 1
        self.gone: set[int] = set()  # agents dead for good: not waited for (launch.supervise)
        self.env_t = 0  # the newest iteration the env server finished
        self.reported = [0] * n  # the newest iteration each agent reported (or sat out)
        self._new_env: list[dict] = []

    def read(self) -> None:
        """Take in the lines the processes appended since the last read (a resumed run's: from next_t)."""
        for e in self.env_tail.read():
            self.env_t = max(self.env_t, int(e["t"]))
            if e["t"] >= self.next_t:
                self.env[e["t"]] = e
                self._new_env.append(e)
        for i, tail in enumerate(self.agent_tails):
            for r in tail.read():
                self.reported[i] = max(self.reported[i], int(r["t"]))
                if r["t"] >= self.next_t:
                    self.agents.setdefault(r["t"], {})[i] = r

    def poll(self) -> tuple[list[dict], list[IterationRecord], list[dict]]:
        """-> (env lines taken in since the last poll, newly complete records, their network lines) in order of t.

        An iteration is complete when every agent reported it, sat it out (a restarted agent's "skipped" line)
        or is gone for good; the record is built from the reports of the agents that took part."""
        self.read()
        new_env, self._new_env = self._new_env, []
        records, nets = [], []
        while self.next_t in self.env and all(i in self.agents.get(self.next_t, {}) or i in self.gone
                                              for i in range(self.n)):
            t = self.next_t
            got = self.agents.pop(t, {})
            reports = [got[i] for i in sorted(got) if not got[i].get("skipped")]
            env = self.env.pop(t)
            self.next_t += 1
            if not reports:
                continue  # no agent took part (all dead): nothing to merge
            rec, net = merge_iteration(env, reports)
            net["agents_absent"] = [i for i in range(self.n) if i not in got or got[i].get("skipped")]
            records.append(rec)
            nets.append(net)
        return new_env, records, nets


# The keys of an agent's report line that its iteration record is built from (build_iteration_record and
# launched_record read these and nothing else).
RECORD_REPORT_KEYS = ("lambda_hat", "lam", "g_sq_norm", "missing", "consensus_value", "wall_time", "messages_sent",
                      "bytes_sent", "missing_messages")


def launched_record(env: dict, reports: list[dict]) -> IterationRecord:
    """A multi-process run's record of one iteration: the env server's line and the reports of the agents that
    took part (every key of RECORD_REPORT_KEYS)."""
    n = len(reports)
    return build_iteration_record(
        env["t"], env["j_mean"], env["j_se"], env["samples"], reports,
        wall_time=max(r["wall_time"] for r in reports),
        messages_per_agent=sum(r["messages_sent"] for r in reports) / n,
        bytes_per_agent=sum(r["bytes_sent"] for r in reports) / n,
        messages_lost=sum(r["missing_messages"] for r in reports),
    )


def merge_iteration(env: dict, reports: list[dict]) -> tuple[IterationRecord, dict]:
    """-> (the metrics.jsonl record, the net_metrics.jsonl line) of one iteration of a multi-process run."""
    n = len(reports)
    rec = launched_record(env, reports)
    rtt_p50 = [r["env_rtt_s"].get("p50") for r in reports if r.get("env_rtt_s")]
    net = {
        "t": env["t"],
        "messages_per_agent": rec.messages_per_agent,
        "bytes_per_agent": rec.bytes_per_agent,
        "env_messages_per_agent": sum(r["env_messages_sent"] for r in reports) / n,
        "env_bytes_per_agent": sum(r["env_bytes_sent"] for r in reports) / n,
        "env_server_messages_sent": env["messages_sent"],
        "env_server_bytes_sent": env["bytes_sent"],
        "rejected_agents": [r["rejected_total"] for r in reports],
        "rejected_env_server": env["rejected_total"],
        "rejected_total": sum(r["rejected_total"] for r in reports) + env["rejected_total"],
        "rejected_by_reason": sum_dicts([r["rejected"] for r in reports] + [env["rejected"]]),
        "stale": sum(r["stale"] for r in reports) + env["stale"],
        "duplicate": sum(r["duplicate"] for r in reports) + env["duplicate"],
        "round_deadline_misses": sum(r["round_deadline_misses"] for r in reports),
        "missing_messages": sum(r["missing_messages"] for r in reports),
        "missing_by_reason": sum_dicts([r.get("missing_by_reason", {}) for r in reports]),
        "missing_actions": env["missing_actions"],
        "inbound_dropped": sum(r.get("inbound_dropped", 0) for r in reports) + env.get("inbound_dropped", 0),
        "agent_missing": sum_dicts([r["missing"] for r in reports]),
        "env_rtt_p50_s": float(np.median(rtt_p50)) if rtt_p50 else None,
        "env_rtt_max_s": max((r["env_rtt_s"].get("max", 0.0) for r in reports if r.get("env_rtt_s")), default=None),
        "env_wall_time": env["env_wall_time"],
    }
    return rec, net


def sum_dicts(ds: list[dict]) -> dict:
    out: dict = {}
    for d in ds:
        for k, v in d.items():
            out[k] = out.get(k, 0) + v
    return out


def network_totals(run_dir: Path, n: int) -> dict:
    files = RunDir(run_dir)
    agents = [json.loads(files.agent_summary(i).read_text()) for i in range(n)]
    env = json.loads(files.env_summary.read_text())
    return {
        "rejected_agents": [sum(a["rejected"].values()) for a in agents],
        "rejected_env_server": sum(env["rejected"].values()),
        "rejected_by_reason": sum_dicts([a["rejected"] for a in agents] + [env["rejected"]]),
        "stale": sum(a["counters"].get("stale", 0) for a in agents) + env["counters"].get("stale", 0),
        "round_deadline_misses": sum(a["counters"].get("round_deadline_misses", 0) for a in agents),
        "missing_messages": sum(a["counters"].get("missing_messages", 0) for a in agents),
        "missing_by_reason": {k: sum(a["counters"].get("missing_" + k, 0) for a in agents) for k in MISSING_REASONS},
        "missing_actions": env["counters"].get("missing_actions", 0),
        "inbound_dropped": sum(a["counters"].get("inbound_dropped", 0) for a in agents)
        + env["counters"].get("inbound_dropped", 0),
        "agent_startup_s": [a["startup_s"] for a in agents],
    }
