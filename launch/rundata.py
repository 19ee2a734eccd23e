"""What a run directory holds, read incrementally: the data model of the dashboard.

`RunData(run_dir).poll()` reads what is new in every file of the run (each JSON-lines file from where it was left,
whole lines only, starting over when a file is replaced: agent_node.runtime.rundir.JsonlTail; each JSON file again
when it changed: JsonFile) and keeps it by iteration. It knows the three kinds of run directory:
  train     (`momarl train`, in-process): config.json, metrics.jsonl, faults.jsonl, summary.json
  launch    (`momarl launch`): run_config.json, env_metrics.jsonl, agents/agent_<i>.jsonl, agents/faults_<i>.jsonl,
            agents/agent_<i>.summary.json, ready.json, pids.json, logs/, and faults.jsonl (the launcher's crash and
            restart events), metrics.jsonl, summary.json
  compose   (`momarl compose` containers): the launch files without the launcher's (no pids.json, logs/,
            faults.jsonl or metrics.jsonl until `momarl finalize`)
For a multi-process run the iteration records come from the processes' own files (env_metrics.jsonl and the
agents' reports) through launch.record.launched_record, the function that builds metrics.jsonl, so a compose run
reads as a launched one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from momarl.agent_node.runtime.process_frame import MISSING_REASONS
from momarl.agent_node.runtime.rundir import JsonFile, JsonlTail, RunDir
from momarl.coordinator_free.graph import build_graph, parse_edge_list

from .record import RECORD_REPORT_KEYS, launched_record


class TextScan:
    """Whether a (log) file contains a marker, read incrementally."""

    def __init__(self, path: Path, marker: bytes):
        self.path, self.marker = Path(path), marker
        self._pos = 0
        self.found = False

    def poll(self) -> bool:
        if self.found:
            return True
        try:
            with open(self.path, "rb") as f:
                f.seek(max(0, self._pos - len(self.marker)))
                data = f.read()
        except OSError:
            return False
        self._pos = max(0, self._pos - len(self.marker)) + len(data)
        self.found = self.marker in data
        return self.found


def graph_of(config: dict, run_dir: Path):
    """The communication graph of a run's config dict (coordinator_free.graph), or None if it cannot be built."""
    env = config.get("env") or {}
    n, kind = int(env.get("n_agents", 0) or 0), env.get("graph", "ring")
    if n < 1:
        return None
    edges = None
    if kind == "edges":
        src = env.get("edges_file")
        for p in ([Path(src), run_dir / Path(src).name] if src else []):
            try:
                edges = parse_edge_list(p.read_text())
                break
            except (OSError, ValueError):
                continue
        if edges is None:
            return None
    try:
        return build_graph(kind, n, radius=env.get("graph_radius"), seed=int(env.get("graph_seed") or 0),
                           edges=edges)
    except (ValueError, TypeError):
        return None


def _missing_by(v) -> dict | None:
    if not isinstance(v, dict):
        return None
    return {k: int(v.get(k, 0) or 0) for k in MISSING_REASONS}


# A report line's keys of RECORD_REPORT_KEYS that it lacks (a file of another version, a hand-written one) count as
# nothing; without lambda_hat a report takes no part in its iteration's aggregate.
_REPORT_DEFAULTS = {"g_sq_norm": 0.0, "missing": {}, "consensus_value": None, "wall_time": 0.0, "messages_sent": 0,
                    "bytes_sent": 0, "missing_messages": 0}


@dataclass
class Report:
    """What is kept of one agent report line (agents/agent_<i>.jsonl)."""

    skipped: bool
    line: dict | None = None  # its RECORD_REPORT_KEYS: what its iteration record is built from
    missing_by: dict | None = None  # why (MISSING_REASONS -> count); None in reports written without it

    @property
    def lam(self) -> list | None:
        return self.line.get("lam") if self.line else None

    @property
    def lambda_hat(self) -> list | None:
        return self.line.get("lambda_hat") if self.line else None

    @property
    def messages(self) -> int:
        return int(self.line.get("messages_sent") or 0) if self.line else 0

    @property
    def missing(self) -> int:
        return int(self.line.get("missing_messages") or 0) if self.line else 0


@dataclass
class Aggregate:
    """One iteration of a multi-process run as its agents reported it."""

    g_norm: float
    lam_mean: list
    lam_disagreement: float
    lam_spread: float  # max_i ||lambda_i - mean_j lambda_j||_1 of the agents' own weights (IterationRecord.lam_spread)
    absent: list  # agents without a report of it, or that sat it out


