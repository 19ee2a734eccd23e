"""`momarl dashboard RUN_DIR... [--port P]`: a live web page of one or more runs.

    momarl dashboard runs/distributed-N10-ring-k1-T300-s0 [--port 8765] [--host 127.0.0.1]
    momarl dashboard runs/          # a folder of runs: every run in it (new ones appear as they start)
    momarl dashboard STUDY_DIR      # a `momarl study` folder: its cells with their state, the comparison plots

Two parts, kept apart:

- The data model: what a run directory holds, read incrementally (`launch.rundata.RunData`: the three kinds of
  run directory, train, launch and compose, and for multi-process runs the iteration records built from the
  processes' own files by the function that builds metrics.jsonl, so a compose run shows the same page as a
  launched one); the page of one run (`RunReader`: its agents' states, series, links and time line as one JSON
  snapshot, `RunReader.snapshot()`); the runs followed (`RunCollection`).
- The HTTP layer (`DashboardServer`): Python's http.server on 127.0.0.1 by default; `GET /` is one page (inline
  JavaScript drawing SVG by hand: no build step, no CDN, works offline), `GET /api/state?run=K` the JSON the
  page polls every second. Nothing from the run directories is served as a file. A study folder (`momarl
  study`, its state.json and runs/) adds "studies" to that JSON (every cell with its state) and
  `GET /study/<k>/comparison.png` and `curves.png`, the study report's plots.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import numpy as np

from momarl.agent_node.runtime.faults import LINK_KINDS, LOST_KEYS, TALLY_KEYS, TALLY_KINDS
from momarl.agent_node.runtime.process_frame import MISSING_REASONS
from momarl.agent_node.runtime.rundir import RunDir

from .rundata import RunData

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
KINDS = TALLY_KEYS  # the fault tally's keys (agent_node.runtime.faults.TALLY_KINDS)
LOST_KINDS = LOST_KEYS  # a copy that did not arrive in its round
MIN_POLL_S = 0.2  # the files are read at most this often, however many pages poll


class DashboardError(Exception):
    """A user mistake (missing run directory, busy port): one line, exit status 2."""


# ============================================================================ graph and layout
def layout(kind: str, n: int, edges, config_env: dict | None = None) -> list[tuple[float, float]]:
    """Node positions in [0, 1]^2 for drawing: the grid's own cells, the random geometric graph's own points, a
    circle for rings and complete graphs, a (snaking) row for lines, a spring layout for edge lists."""
    if n == 1:
        return [(0.5, 0.5)]
    if kind == "grid":
        cols = math.isqrt(n - 1) + 1
        rows = (n + cols - 1) // cols
        return [((c + 0.5) / cols, (r + 0.5) / rows) for r, c in (divmod(k, cols) for k in range(n))]
    if kind == "line":
        per_row = n if n <= 12 else math.isqrt(n - 1) + 1
        rows = (n + per_row - 1) // per_row
        pos = []
        for k in range(n):
            r, c = divmod(k, per_row)
            if r % 2:
                c = per_row - 1 - c  # snake, so that consecutive nodes stay next to each other
            pos.append(((c + 0.5) / per_row, (r + 0.5) / rows))
        return pos
    if kind == "random_geometric":
        seed = int((config_env or {}).get("graph_seed") or 0)
        pts = np.random.default_rng(seed).random((n, 2))  # coordinator_free.graph.random_geometric's points
        return [(float(x), float(1.0 - y)) for x, y in pts]
    if kind == "edges" and n <= 300:
        return _spring(n, edges)
    return [(0.5 + 0.5 * math.sin(2 * math.pi * k / n), 0.5 - 0.5 * math.cos(2 * math.pi * k / n)) for k in range(n)]


def _spring(n: int, edges, steps: int = 200) -> list[tuple[float, float]]:
    """Fruchterman-Reingold from a circle (deterministic), scaled into [0, 1]^2."""
    ang = 2 * np.pi * np.arange(n) / n
    pos = np.stack([np.sin(ang), -np.cos(ang)], axis=1)
    e = np.asarray(list(edges), dtype=np.int64).reshape(-1, 2)
    k = 2.0 / math.sqrt(n)
    temp = 0.2
    for _ in range(steps):
        d = pos[:, None, :] - pos[None, :, :]
        dist = np.maximum(np.linalg.norm(d, axis=2), 1e-6)
        disp = (d / dist[..., None] * (k * k / dist)[..., None]).sum(axis=1)
        if len(e):
            de = pos[e[:, 0]] - pos[e[:, 1]]
            le = np.maximum(np.linalg.norm(de, axis=1), 1e-6)
            f = de / le[:, None] * (le * le / k)[:, None]
            np.add.at(disp, e[:, 0], -f)
            np.add.at(disp, e[:, 1], f)
        ln = np.maximum(np.linalg.norm(disp, axis=1), 1e-9)
        pos += disp / ln[:, None] * np.minimum(ln, temp)[:, None]
        temp *= 0.98
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    pos = (pos - lo) / np.maximum(hi - lo, 1e-9)
    return [(float(x), float(y)) for x, y in pos]


def _sum_by(ds) -> dict:
    out = dict.fromkeys(MISSING_REASONS, 0)
    for d in ds:
        for k in MISSING_REASONS:
            out[k] += (d or {}).get(k, 0)
    return out


# ============================================================================ one run
def _num(x):
    """JSON has no inf/nan: None instead."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _nums(xs):
    return None if xs is None else [_num(x) for x in xs]


