"""Whether the docker tests can run here (and why not), and the helpers they share (test_docker_image.py,
test_compose.py, test_swarm.py)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path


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


CMD_TIMEOUT = 120  # s, per docker / docker-compose command

# The image the docker tests build and run; MOMARL_TEST_IMAGE lets parallel checkouts sharing one engine keep theirs
# apart (docker/build-image.sh tags it via MOMARL_IMAGE_TAG, which image_build_env sets).
IMAGE = os.environ.get("MOMARL_TEST_IMAGE", "momarl:latest")


def image_build_env() -> dict[str, str]:
    """The environment for docker/build-image.sh in a test: the base image built already, the tag IMAGE."""
    return {**os.environ, "MOMARL_SKIP_BASE": "1", "MOMARL_IMAGE_TAG": IMAGE}


def run_cmd(cmd: list[str], timeout: float = CMD_TIMEOUT, check: bool = True, **kw) -> subprocess.CompletedProcess:
    """Run a docker command; with check, a failure raises AssertionError with its output."""
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {r.returncode}\n--- stdout ---\n{r.stdout[-3000:]}"
                             f"\n--- stderr ---\n{r.stderr[-3000:]}")
    return r


def train_in_image(image: str, root: Path, args: list[str], timeout: float = 600) -> None:
    """`momarl train ARGS` in a container of the image, `root` mounted at its own path (so ARGS may name files
    under it as they are on the host): the reference a containerized run is compared with, bit for bit.

    It runs in the image, not on the host, because the two need not compute the same bits: OpenBLAS picks its
    kernels by CPU unless OPENBLAS_CORETYPE says which, and a host may set it (e.g. to Haswell) where the
    image does not. On a CPU with AVX-512 the two can then part by 1 ulp after a few iterations (`momarl train`
    of the N = 4 test setting: equal through T = 2, apart at T = 5, 4e-4 by T = 50)."""
    root = Path(root).resolve()
    run_cmd(["docker", "run", "--rm", "--user", f"{os.getuid()}:{os.getgid()}", "-v", f"{root}:{root}", "-w",
             str(root), image, "train", "--no-progress", *args], timeout)


def recording_bin(tmp_path: Path) -> dict:
    """An environment whose `momarl` only appends its arguments to tmp_path/started, whose `setpriv` appends the
    uid and gid it was given to tmp_path/owners, and whose `python` is this interpreter (python -m
    momarl.agent_node.provision): for running the generated entrypoints with sh."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    (bindir / "momarl").write_text(f"#!/bin/sh\necho \"$@\" >> {tmp_path}/started\n")
    (bindir / "momarl").chmod(0o755)
    (bindir / "python").write_text(f"#!/bin/sh\nexec {sys.executable} \"$@\"\n")
    (bindir / "python").chmod(0o755)
    # setpriv --reuid=U --regid=G --clear-groups CMD...: records the owner a service takes on, runs CMD as is (a
    # process of another uid could not reach this test's folders)
    (bindir / "setpriv").write_text(f"#!/bin/sh\necho \"$1 $2\" >> {tmp_path}/owners\nshift 3\nexec \"$@\"\n")
    (bindir / "setpriv").chmod(0o755)
    return {**os.environ, "PATH": f"{bindir}:{os.environ['PATH']}"}
