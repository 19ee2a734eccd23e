"""Benchmark: resident memory per process of a launched run, and start-up to the first env step (issue 10).

For N = 10, 30, 60 (ring, default parameters, T = 1 iteration): `momarl launch`, and while it runs the peak resident
set (VmHWM of /proc/<pid>/status, sampled every 0.1 s; the last sample before a process exits is its peak) of every
agent process and of the env server, from pids.json; also the proportional set size (PSS of
/proc/<pid>/smaps_rollup, sampled every second, its maximum), which splits the pages several processes share (the
code of the interpreter and of the libraries) among them: what one more process really costs. And the resident set
of a bare interpreter that only imports what an agent process imports (the floor of any agent written in Python
with these libraries), step by step in the order the agent's entry point (python -m momarl.agent_node) imports them.
The first size is also run from a byte-compiled copy of the project's packages, as a wheel install has them (pip
compiles at install, e.g. the Docker image): an editable checkout under PYTHONDONTWRITEBYTECODE=1 compiles the
project's sources in every process at every start.

    python -m benchmarks.bench_memory [--sizes 10 30 60]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import ROOT, command_line, machine_info, machine_line, md_table, publish
from benchmarks.processes import LaunchedRun

NAME = "bench_memory"


def _hwm_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    return None


_FLOOR_STEPS = [("interpreter", "pass"), ("momarl.agent_node.runtime.lean", "import momarl.agent_node.runtime.lean"),
                ("numpy", "import numpy"),
                ("msgpack", "import msgpack"), ("zenoh", "import zenoh"), ("pydantic", "import pydantic"),
                ("pydantic.BaseModel and a first model",
                 "from pydantic import BaseModel\nclass _M(BaseModel):\n    x: int = 0"),
                ("the project (momarl.agent_node.process)", "import momarl.agent_node.process")]


def import_floor() -> list[tuple[str, float]]:
    """VmRSS [MB] after each import step, in one interpreter."""
    code = "\n".join([
        "def rss():",
        "    for line in open('/proc/self/status'):",
        "        if line.startswith('VmRSS:'):",
        "            return int(line.split()[1]) / 1024",
        *[f"{stmt}\nprint(rss())" for _, stmt in _FLOOR_STEPS]])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    return [(name, float(v)) for (name, _), v in zip(_FLOOR_STEPS, out.stdout.split(), strict=True)]


def _pss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    return None


def compiled_copy(tmp: Path) -> Path:
    """The project's packages copied to tmp/compiled and byte-compiled there (compileall writes the .pyc files
    whatever PYTHONDONTWRITEBYTECODE says)."""
    dst = tmp / "compiled"
    for pkg in ("coordinator_free", "env_server", "agent_node", "launch"):
        shutil.copytree(ROOT / pkg, dst / "momarl" / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(dst)], check=True, timeout=300)
    return dst


@contextlib.contextmanager
def _running_from(tree: Path | None):
    """Child processes import the project from `tree` (PYTHONPATH first, and the working directory, which
    `python -m` puts first on sys.path)."""
    if tree is None:
        yield
        return
    saved_env, saved_cwd = os.environ.get("PYTHONPATH"), os.getcwd()
    os.environ["PYTHONPATH"] = os.pathsep.join([str(tree), *([saved_env] if saved_env else [])])
    os.chdir(tree)
    try:
        yield
    finally:
        os.chdir(saved_cwd)
        if saved_env is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved_env


def measure(tmp: Path, n: int, tree: Path | None = None) -> dict:
    out = tmp / "runs"
    name = f"mem-N{n}" + ("-compiled" if tree is not None else "")
    args = ["--agents", str(n), "--iterations", "1", "--out", str(out), "--run-name", name, "--no-progress",
            "--eval-episodes", "10", "--startup-timeout", "300", "--round-schedule", "adaptive"]
    peak: dict[str, int] = {}
    pss: dict[str, int] = {}
    with _running_from(tree), LaunchedRun(args, out / name) as run:
        deadline = time.monotonic() + 3600
        next_pss = 0.0
        while run.proc.poll() is None and time.monotonic() < deadline:
            sample_pss = time.monotonic() >= next_pss
            for proc, pid in run.pids().items():
                kb = _hwm_kb(pid)
                if kb is not None:
                    peak[proc] = max(peak.get(proc, 0), kb)
                if sample_pss and (kb := _pss_kb(pid)) is not None:
                    pss[proc] = max(pss.get(proc, 0), kb)
            if sample_pss:
                next_pss = time.monotonic() + 1.0
            time.sleep(0.1)  # a sampling period, not a wait for readiness
        rc = run.wait(timeout=60)
        if rc != 0:
            raise RuntimeError(f"launch N = {n} failed:\n{run.output()[-3000:]}")
    summary = json.loads((out / name / "summary.json").read_text())
    agents = [kb / 1024.0 for p, kb in peak.items() if p.startswith("agent_")]
    agents_pss = [kb / 1024.0 for p, kb in pss.items() if p.startswith("agent_")]
    return {"n": n, "byte_compiled": tree is not None, "agents_sampled": len(agents),
            "agent_peak_mb_median": float(np.median(agents)),
            "agent_peak_mb_max": float(max(agents)),
            "agent_pss_mb_median": float(np.median(agents_pss)) if agents_pss else None,
            "env_server_peak_mb": peak.get("env_server", 0) / 1024.0,
            "total_peak_mb": float(sum(peak.values()) / 1024.0),
            "startup_to_first_step_s": summary.get("startup_to_first_step_s"), "startup_s": summary.get("startup_s")}


def render(data: dict) -> str:
    floor = data.get("import_floor") or []
    steps = ", ".join(f"{name} {mb:.1f}" if k == 0 else f"+{name} {mb - floor[k - 1][1]:.1f}"
                      for k, (name, mb) in enumerate(floor))
    rows = [[f"{r['n']}, byte-compiled copy" if r.get("byte_compiled") else r["n"],
             f"{r['agent_peak_mb_median']:.1f}", f"{r['agent_peak_mb_max']:.1f}",
             "n/a" if r.get("agent_pss_mb_median") is None else f"{r['agent_pss_mb_median']:.1f}",
             f"{r['env_server_peak_mb']:.1f}", f"{r['total_peak_mb']:.0f}",
             "n/a" if r["startup_to_first_step_s"] is None else f"{r['startup_to_first_step_s']:.1f}"]
            for r in data["runs"]]
    return "\n".join([f"Command: `{data['command']}` (total {data['total_min']:.1f} min)", "",
                      machine_line(data["machine"]) + f" eclipse-zenoh {data.get('zenoh_version', '?')}.", "",
                      "An interpreter that only imports what an agent process imports: "
                      f"{data['import_floor_mb']:.1f} MB resident ({steps}).", "",
                      md_table(["N", "agent process peak RSS, median [MB]", "max [MB]", "agent PSS, median [MB]",
                                "env server [MB]", "all processes [MB]", "spawn to first env step [s]"], rows)])


def _zenoh_version() -> str:
    from importlib import metadata

    return metadata.version("eclipse-zenoh")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 30, 60])
    ap.add_argument("--quick", action="store_true", help="N = 4 only")
    args = ap.parse_args()
    start = time.perf_counter()
    machine = machine_info()  # its load average is the one at the start
    sizes = [4] if args.quick else args.sizes
    with tempfile.TemporaryDirectory(prefix="bench_memory-") as d:
        runs = []
        for n in sizes:
            runs.append(measure(Path(d), n))
            print(json.dumps(runs[-1]), flush=True)
        runs.insert(1, measure(Path(d), sizes[0], compiled_copy(Path(d))))
        print(json.dumps(runs[1]), flush=True)
    floor = import_floor()
    data = {"command": command_line(), "machine": machine, "import_floor_mb": floor[-1][1],
            "import_floor": floor, "zenoh_version": _zenoh_version(), "runs": runs,
            "total_min": (time.perf_counter() - start) / 60}
    publish(NAME, args.quick, data, render(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