class RunReader:
    """The page of one run: `poll()` reads what is new in its directory (launch.rundata.RunData), `snapshot()` is
    the page's JSON."""

    def __init__(self, run_dir: Path):
        self.data = RunData(run_dir)
        self._positions: list | None = None

    def poll(self) -> bool:
        return self.data.poll()

    @property
    def positions(self) -> list:
        """Node positions of the graph's drawing (once the config is read)."""
        rd = self.data
        if self._positions is None and rd.config is not None:
            env = rd.config.get("env") or {}
            edges = rd.graph.edges if rd.graph is not None else ()
            self._positions = layout(env.get("graph", "ring"), rd.n, edges, env) if rd.n else []
        return self._positions or []

    def _degree(self, i: int) -> int:
        return self.data.graph.degree(i) if self.data.graph is not None else 0

    def _agent_states(self, events: list[dict], finished: bool) -> list[dict]:
        rd = self.data
        n, env_t = rd.n, rd.env_t
        ready_all = rd.ready.value is not None
        crashes: dict[int, list[dict]] = {}
        for e in events:
            if e.get("event") in ("crash", "restart") and "agent" in e:
                crashes.setdefault(int(e["agent"]), []).append(e)
        out = []
        for i in range(n):
            reps = rd.reports[i] if rd.kind != "train" else {}
            summ = rd.agent_summaries[i].value if rd.kind != "train" else None
            evs = crashes.get(i, [])
            n_restart = sum(1 for e in evs if e["event"] == "restart")
            n_crash = sum(1 for e in evs if e["event"] == "crash")
            done_ts = [t for t, r in reps.items() if not r.skipped]
            skipped = sorted(t for t, r in reps.items() if r.skipped)
            if rd.kind != "train" and n_restart == 0 and skipped:  # a compose restart: no launcher events
                n_restart = sum(1 for k, t in enumerate(skipped) if k == 0 or skipped[k - 1] != t - 1)
            last_t = max(reps) if reps else 0
            last = reps.get(last_t)
            rec = {"id": i, "degree": self._degree(i), "crashes": n_crash, "restarts": n_restart,
                   "t": max(done_ts, default=0), "sat_out": skipped, "lam": None, "lambda_hat": None,
                   "missing_messages": sum(r.missing for r in reps.values() if not r.skipped),
                   "missing_by_reason": _sum_by(r.missing_by for r in reps.values() if not r.skipped)}
            if done_ts:
                lr = reps[max(done_ts)]
                rec["lam"], rec["lambda_hat"] = _nums(lr.lam), _nums(lr.lambda_hat)
            if rd.kind == "train":
                t = max(rd.metrics, default=0)
                rec["t"] = t
                state = "done" if finished else "running"  # the in-process engine starts right away
            elif summ is not None:
                state = "lost" if summ.get("lost") else "done"
            elif evs and evs[-1]["event"] == "crash":
                state = "crashed"
            elif evs:  # restarted after its last crash
                crash_t = max(int(e["t"]) for e in evs if e["event"] == "crash") if n_crash else 0
                after = [t for t in reps if t >= crash_t]
                if not after:
                    state = "restarted"
                elif reps[max(after)].skipped:
                    state = "sitting_out"
                else:
                    state = "running"
            elif last is None and not ready_all:  # up and waiting at the start barrier, or not up yet
                state = "ready" if rd.agent_ready_logs[i].found else "starting"
            elif last is None:
                state = "running"  # every agent is ready: the run is in iteration 1
            elif last.skipped:
                state = "sitting_out"
            elif env_t >= last_t + 2 and not finished:
                state = "silent"  # the env server went on, this agent does not report: dead without a launcher
            else:
                state = "running"
            rec["state"] = state
            out.append(rec)
        return out

    def _series_multi(self, agents: list[dict], finished: bool) -> dict:
        rd = self.data
        env_t = rd.env_t
        down = {a["id"] for a in agents if a["state"] in ("crashed", "lost", "silent", "restarted")}
        js = {"t": [], "mean": [], "se": []}
        for t in sorted(rd.env_lines):
            e = rd.env_lines[t]
            js["t"].append(t)
            js["mean"].append(_nums(e.get("j_mean")))
            js["se"].append(_nums(e.get("j_se")))
        g = {"t": [], "g_norm": [], "lam_mean": [], "lam_disagreement": [], "lam_spread": [], "absent": []}
        for t in sorted(rd.env_lines):
            complete = all(t in rd.reports[i] or i in down for i in range(rd.n))
            if not (complete or env_t >= t + 2 or finished):
                break  # later iterations wait for this one, as in launch.record.MetricsMerger
            agg = rd.aggregate(t, final=complete or env_t >= t + 3 or finished)
            if agg is None:
                continue
            g["t"].append(t)
            g["g_norm"].append(_num(agg.g_norm))
            g["lam_mean"].append(_nums(agg.lam_mean))
            g["lam_disagreement"].append(_num(agg.lam_disagreement))
            g["lam_spread"].append(_num(agg.lam_spread))
            g["absent"].append(agg.absent)
        return {"j": js, "g": g}

    def _series_train(self) -> dict:
        rd = self.data
        js = {"t": [], "mean": [], "se": []}
        g = {"t": [], "g_norm": [], "lam_mean": [], "lam_disagreement": [], "lam_spread": [], "absent": []}
        for t in sorted(rd.metrics):
            m = rd.metrics[t]
            js["t"].append(t)
            js["mean"].append(_nums(m.get("j_mean")))
            js["se"].append(_nums(m.get("j_se")))
            g["t"].append(t)
            g["g_norm"].append(_num(m.get("g_norm")))
            g["lam_mean"].append(_nums(m.get("lam_mean")))
            g["lam_disagreement"].append(_num(m.get("lam_disagreement")))
            g["lam_spread"].append(_num(m.get("lam_spread")))  # None in records written before it was recorded
            g["absent"].append([])
        return {"j": js, "g": g}

    def _links(self, tallies: dict[int, list[dict]]) -> tuple[list[dict], dict[int, int]]:
        """Per directed link (i -> j, both directions of every graph edge): messages sent (estimated, see
        DASHBOARD.md) and the fault history's counts, over the run and in the newest iteration with a tally."""
        rd = self.data
        edges = list(rd.graph.edges) if rd.graph is not None else []
        known = {(a, b) for a, b in edges} | {(b, a) for a, b in edges}
        tot: dict[tuple[int, int], dict] = {}
        last: dict[tuple[int, int], dict] = {}
        lost_per_t: dict[int, int] = {}
        t_last = max(tallies, default=0)
        for t, lines in tallies.items():
            for ln in lines:
                for kind in KINDS:
                    for a, b, c in ln.get(kind, ()):
                        key = (int(a), int(b))
                        known.add(key)
                        d = tot.setdefault(key, dict.fromkeys(KINDS, 0))
                        d[kind] += int(c)
                        if t == t_last:
                            dl = last.setdefault(key, dict.fromkeys(KINDS, 0))
                            dl[kind] += int(c)
                        if kind in LOST_KINDS:
                            lost_per_t[t] = lost_per_t.get(t, 0) + int(c)
        sent: dict[tuple[int, int], float] = {}
        if rd.kind == "train":
            n_dir = max(1, 2 * len(edges))
            total = sum(float(m.get("messages_per_agent", 0.0)) for m in rd.metrics.values()) * rd.n
            for key in known:
                sent[key] = total / n_dir
        else:
            for i in range(rd.n):
                deg = self._degree(i)
                if deg:
                    s = sum(r.messages for r in rd.reports[i].values() if not r.skipped) / deg
                    for j in rd.graph.neighbours(i):
                        sent[(i, j)] = s
        out = []
        for a, b in sorted(known):
            d = tot.get((a, b), dict.fromkeys(KINDS, 0))
            lost = sum(d[k] for k in LOST_KINDS)
            dl = last.get((a, b), dict.fromkeys(KINDS, 0))
            s = sent.get((a, b))
            out.append({"src": a, "dst": b, "sent": None if s is None else round(s, 1), **d, "lost": lost,
                        "lost_last": sum(dl[k] for k in LOST_KINDS), "t_last": t_last,
                        "loss_share": None if not s else min(1.0, lost / s)})
        return out, lost_per_t

    def _missed_per_t(self) -> list[list[int]]:
        """[t, drop, late, gone]: the messages the agents' rounds closed without in iteration t, by why (a report
        without reasons counts its missing messages as late)."""
        rd = self.data
        per_t: dict[int, list[int]] = {}
        for reps in rd.reports:
            for t, r in reps.items():
                if r.skipped:
                    continue
                row = per_t.setdefault(t, [0] * len(MISSING_REASONS))
                by = r.missing_by if r.missing_by is not None else {"late": r.missing}
                for n, k in enumerate(MISSING_REASONS):
                    row[n] += by.get(k, 0)
        return [[t, *row] for t, row in sorted(per_t.items())]

    def brief(self) -> dict:
        rd = self.data
        if rd.kind == "train":
            t = max(rd.metrics, default=0)
        else:  # the newest iteration an agent has reported (the env server's line comes before the reports)
            t = max((t for reps in rd.reports for t, r in reps.items() if not r.skipped), default=0)
        return {"name": rd.name, "path": str(rd.run_dir), "kind": rd.kind, "status": rd.status(),
                "t": t, "iterations": rd.iterations_total, "n_agents": rd.n, "version": rd.version}

    def snapshot(self) -> dict:
        """Everything the page shows of this run, as JSON-able values."""
        rd = self.data
        snap = self.brief()
        if rd.config is None:
            return {**snap, "config": None}
        finished = snap["status"] in ("finished", "finalizing")
        events = rd.events()
        agents = self._agent_states(events, finished)
        series = self._series_train() if rd.kind == "train" else self._series_multi(agents, finished)
        links, lost_per_t = self._links(rd.tallies())
        missed = self._missed_per_t() if rd.kind != "train" else []
        env = rd.config.get("env") or {}
        params = rd.config.get("params") or {}
        faults = rd.config.get("faults") or {}
        summ = rd.summary.value or {}
        timeline = time_line(events, agents)
        ready = rd.ready.value
        started = None
        if rd.env_lines:
            started = rd.env_lines[min(rd.env_lines)].get("begin_epoch")
        elif ready:
            started = ready.get("time")
        report_ts = []
        if rd.kind != "train" and rd.n <= 64:
            for i in range(rd.n):
                report_ts.append(sorted(t for t, r in rd.reports[i].items() if not r.skipped))
        return {
            **snap,
            "config": {
                "algorithm": rd.config.get("algorithm"), "seed": rd.config.get("seed"),
                "graph": env.get("graph"), "kappa": params.get("kappa"), "horizon": params.get("horizon"),
                "actor_episodes": params.get("actor_episodes"), "consensus": params.get("consensus"),
                "consensus_rounds": params.get("consensus_rounds"), "faults": faults,
                "n_objectives": next((len(j) for j in series["j"]["mean"] if j), None),  # M of the J it shows
            },
            "graph": {"nodes": [{"id": i, "x": x, "y": y} for i, (x, y) in enumerate(self.positions)],
                      "edges": [list(e) for e in (rd.graph.edges if rd.graph is not None else ())]},
            "agents": agents,
            "agent_report_ts": report_ts,
            "links": links,
            # the fault kinds (agent_node.runtime.faults): the per-link count keys of "links", and the link parameters
            "fault_kinds": {"tally": [{"key": k.key, "lost": k.lost} for k in TALLY_KINDS],
                            "link": [{"field": k.field, "label": k.label, "unit": k.unit} for k in LINK_KINDS]},
            "lost_per_t": [[t, c] for t, c in sorted(lost_per_t.items())],
            # messages missing when their rounds closed, by why (agents' reports): [t, drop, late, gone] per
            # iteration, and the run's totals (None for train runs: the in-process engine misses only injected ones)
            "missed_per_t": missed,
            "missed_total": None if rd.kind == "train" else
            {k: sum(row[1 + n] for row in missed) for n, k in enumerate(MISSING_REASONS)},
            "series": series,
            "timeline": timeline,
            "started_epoch": started,
            "ready": ready,
            "summary": {k: summ.get(k) for k in ("final_J", "final_J_se", "wall_time_s", "final_eval")}
            if summ else None,
            "bad_lines": rd.bad_lines,
        }


