"""Whether the docker tests can run here, and why not (shared by test_docker_image.py and test_compose.py)."""

import shutil
import subprocess


def docker_unusable_reason(executables: tuple[str, ...] = ("docker",)) -> str | None:
    """None if every executable is on PATH and the Docker engine answers `docker info`; else the reason."""
    for exe in executables:
        if shutil.which(exe) is None:
            return f"{exe} is not on PATH"
    try:
        r = subprocess.run(["docker", "info"], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return "the Docker engine is not reachable (`docker info` timed out)"
    if r.returncode != 0:
        return f"the Docker engine is not reachable (`docker info` failed: {r.stderr.strip()[-300:]})"
    return None