class AgentFaultFiles:
    """The agents' fault files (agents/faults_<i>.jsonl) read as one, incrementally: each agent's tally line per
    iteration, and the fault_override events, one per iteration and version, with the agents that applied it (an
    override whose iteration had passed applies at each agent's next boundary). The one reader of these files:
    the launcher's faults.jsonl (launch.supervise.FaultHistory) and the dashboard (RunData) both use it."""

    def __init__(self, files: RunDir, n: int):
        self._tails = [JsonlTail(files.agent_faults(i)) for i in range(n)]
        self.tallies: list[dict[int, dict]] = [{} for _ in range(n)]  # agent -> t -> its tally line
        self.overrides: dict[tuple[int, int], dict] = {}  # (t, version) -> the event, its "agents" in arrival order

    def poll(self) -> bool:
        """Read what is new; True if anything changed."""
        changed = False
        for i, tail in enumerate(self._tails):
            recs = tail.read()
            if tail.reset:
                self.tallies[i].clear()
            for r in recs:
                t = int(r["t"])
                if r.get("event") == "fault_override":
                    v = int(r["version"])
                    ev = self.overrides.setdefault((t, v), {"t": t, "event": "fault_override", "version": v,
                                                            "faults": r.get("faults"), "agents": []})
                    if i not in ev["agents"]:
                        ev["agents"].append(i)
                elif "event" not in r:
                    self.tallies[i][t] = r
            changed |= bool(recs) or tail.reset
        return changed

    def iterations(self) -> set[int]:
        return {t for per_t in self.tallies for t in per_t} | {t for t, _ in self.overrides}

    @property
    def bad_lines(self) -> int:
        return sum(t.bad_lines for t in self._tails)