def time_line(events: list[dict], agents: list[dict]) -> list[dict]:
    """The page's time line: the fault events (crash, restart, fault override) and the sat-out ranges of each
    agent, in order of t."""
    timeline = []
    for e in events:
        item = {"t": int(e.get("t", 0)), "kind": e["event"], "time": e.get("time")}
        if "agent" in e:
            item["agent"] = int(e["agent"])
        if e["event"] == "crash":
            how = "scheduled SIGKILL" if e.get("scheduled") else f"exit {e.get('exit')}"
            after = e.get("restart_after_s", None) if e.get("scheduled") else 0.0
            again = "not restarted" if e.get("scheduled") and after is None else f"restart after {after} s"
            item["text"] = f"agent {e['agent']} crashed ({how}; {again})"
        elif e["event"] == "restart":
            item["text"] = f"agent {e['agent']} restarted (attempt {e.get('attempt', '?')})"
        elif e["event"] == "fault_override":
            f = e.get("faults") or {}
            item["text"] = (f"faults changed (version {e.get('version')}): "
                            f"drop {((f.get('links') or {}).get('drop'))}")
        else:
            item["text"] = e["event"]
        timeline.append(item)
    for a in agents:
        ts = a["sat_out"]
        k = 0
        while k < len(ts):
            j = k
            while j + 1 < len(ts) and ts[j + 1] == ts[j] + 1:
                j += 1
            timeline.append({"t": ts[k], "t_end": ts[j], "kind": "sat_out", "agent": a["id"],
                             "text": f"agent {a['id']} sat out " + (f"{ts[k]}..{ts[j]}" if j > k else f"{ts[k]}")})
            k = j + 1
    timeline.sort(key=lambda x: (x["t"], x["kind"] == "sat_out", x.get("time") or 0.0))
    return timeline


