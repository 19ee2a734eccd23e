"""The run directory: one type that names every file of a run, and the crash-safe ways they are written.

Every process of a run (in-process trainer, launcher, env server, agents, finalize, dashboard) finds its files
through `RunDir`, so a file name exists in one place. Writes are atomic (temporary file, fsync, rename) or
append-only JSON lines of whole lines, so a killed process never leaves a half-written file.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class RunDir:
    """The files of one run directory. Written by:

    train (in-process): config.json, metrics.jsonl, faults.jsonl, policy.npz, summary.json
    launch / compose:   run_config.json (every process reads it), pids.json, logs/, ready.json (env server),
                        env_metrics.jsonl and env_server.summary.json (env server), agents/ (agents),
                        net_metrics.jsonl, and on completion the files of train (finalize)
    momarl fault:       faults_override.json (read by every agent at iteration boundaries)
    launch --tls:       tls/ (the run CA and certificates, agent_node.runtime.tls)
    train / finalize:   progress.csv and TensorBoard's events.out.tfevents.* (launch.tblog)
    compose:            edges.txt (a copy of the edge list), up_refused.txt, and with --swarm .prepared and
                        .services/ (the prepare service's marks, launch.compose)
    """

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    # ---- every run
    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def faults(self) -> Path:
        return self.root / "faults.jsonl"

    @property
    def faults_override(self) -> Path:
        return self.root / "faults_override.json"

    @property
    def policy(self) -> Path:
        return self.root / "policy.npz"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    # ---- multi-process runs
    @property
    def run_config(self) -> Path:
        return self.root / RUN_CONFIG_FILE

    @property
    def pids(self) -> Path:
        return self.root / "pids.json"

    @property
    def ready(self) -> Path:
        return self.root / "ready.json"

    @property
    def env_metrics(self) -> Path:
        return self.root / "env_metrics.jsonl"

    @property
    def env_checkpoint(self) -> Path:
        """The env server's checkpoint (env_server.checkpoint): written before each iteration starts."""
        return self.root / "env_checkpoint.msgpack"

    @property
    def train_checkpoint(self) -> Path:
        """`momarl train`'s checkpoint of the in-process engine after each iteration (launch.run)."""
        return self.root / "checkpoint.msgpack"

    @property
    def env_summary(self) -> Path:
        return self.root / "env_server.summary.json"

    @property
    def net_metrics(self) -> Path:
        return self.root / "net_metrics.jsonl"

    @property
    def launcher_log(self) -> Path:
        return self.root / ".launcher.log"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def process_log(self, name: str) -> Path:
        """logs/<name>.log, name = "env_server" or "agent_<i>"."""
        return self.logs / f"{name}.log"

    @property
    def tls(self) -> Path:
        """The run's certificates (`launch --tls`; agent_node.runtime.tls names the files in it)."""
        return self.root / TLS_DIR

    @property
    def progress_csv(self) -> Path:
        return self.root / PROGRESS_CSV

    def tensorboard_events(self) -> list[Path]:
        """TensorBoard's event files (TensorBoard's writer names them)."""
        return sorted(self.root.glob(TB_EVENTS_GLOB))

    @property
    def edges(self) -> Path:
        """compose: the run's copy of its edge list (graph = "edges")."""
        return self.root / EDGES_FILE

    @property
    def refused(self) -> Path:
        """compose: why this `up` started nothing (written by the prepare service)."""
        return self.root / REFUSED_FILE

    @property
    def prepared(self) -> Path:
        """compose --swarm: prepare finished (a swarm service waits for it)."""
        return self.root / PREPARED_FILE

    @property
    def claims(self) -> Path:
        """compose --swarm: <service> -> the swarm service ID that runs it."""
        return self.root / CLAIMS_DIR

    @property
    def task_records(self) -> Path:
        """compose --swarm: one <task ID>.json per task that started (service, node), written by its entrypoint."""
        return self.root / CLAIMS_DIR / TASKS_SUBDIR

    @property
    def placement(self) -> Path:
        """compose --swarm: where every task ran (finalize, from task_records)."""
        return self.root / PLACEMENT_FILE

    @property
    def agents(self) -> Path:
        return self.root / "agents"

    def agent_report(self, i: int) -> Path:
        return self.agents / f"agent_{i}.jsonl"

    def agent_faults(self, i: int) -> Path:
        return self.agents / f"faults_{i}.jsonl"

    def agent_checkpoint(self, i: int) -> Path:
        return self.agents / f"ckpt_{i}.msgpack"

    def agent_theta(self, i: int) -> Path:
        return self.agents / f"theta_{i}.npy"

    def agent_theta_t_hat(self, i: int) -> Path:
        return self.agents / f"theta_t_hat_{i}.npy"

    def agent_summary(self, i: int) -> Path:
        return self.agents / f"agent_{i}.summary.json"

    def progress(self) -> int:
        """Iterations a run has finished: env_metrics.jsonl (multi-process) or metrics.jsonl (train)."""
        for path in (self.env_metrics, self.metrics):
            try:
                return path.read_bytes().count(b"\n")
            except FileNotFoundError:
                continue
        return 0


RUN_CONFIG_FILE = "run_config.json"
# Names the shell scripts of the compose file use too (container paths, launch.compose).
TLS_DIR = "tls"
PROGRESS_CSV = "progress.csv"
TB_EVENTS_GLOB = "events.out.tfevents.*"
EDGES_FILE = "edges.txt"
REFUSED_FILE = "up_refused.txt"
PREPARED_FILE = ".prepared"
CLAIMS_DIR = ".services"
TASKS_SUBDIR = "tasks"
PLACEMENT_FILE = "placement.json"


class JsonlWriter:
    """Append-only JSON lines. Each line goes to the file in one write() call (a killed process leaves whole
    lines only) and is fsynced (fsync=True). Opening cuts a torn last line (no final newline, e.g. after a
    power loss) so that appending continues on a line boundary."""

    def __init__(self, path: Path, fsync: bool = True):
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.fsync = fsync
        self._fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
        _cut_torn_tail(self._fd)

    def write(self, rec: dict) -> None:
        data = (json.dumps(rec) + "\n").encode()
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]
        if self.fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _cut_torn_tail(fd: int) -> None:
    size = os.fstat(fd).st_size
    if size == 0 or os.pread(fd, 1, size - 1) == b"\n":
        return
    pos = size
    while pos > 0:
        start = max(0, pos - 65536)
        chunk = os.pread(fd, pos - start, start)
        k = chunk.rfind(b"\n")
        if k >= 0:
            os.ftruncate(fd, start + k + 1)
            return
        pos = start
    os.ftruncate(fd, 0)


