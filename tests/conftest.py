"""Shared test settings and helpers (pytest loads this file first and puts tests/ on sys.path, so `from conftest
import SMALL` works in every test module; the repository root is on sys.path too: pyproject's pythonpath). The
test tools live beside it: zenoh_tools.py (an intruder, a fuzzer), dockerutil.py, tls_intruder.py,
dashboard_synth.py, dashboard_screenshots.py; the process helpers shared with the benchmarks in
benchmarks/processes.py."""

from __future__ import annotations

import signal
from pathlib import Path

from benchmarks.processes import LaunchedRun, pid_alive, wait_for
from benchmarks.processes import run_tool as _run_tool

ZENOH_TOOLS = Path(__file__).resolve().parent / "zenoh_tools.py"

# A runner that starts pytest in the background without job control (`cmd &` in a script) leaves SIGINT ignored, and
# every process a test starts would inherit that; the Ctrl-C tests (test_zenoh_failure, test_dashboard_launch) send
# SIGINT and expect it to interrupt. A handler set here becomes the default disposition in the children.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# Algorithm parameters small enough for multi-process and Docker tests to finish in seconds: H = 4 steps, 3 + 3
# episodes, K_lambda = 2 Frank-Wolfe steps of L = 4 consensus rounds (with kappa = 1: 2 relay + 2 x 4 consensus
# rounds and 5 env steps per iteration).
SMALL = {"horizon": 4, "actor_episodes": 3, "critic_episodes": 3, "k_lambda": 2, "consensus_rounds": 4}


def run_tool(args: list[str], timeout: float, tool: Path = ZENOH_TOOLS) -> dict:
    """`python TOOL ARGS` (tests/zenoh_tools.py: the intruder, the fuzzer) as its own process; its JSON line."""
    return _run_tool(tool, args, timeout)


__all__ = ["SMALL", "LaunchedRun", "pid_alive", "run_tool", "wait_for"]