def is_run_dir(p: Path) -> bool:
    files = RunDir(p)
    return files.config.is_file() or files.run_config.is_file()


STUDY_STATE = "state.json"  # launch.study.StudyDir names these files; the dashboard reads them only
STUDY_PLOTS = ("comparison.png", "curves.png")


def is_study_dir(p: Path) -> bool:
    return (Path(p) / STUDY_STATE).is_file() and (Path(p) / "runs").is_dir()


def study_brief(root: Path) -> dict:
    """A study folder's cells and their states (state.json), and which report plots exist."""
    try:
        st = json.loads((root / STUDY_STATE).read_text())
    except (OSError, ValueError):
        st = {}
    cells = []
    for name, c in (st.get("cells") or {}).items():
        files = RunDir(root / "runs" / name)
        state = "done" if files.summary.exists() else c.get("state", "pending")
        cells.append({"name": name, "condition": c.get("condition"), "seed": c.get("seed"), "engine": c.get("engine"),
                      "state": state, "t": files.progress(), "log_tail": c.get("log_tail")})
    plots = [{"name": n, "version": int((root / n).stat().st_mtime_ns)} for n in STUDY_PLOTS if (root / n).is_file()]
    counts: dict[str, int] = {}
    for c in cells:
        counts[c["state"]] = counts.get(c["state"], 0) + 1
    return {"path": str(root), "name": st.get("name", root.name), "baseline": st.get("baseline"), "cells": cells,
            "counts": counts, "plots": plots}