class JsonlError(ValueError):
    """A line of a JSON-lines file that is not a JSON object; lineno counts from 1."""

    def __init__(self, path: Path, lineno: int):
        super().__init__(f"{path}:{lineno}: not a JSON object")
        self.path, self.lineno = Path(path), lineno


def read_jsonl(path: Path) -> list[dict]:
    """The complete lines of a JSON-lines file, whole ([] if absent; resume, plot, the study report, finalize): a
    torn last line (no newline yet) is ignored, blank lines are skipped, any other line that is not a JSON object
    raises JsonlError (a corrupt file is refused, not half read)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return []
    out = []
    for k, raw in enumerate(data.split(b"\n")[:-1]):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except ValueError:
            rec = None
        if not isinstance(rec, dict):
            raise JsonlError(path, k + 1)
        out.append(rec)
    return out


class JsonlTail:
    """The JSON lines of one file, read incrementally (the launcher's merger and supervisor, the dashboard): each
    `read()` returns the whole lines appended since the last one (a line still being written waits for its
    newline). A file that was replaced (another inode) or truncated is read again from the start, and that read
    sets `reset` (drop what came before). Lines that are not a JSON object are skipped and counted in
    `bad_lines`."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._pos = 0
        self._buf = b""
        self._ino: int | None = None
        self.reset = False
        self.bad_lines = 0

    def read(self) -> list[dict]:
        self.reset = False
        try:
            st = os.stat(self.path)
        except OSError:
            return []
        if self._ino is not None and (st.st_ino != self._ino or st.st_size < self._pos):
            self._pos, self._buf, self.reset = 0, b"", True
        self._ino = st.st_ino
        if st.st_size == self._pos:
            return []
        try:
            with open(self.path, "rb") as f:
                f.seek(self._pos)
                data = f.read()
        except OSError:
            return []
        self._pos += len(data)
        *lines, self._buf = (self._buf + data).split(b"\n")
        out = []
        for raw in lines:
            if not raw.strip():
                continue
            try:
                rec = json.loads(raw)
            except ValueError:
                rec = None
            if isinstance(rec, dict):
                out.append(rec)
            else:
                self.bad_lines += 1
        return out


class JsonFile:
    """A JSON file written atomically (summary.json, ready.json, ...), followed: `read()` parses it again only when
    it changed; `value` is the last object read (None while the file is absent)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._key = None
        self.value: dict | None = None

    def read(self) -> dict | None:
        try:
            st = os.stat(self.path)
        except OSError:
            self._key, self.value = None, None
            return None
        key = (st.st_ino, st.st_size, st.st_mtime_ns)
        if key != self._key:
            try:
                value = json.loads(self.path.read_text())
            except (OSError, ValueError):
                return self.value  # caught mid-write by a writer that is not atomic: keep the last value
            self._key, self.value = key, value if isinstance(value, dict) else None
        return self.value


def atomic_write(path: Path, data: bytes, mode: int = 0o644) -> None:
    """Write via a temporary file, fsync and rename, so a crash never leaves a half-written file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_save_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr))
    atomic_write(path, buf.getvalue())


def atomic_write_json(path: Path, obj) -> None:
    atomic_write(path, (json.dumps(obj, indent=2, default=str) + "\n").encode())
