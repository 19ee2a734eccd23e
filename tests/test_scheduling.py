"""NetworkConfig.batch_scheduling: every runtime process, and every thread it starts after reading its run config
(Zenoh's among them), runs under Linux's SCHED_BATCH; with the field false under the default policy."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from agent_node.config import load_config
from agent_node.netconfig import default_network, write_run_config
from env_server.factory import build_env, env_spec_of

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="no SCHED_BATCH on this OS")

# the policies of the calling thread, of a thread started before and of one started after
_PROBE = """
import json, os, threading
def policy_of_new_thread():
    out = []
    t = threading.Thread(target=lambda: out.append(os.sched_getscheduler(0)))
    t.start(); t.join()
    return out[0]
"""


def test_use_batch_scheduling_covers_the_calling_thread_and_the_threads_it_starts_later():
    code = _PROBE + """
import threading
from agent_node.runtime import use_batch_scheduling
started = threading.Event(); release = threading.Event(); before = []
def early():
    started.set(); release.wait(); before.append(os.sched_getscheduler(0))
t = threading.Thread(target=early); t.start(); started.wait()
ok = use_batch_scheduling()
release.set(); t.join()
print(json.dumps([ok, os.sched_getscheduler(0), policy_of_new_thread(), before[0]]))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(out.stdout) == [True, os.SCHED_BATCH, os.SCHED_BATCH, os.SCHED_OTHER]


@pytest.mark.parametrize("batch", [True, False])
def test_a_runtime_process_runs_under_the_policy_its_run_config_names(tmp_path, batch):
    cfg = load_config(None, {"env": {"n_agents": 4}, "out": tmp_path, "run_name": "sched", "progress": False})
    net = default_network(4, run_id="sched").model_copy(update={"batch_scheduling": batch})
    path = tmp_path / "run_config.json"
    write_run_config(path, cfg, net, env_spec_of(build_env(cfg.env)))
    code = _PROBE + f"""
from agent_node.runtime import run_process
def body(run_file, log):
    print(json.dumps([os.sched_getscheduler(0), policy_of_new_thread()]))
raise SystemExit(run_process("probe", "probe", {str(path)!r}, body))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    want = os.SCHED_BATCH if batch else os.SCHED_OTHER
    assert json.loads(out.stdout) == [want, want]
    assert ("scheduling policy: SCHED_BATCH" in out.stderr) == batch