class RunCollection:
    """The runs a dashboard follows: the given run directories, and every run inside a given folder of runs (a
    RUN_DIR without a config of its own; looked at again on every poll, so runs started later appear)."""

    def __init__(self, paths: list[Path]):
        self.studies = [Path(p) for p in paths if is_study_dir(Path(p))]  # followed through their runs/
        self.roots = [Path(p) / "runs" if is_study_dir(Path(p)) else Path(p) for p in paths]
        self.readers: list[RunReader] = []
        self._by_path: dict[Path, RunReader] = {}
        self._lock = threading.Lock()
        self._last_poll = -math.inf
        self._scan()

    def add(self, path: Path) -> None:
        with self._lock:
            self.roots.append(Path(path))
            self._scan()
            self._last_poll = -math.inf

    def _scan(self) -> None:
        for root in self.roots:
            if is_run_dir(root) or not root.is_dir():
                cands = [root]
            else:
                subs = sorted(p for p in root.iterdir() if p.is_dir() and is_run_dir(p))
                cands = subs if subs else [root]  # an empty folder may become a run (momarl launch writes it)
            for p in cands:
                key = p.resolve()
                if key in self._by_path:
                    continue
                if p != root and root.resolve() in self._by_path and not is_run_dir(root):
                    # the folder was followed as a (future) run before its runs appeared: follow the runs
                    self.readers.remove(self._by_path.pop(root.resolve()))
                r = RunReader(p)
                self._by_path[key] = r
                self.readers.append(r)

    def poll(self, force: bool = False) -> None:
        with self._lock:
            now = time.monotonic()
            if not force and now - self._last_poll < MIN_POLL_S:
                return
            self._last_poll = now
            self._scan()
            for r in self.readers:
                r.poll()

    def state(self, run: int = 0) -> dict:
        self.poll()
        with self._lock:
            runs = [r.brief() for r in self.readers]
            run = min(max(run, 0), len(self.readers) - 1) if self.readers else -1
            snap = self.readers[run].snapshot() if run >= 0 else None
        out = {"now": time.time(), "runs": runs, "selected": run, "run": snap}
        if self.studies:
            out["studies"] = [study_brief(p) for p in self.studies]
        return out

    def study_plot(self, k: int, name: str) -> Path | None:
        """The report plot `name` of the k-th study followed (only the names of STUDY_PLOTS)."""
        if name not in STUDY_PLOTS or not 0 <= k < len(self.studies):
            return None
        path = self.studies[k] / name
        return path if path.is_file() else None