class RunData:
    """One run directory, followed: `poll()` reads what is new; the attributes hold everything read so far."""

    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.name = self.run_dir.name
        self.version = 0  # +1 whenever poll() read something new
        self.config: dict | None = None  # config.json (or run_config.json without its network section)
        self.kind = "unknown"  # train, launch or compose, once the config is read
        self.graph = None
        self.n = 0
        f = self.files = RunDir(self.run_dir)
        self._cfg_json = JsonFile(f.config)
        self._run_cfg_json = JsonFile(f.run_config)
        self.summary = JsonFile(f.summary)
        self.env_summary = JsonFile(f.env_summary)
        self.ready = JsonFile(f.ready)
        self._metrics = JsonlTail(f.metrics)
        self._faults = JsonlTail(f.faults)
        self._env = JsonlTail(f.env_metrics)
        self.metrics: dict[int, dict] = {}  # train: t -> metrics line
        self.env_lines: dict[int, dict] = {}  # multi-process: t -> env server line
        self.reports: list[dict[int, Report]] = []  # agent -> t -> report
        self.agent_faults: AgentFaultFiles | None = None  # the agents' tallies and overrides (multi-process)
        self.run_faults: list[dict] = []  # faults.jsonl lines, in order
        self.agent_summaries: list[JsonFile] = []
        self.agent_ready_logs: list[TextScan] = []
        self._agent_lines: list[JsonlTail] = []
        self._agg: dict[int, Aggregate] = {}

    # ------------------------------------------------------------------ reading
    def _load_config(self) -> bool:
        rc = self._run_cfg_json.read()
        cfg = rc if rc is not None else self._cfg_json.read()
        if cfg is None:
            return False
        if self.config is not None:
            return True
        self.config = {k: v for k, v in cfg.items() if k != "network"}
        multi = rc is not None
        self.kind = ("launch" if self._launched() else "compose") if multi else "train"
        env = self.config.get("env") or {}
        self.graph = graph_of(self.config, self.run_dir)
        self.n = self.graph.n if self.graph is not None else int(env.get("n_agents", 0) or 0)
        if multi:
            f = self.files
            self.reports = [{} for _ in range(self.n)]
            self.agent_faults = AgentFaultFiles(f, self.n)
            self._agent_lines = [JsonlTail(f.agent_report(i)) for i in range(self.n)]
            self.agent_summaries = [JsonFile(f.agent_summary(i)) for i in range(self.n)]
            self.agent_ready_logs = [TextScan(f.process_log(f"agent_{i}"), b"ready after") for i in range(self.n)]
        return True

    def _launched(self) -> bool:
        return self.files.pids.exists() or self.files.logs.is_dir()

    def poll(self) -> bool:
        """Read whatever is new in the run directory. True if anything changed."""
        had_config = self.config is not None
        if not self._load_config():
            return False
        changed = not had_config
        if self.kind == "train":
            recs = self._metrics.read()
            if self._metrics.reset:
                self.metrics.clear()
            for r in recs:
                if "t" in r:
                    self.metrics[int(r["t"])] = r
            changed |= bool(recs) or self._metrics.reset
        else:
            if self.kind == "compose" and self._launched():
                self.kind = "launch"
            changed |= self._poll_multi()
        recs = self._faults.read()
        if self._faults.reset:
            self.run_faults.clear()
        self.run_faults.extend(recs)
        changed |= bool(recs) or self._faults.reset
        for jf in [self.summary, self.env_summary, self.ready, *self.agent_summaries]:
            before = jf.value
            changed |= jf.read() != before
        if changed:
            self.version += 1
        return changed

    def _poll_multi(self) -> bool:
        recs = self._env.read()
        if self._env.reset:
            self.env_lines.clear()
        for r in recs:
            self.env_lines[int(r["t"])] = r
        changed = bool(recs) or self._env.reset
        changed |= self.agent_faults.poll()
        for i in range(self.n):
            changed |= self._poll_reports(i)
            if not self.agent_ready_logs[i].found:
                changed |= self.agent_ready_logs[i].poll()
        return changed

    def _poll_reports(self, i: int) -> bool:
        tail = self._agent_lines[i]
        recs = tail.read()
        if tail.reset:
            self.reports[i].clear()
            self._agg.clear()
        for r in recs:
            t = int(r["t"])
            if r.get("skipped"):
                self.reports[i][t] = Report(True)
            else:
                self.reports[i][t] = Report(False, {k: r.get(k, _REPORT_DEFAULTS.get(k)) for k in RECORD_REPORT_KEYS},
                                            _missing_by(r.get("missing_by_reason")))
            self._agg.pop(t, None)  # a late report changes that iteration's aggregate
        return bool(recs) or tail.reset

    @property
    def bad_lines(self) -> int:
        """Lines of the JSON-lines files read that were no JSON object."""
        return (sum(t.bad_lines for t in [self._metrics, self._faults, self._env, *self._agent_lines])
                + (self.agent_faults.bad_lines if self.agent_faults is not None else 0))

    # ------------------------------------------------------------------ what it says
    @property
    def iterations_total(self) -> int:
        return int(((self.config or {}).get("params") or {}).get("iterations", 0) or 0)

    @property
    def env_t(self) -> int:
        """The newest iteration the env server finished (multi-process)."""
        return max(self.env_lines, default=0)

    def status(self) -> str:
        if self.config is None:
            return "empty"
        if self.summary.value is not None:
            return "finished"
        if self.kind == "train":
            return "running" if self.metrics else "starting"
        if self.env_summary.value is not None and all(a.value is not None for a in self.agent_summaries):
            return "finalizing"  # every process is done; `momarl finalize` (or the launcher) writes the results
        return "running" if self.env_lines else "starting"

    def events(self) -> list[dict]:
        """Crash, restart and fault-override events in order of t (the launcher's and the agents' files)."""
        out, versions = [], set()
        for r in self.run_faults:
            if "event" in r:
                out.append(dict(r))
                if r["event"] == "fault_override":
                    versions.add(r.get("version"))
        for (_, v), ev in sorted(self.agent_faults.overrides.items() if self.agent_faults is not None else ()):
            if v not in versions:
                out.append({**ev, "agents": sorted(ev["agents"])})
        out.sort(key=lambda e: (int(e.get("t", 0)), e.get("time") or 0.0))
        return out

    def tallies(self) -> dict[int, list[dict]]:
        """t -> the fault tally lines of that iteration (one per sender for multi-process runs, one for train)."""
        out: dict[int, list[dict]] = {}
        if self.kind == "train":
            for r in self.run_faults:
                if "event" not in r and "t" in r:
                    out.setdefault(int(r["t"]), []).append(r)
        else:
            for per_t in self.agent_faults.tallies if self.agent_faults is not None else ():
                for t, r in per_t.items():
                    out.setdefault(t, []).append(r)
        return out

    def aggregate(self, t: int, final: bool) -> Aggregate | None:
        """Iteration t of a multi-process run from the env server's line and the reports of the agents that took
        part: g_norm, lam_mean and lam_disagreement of its metrics.jsonl record (launch.record.launched_record).
        final: keep it (no report of t is still to come)."""
        if t in self._agg:
            return self._agg[t]
        got = [per_t[t] for per_t in self.reports if t in per_t]
        reps = [r.line for r in got if not r.skipped and r.lambda_hat is not None]
        if not reps or t not in self.env_lines:
            return None
        try:
            rec = launched_record(self.env_lines[t], reps)
        except (KeyError, TypeError, ValueError):  # a report or env line without the keys of a record
            return None
        agg = Aggregate(
            g_norm=rec.g_norm, lam_mean=rec.lam_mean, lam_disagreement=rec.lam_disagreement,
            lam_spread=rec.lam_spread,
            absent=[i for i in range(self.n) if t not in self.reports[i] or self.reports[i][t].skipped],
        )
        if final:
            self._agg[t] = agg
        return agg
