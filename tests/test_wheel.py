"""The built wheel, installed (not editable) into a fresh venv, works with packages named like ours first on
PYTHONPATH (a ROS 2 shell puts its `launch` there): `momarl train`, `momarl launch` (its agent and env-server
processes), `momarl dashboard` and the MOMAland import. The wheel holds the four folders as subpackages of the
namespace package momarl and nothing at the top level but momarl.

Fast and offline: the wheel is built with this interpreter's setuptools (no build isolation) and installed with
--no-deps; the fresh venv reaches the dependencies through a .pth line naming this interpreter's site-packages
(a .pth file in a directory added that way is not run, so this venv's own install of momarl stays out)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
import urllib.request
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("coordinator_free", "env_server", "agent_node", "launch")
SMALL_FLAGS = ["--agents", "3", "--iterations", "1", "--horizon", "4", "--actor-episodes", "3", "--critic-episodes",
               "3", "--k-lambda", "2", "--consensus-rounds", "4", "--eval-episodes", "5", "--seed", "0",
               "--no-progress"]
SKIP = {".git", ".venv", ".ci-venv", "venv", "runs", "wheels", "build", "dist", "__pycache__", "results",
        ".pytest_cache", ".ruff_cache", ".hypothesis", ".mypy_cache", "node_modules"}

pytestmark = pytest.mark.zenoh


def _run(argv, timeout=180, **kw):
    """Run to completion in its own process group; the group is ended if it outlives the timeout."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, **kw)
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, f"{argv} exited with {proc.returncode}:\n{out}"
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(wheel path, fresh venv's python, environment with the stand-ins first on PYTHONPATH, a work folder)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=lambda d, names: [n for n in names if n in SKIP or n.endswith(".egg-info")])
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
          "--wheel-dir", str(tmp / "dist"), str(src)])
    (wheel,) = (tmp / "dist").glob("momarl-*.whl")

    venv = tmp / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet", "--no-deps", "--no-index",
          str(wheel)])
    purelib = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).strip())
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (purelib / "_momarl_test_deps.pth").write_text("".join(f"{p}\n" for p in sorted(deps)))

    ros = tmp / "ros"  # stand-ins: ROS 2's `launch` and packages of our other three names
    for name in PACKAGES:
        (ros / name).mkdir(parents=True)
        (ros / name / "__init__.py").write_text("STAND_IN = True\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env.update(PYTHONPATH=str(ros), PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}",
               PYTHONDONTWRITEBYTECODE="1")
    work = tmp / "work"
    work.mkdir()
    return wheel, python, env, work


def test_wheel_holds_every_module_under_momarl_only(installed):
    wheel = installed[0]
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {n.split("/")[0] for n in names} == {"momarl", wheel.name.split("-")[0] + "-" +
                                                 wheel.name.split("-")[1] + ".dist-info"}
    assert "momarl/__init__.py" not in names  # an implicit namespace package (PEP 420)
    expected = {f"momarl/{p.relative_to(ROOT).as_posix()}" for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")
                if "__pycache__" not in p.parts}
    assert expected - names == set(), "modules missing from the wheel: pyproject's [tool.setuptools] packages"
    assert "momarl/launch/dashboard_static/index.html" in names
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "momarl = momarl.launch.cli:main" in entry


def test_installed_wheel_runs_with_stand_ins_first_on_pythonpath(installed):
    wheel, python, env, work = installed
    code = ("import importlib, sys\nstand_ins = [importlib.import_module(name) for name in sys.argv[1:]]\n"
            "import momarl.launch.cli as cli\nprint(all(m.STAND_IN for m in stand_ins), cli.__file__)")
    where = _run([str(python), "-c", code, *PACKAGES], env=env, cwd=work).split()
    assert where[0] == "True" and Path(where[1]).is_relative_to(python.parent.parent), where

    _run(["momarl", "train", *SMALL_FLAGS, "--out", str(work), "--run-name", "train"], env=env, cwd=work)
    _run(["momarl", "launch", *SMALL_FLAGS, "--round-schedule", "lockstep", "--startup-timeout", "60",
          "--out", str(work), "--run-name", "launch"], env=env, cwd=work)
    with np.load(work / "train" / "policy.npz") as a, np.load(work / "launch" / "policy.npz") as b:
        assert np.array_equal(a["theta"], b["theta"])  # the launched processes are the same code as train
    assert (work / "launch" / "env_server.summary.json").exists()


def test_installed_wheel_dashboard_and_momaland(installed):
    wheel, python, env, work = installed
    run = work / "dash-run"
    _run(["momarl", "train", *SMALL_FLAGS, "--out", str(work), "--run-name", run.name], env=env, cwd=work)
    proc = subprocess.Popen(["momarl", "dashboard", str(run), "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, cwd=work, start_new_session=True)
    try:
        line = proc.stdout.readline()  # "dashboard of RUN: http://127.0.0.1:PORT/  (Ctrl-C to stop)"
        assert "http://" in line, line + (proc.stdout.read() if proc.poll() is not None else "")
        url = line.split(": ", 1)[1].split()[0]
        deadline, page = time.monotonic() + 30, None
        while page is None:
            try:
                page = urllib.request.urlopen(url, timeout=5).read()
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise
        assert b"<html" in page.lower()  # the page from the package data
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)

    pytest.importorskip("pettingzoo")
    out = _run([str(python), "-c", "from momarl.env_server.momaland import parallel_env\n"
                "env = parallel_env(n_agents=3)\nobs, infos = env.reset(seed=0)\n"
                "obs, rewards, *_ = env.step({a: 0 for a in env.agents})\nprint(sorted(rewards))"], env=env, cwd=work)
    assert out.strip().startswith("[")


@pytest.mark.parametrize("name", PACKAGES)
def test_a_folder_imported_under_its_bare_name_refuses(name):
    """From the repository root the folders are on sys.path (`python -m pytest` puts the working directory first):
    importing one under its folder name would load a second copy of its modules; its __init__ refuses."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", f"import {name}"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode != 0 and f"ImportError: import momarl.{name}, not {name}" in out.stderr, out.stderr