# ============================================================================ HTTP
def _page() -> bytes:
    return (Path(__file__).with_name("dashboard_static") / "index.html").read_bytes()


class _Handler(BaseHTTPRequestHandler):
    server_version = "momarl-dashboard"
    collection: RunCollection  # set on the subclass made per server

    def do_GET(self):  # noqa: N802 - http.server's name
        url = urlparse(self.path)
        if url.path in ("/", "/index.html"):
            self._send(200, _page(), "text/html; charset=utf-8")
        elif url.path == "/api/state":
            q = parse_qs(url.query)
            try:
                run = int(q.get("run", ["0"])[0])
            except ValueError:
                run = 0
            body = json.dumps(self.collection.state(run), allow_nan=False).encode()
            self._send(200, body, "application/json")
        elif url.path.startswith("/study/"):  # /study/<k>/<plot>.png: a study's report plots, nothing else
            parts = url.path.split("/")
            path = None
            if len(parts) == 4 and parts[2].isdigit():
                path = self.collection.study_plot(int(parts[2]), parts[3])
            if path is None:
                self._send(404, b"not found\n", "text/plain")
            else:
                self._send(200, path.read_bytes(), "image/png")
        elif url.path == "/favicon.ico":
            self._send(204, b"", "image/x-icon")
        else:
            self._send(404, b"not found\n", "text/plain")

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format, *args):  # noqa: A002 - quiet: no line per poll
        pass


