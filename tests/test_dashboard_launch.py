"""`momarl launch --dashboard`: the launcher serves the live page of the run it starts, prints its address,
keeps serving once the run is over, and stops on Ctrl-C (SIGINT) with status 0."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request

import pytest

from momarl.agent_node.runtime.runconfig import free_ports

pytestmark = pytest.mark.zenoh


@pytest.mark.timeout(120)
def test_launch_dashboard_serves_the_run_and_stops_on_ctrl_c(tmp_path):
    port = free_ports(1)[0]
    argv = [sys.executable, "-m", "momarl.launch.cli", "launch", "--agents", "2", "--graph", "line", "--iterations",
            "2",
            "--horizon", "3", "--actor-episodes", "2", "--critic-episodes", "2", "--no-progress", "--eval-episodes",
            "5", "--out", str(tmp_path), "--run-name", "dash", "--dashboard", "--dashboard-port", str(port)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        lines, url = [], None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            line = proc.stdout.readline()  # the launcher prints and flushes line by line; EOF if it exits
            if not line:
                break
            lines.append(line)
            if line.startswith("dashboard still at "):
                url = line.split()[3].rstrip(";")
                break
        assert url is not None, "".join(lines)
        assert any(ln.startswith("dashboard: http://127.0.0.1:") for ln in lines), lines
        with urllib.request.urlopen(f"{url}api/state?run=0" if url.endswith("/") else f"{url}/api/state?run=0",
                                    timeout=10) as r:
            state = json.loads(r.read())
        assert "dash" in json.dumps(state)  # the launched run's directory is the one served
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
