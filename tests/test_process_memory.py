"""What keeps an agent process small (benchmarks/bench_memory.py measures it): no Zenoh shared memory in any
session config the project generates, no OpenSSL libcrypto nor importlib.metadata in the agent process, and its
statistics without np.percentile (which imports numpy.ma) but with the same numbers."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from momarl.agent_node.runtime.process_frame import percentile_sorted, percentiles
from momarl.agent_node.runtime.runconfig import default_network
from momarl.agent_node.runtime.sessions import _base, agent_session_config, env_session_config


@pytest.mark.parametrize("auth", [False, True])
def test_no_shared_memory_in_any_session_config(tmp_path, auth):
    net = default_network(4, run_id="mem", auth=auth)
    confs = [_base(["tcp/127.0.0.1:1"], []), agent_session_config(net, 2, (1, 3), tmp_path)[0],
             env_session_config(net, tmp_path)[0]]
    for conf in confs:
        assert conf["transport"]["shared_memory"] == {"enabled": False}
    if auth:  # the security sections sit next to it, not instead of it
        assert all("usrpwd" in c["transport"]["auth"] for c in confs[1:])


def test_percentiles_equal_numpy():
    rng = np.random.default_rng(0)
    for k in range(2000):
        x = rng.exponential(size=int(rng.integers(1, 50))) * 10.0 ** rng.uniform(-6, 2)
        if k % 3 == 0:
            x = np.round(x, 3)  # ties
        s = np.sort(x)
        for q in (0, 10, 50, 90, 99, 100):
            assert percentile_sorted(s, q) == float(np.percentile(x, q))
        p = percentiles(list(x))
        assert (p["mean"], p["p50"], p["p90"], p["max"], p["n"]) == (
            float(x.mean()), float(np.percentile(x, 50)), float(np.percentile(x, 90)), float(x.max()), len(x))
    assert percentiles([]) == {}


def test_agent_process_imports_no_libcrypto_numpy_ma_nor_importlib_metadata():
    """runtime.lean: no _hashlib, pydantic without its plugin scan (importlib.metadata); models still validate."""
    code = ("import momarl.agent_node.runtime.lean, momarl.agent_node.process, sys, hashlib, hmac, secrets\n"
            "from momarl.agent_node.runtime.process_frame import percentiles\n"
            "percentiles([0.1, 0.3, 0.2])\n"
            "assert hashlib.sha256(b'').hexdigest().startswith('e3b0c442') and len(secrets.token_hex(4)) == 8\n"
            "assert hmac.new(b'k', b'm', 'sha256').hexdigest()\n"
            "from momarl.agent_node.runtime.config import RunConfig\n"
            "import pydantic\n"
            "assert RunConfig.model_validate({'seed': 7}).seed == 7\n"
            "try:\n    RunConfig.model_validate({'seed': 'x'})\nexcept pydantic.ValidationError:\n    pass\n"
            "else:\n    raise AssertionError('pydantic stopped validating')\n"
            "maps = open('/proc/self/maps').read()\n"
            "print('libcrypto' in maps, 'numpy.ma' in sys.modules, 'importlib.metadata' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.split() == ["False", "False", "False"]


def test_an_agent_process_imports_neither_tempfile_socket_nor_tomllib(tmp_path):
    """tempfile (with shutil, bz2, lzma), socket (with selectors) and tomllib stay out of an agent process: the
    usrpwd dictionary is a new private file made without tempfile, only the launcher looks for free ports, and a
    run config is JSON."""
    net = default_network(4, run_id="mem", auth=True)  # here: finding free ports is the launcher's part
    code = ("import momarl.agent_node.runtime.lean, momarl.agent_node.process, sys, os, stat\n"
            "from pathlib import Path\n"
            "from momarl.agent_node.runtime.netmodels import NetworkConfig\n"
            "from momarl.agent_node.runtime.sessions import agent_session_config\n"
            f"net = NetworkConfig.model_validate_json({net.model_dump_json()!r})\n"
            f"conf, f = agent_session_config(net, 2, (1, 3), Path({str(tmp_path)!r}))\n"
            "mode = stat.S_IMODE(os.stat(f).st_mode)\n"
            "lines = sorted(Path(f).read_text().split())\n"
            "print(oct(mode), lines == sorted(f'{u}:{net.auth.passwords[u]}' for u in ('agent-1', 'agent-3')),\n"
            "      [m for m in ('tempfile', 'shutil', 'bz2', 'lzma', 'tomllib', 'socket', 'selectors')\n"
            "       if m in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split("\n")[0] == "0o600 True []", out.stdout + out.stderr
    assert [p.name.startswith("momarl-agent-2-") and p.suffix == ".users" for p in tmp_path.iterdir()] == [True]


@pytest.mark.parametrize("argv", [["agent", "--agent", "0"], ["env-server"]])
def test_momarl_process_commands_import_only_what_a_process_needs(argv):
    """Compose's containers start `momarl agent` / `momarl env-server`: the CLI must not load the evaluator
    (scipy), plotting, the other commands or OpenSSL for them; `momarl train` still gets the whole CLI."""
    code = ("import sys\nfrom momarl.launch.cli import main\n"
            f"rc = main({argv!r} + ['--run-config', '/nonexistent/run_config.json'])\n"
            "heavy = [m for m in ('scipy', 'matplotlib', 'momarl.launch.commands', 'momarl.launch.evaluate') if m in "
            "sys.modules]\n"
            "print(rc != 0, heavy, 'libcrypto' in open('/proc/self/maps').read())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split("\n")[-2] == "True [] False", out.stdout + out.stderr
    full = subprocess.run([sys.executable, "-c",
                           "import sys\nfrom momarl.launch.cli import build_parser\nbuild_parser()\n"
                           "print('momarl.launch.commands' in sys.modules)"], capture_output=True, text=True,
                          timeout=120)
    assert full.stdout.strip() == "True"