class DashboardServer:
    """The HTTP layer around a RunCollection. Binds at construction (DashboardError if it cannot)."""

    def __init__(self, collection: RunCollection, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        handler = type("Handler", (_Handler,), {"collection": collection})
        try:
            self.httpd = ThreadingHTTPServer((host, port), handler)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise DashboardError(f"port {port} on {host} is in use; pass another --port (0: any free port)") \
                    from None
            raise DashboardError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
        self.httpd.daemon_threads = True
        self.collection = collection
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def add_run(self, path: Path) -> None:
        self.collection.add(Path(path))

    def serve_forever(self) -> None:
        self.httpd.serve_forever(poll_interval=0.2)

    def start(self) -> DashboardServer:
        """Serve on a daemon thread (for `momarl launch --dashboard`); close() ends it."""
        self._thread = threading.Thread(target=self.serve_forever, name="dashboard", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.httpd.server_close()


# ============================================================================ command line
@dataclass
class DashboardConfig:
    run_dirs: list[Path] = field(default_factory=list)
    port: int = DEFAULT_PORT
    host: str = DEFAULT_HOST


def add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="run directories to follow (or a folder of runs: every run in it; or a study folder of "
                        "`momarl study`: its cells and comparison plots)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free one)")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address to listen on (default {DEFAULT_HOST}: this machine only)")


def config_from_args(args) -> DashboardConfig:
    return DashboardConfig(run_dirs=list(args.run_dirs), port=args.port, host=args.host)


def check_config(config: DashboardConfig) -> None:
    if not config.run_dirs:
        raise DashboardError("give at least one RUN_DIR")
    for p in config.run_dirs:
        if not Path(p).exists():
            raise DashboardError(f"no run directory {p}")
        if not Path(p).is_dir():
            raise DashboardError(f"{p} is not a directory")
    if not 0 <= config.port <= 65535:
        raise DashboardError(f"--port {config.port} is not a port number (0..65535)")


def start_in_thread(config: DashboardConfig) -> DashboardServer:
    """Bind and serve in the background (for `momarl launch --dashboard`). config.run_dirs may be empty and the
    run added later with `server.add_run(run_dir)`. Raises DashboardError (busy port, ...)."""
    for p in config.run_dirs:
        if not Path(p).is_dir():
            raise DashboardError(f"no run directory {p}")
    if not 0 <= config.port <= 65535:
        raise DashboardError(f"--port {config.port} is not a port number (0..65535)")
    return DashboardServer(RunCollection(config.run_dirs), config.host, config.port).start()


def main(config: DashboardConfig) -> int:
    try:
        check_config(config)
        server = DashboardServer(RunCollection(config.run_dirs), config.host, config.port)
    except DashboardError as e:
        print(f"momarl dashboard: error: {e}", file=sys.stderr)
        return 2
    names = ", ".join(str(p) for p in config.run_dirs)
    print(f"dashboard of {names}: {server.url}  (Ctrl-C to stop)", flush=True)
    if config.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: listening on {config.host}: anyone who can reach it can read these runs", file=sys.stderr)
    import signal

    def _stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        server.httpd.server_close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="momarl dashboard", description="a live web page of one or more runs")
    add_flags(p)
    return p


if __name__ == "__main__":
    sys.exit(main(config_from_args(build_parser().parse_args())))
