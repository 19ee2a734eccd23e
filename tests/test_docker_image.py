"""The container image: locally built python:3.11-slim base + momarl:latest.

Builds both through docker/build-base-image.sh and docker/build-image.sh (cached:
a second run only re-checks the base tag and re-runs a layer-cached docker build),
then runs the image. Skipped only when there is no usable Docker engine.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from dockerutil import IMAGE, docker_unusable_reason, image_build_env

ROOT = Path(__file__).resolve().parents[1]
BASE_SCRIPT = ROOT / "docker" / "build-base-image.sh"
IMAGE_SCRIPT = ROOT / "docker" / "build-image.sh"
PY_TAG = "python:3.11-slim"

BUILD_TIMEOUT = 1800  # s, per script: from scratch takes ~1-3 min here
RUN_TIMEOUT = 120  # s, per `docker run`


_REASON = docker_unusable_reason()

pytestmark = [
    pytest.mark.docker,
    pytest.mark.timeout(2 * BUILD_TIMEOUT + 600),
    pytest.mark.skipif(_REASON is not None, reason=_REASON or ""),
]


def _run(cmd: list[str], timeout: float, **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, **kw)


def _check(r: subprocess.CompletedProcess[str], what: str) -> None:
    assert r.returncode == 0, (
        f"{what} exited {r.returncode}\n--- stdout (tail) ---\n{r.stdout[-4000:]}"
        f"\n--- stderr (tail) ---\n{r.stderr[-4000:]}"
    )


@pytest.fixture(scope="module")
def base_image() -> str:
    _check(_run(["bash", str(BASE_SCRIPT)], BUILD_TIMEOUT), "docker/build-base-image.sh")
    return PY_TAG


@pytest.fixture(scope="module")
def image(base_image: str) -> str:
    _check(
        _run(["bash", str(IMAGE_SCRIPT)], BUILD_TIMEOUT, env=image_build_env()),
        "docker/build-image.sh",
    )
    return IMAGE


def test_base_image_is_python_311_like_official(base_image: str) -> None:
    script = (
        "import sys, ssl, sqlite3, venv; assert sys.version_info[:2] == (3, 11), sys.version; print(sys.executable)"
    )
    r = _run(["docker", "run", "--rm", base_image, "python", "-c", script], RUN_TIMEOUT)
    _check(r, "python in the base image")
    assert r.stdout.strip() == "/usr/local/bin/python"
    for exe in ("python", "python3", "python3.11", "pip", "pip3"):
        r = _run(["docker", "run", "--rm", base_image, "sh", "-c", f"command -v {exe}"], RUN_TIMEOUT)
        _check(r, f"`command -v {exe}` in the base image")
        assert r.stdout.strip() == f"/usr/local/bin/{exe}"
    r = _run(["docker", "run", "--rm", base_image, "pip", "--version"], RUN_TIMEOUT)
    _check(r, "pip --version in the base image")
    assert "python 3.11" in r.stdout


def test_base_image_script_is_cached(base_image: str) -> None:
    r = _run(["bash", str(BASE_SCRIPT)], 120)
    _check(r, "second docker/build-base-image.sh")
    assert "nothing to do" in r.stderr


def test_image_imports(image: str) -> None:
    r = _run(
        [
            "docker",
            "run",
            "--rm",
            "--entrypoint",
            "python",
            image,
            "-c",
            "import zenoh, numpy, momarl.coordinator_free; print('imports-ok')",
        ],
        RUN_TIMEOUT,
    )
    _check(r, "imports in momarl:latest")
    assert "imports-ok" in r.stdout


def test_image_runs_as_non_root(image: str) -> None:
    r = _run(["docker", "run", "--rm", "--entrypoint", "id", image, "-u"], RUN_TIMEOUT)
    _check(r, "id -u in momarl:latest")
    assert r.stdout.strip() != "0"
    r = _run(["docker", "run", "--rm", "--entrypoint", "sh", image, "-c", "id -un; pwd"], RUN_TIMEOUT)
    _check(r, "id -un; pwd in momarl:latest")
    assert r.stdout.split() == ["momarl", "/home/momarl"]


def test_image_entrypoint_help(image: str) -> None:
    r = _run(["docker", "run", "--rm", image, "--help"], RUN_TIMEOUT)
    _check(r, "docker run momarl:latest --help")
    assert "momarl" in (r.stdout + r.stderr)
