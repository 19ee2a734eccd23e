"""TensorBoard event files and a flat progress.csv next to a run's metrics.jsonl.

`RunLogs(run_dir)` is what MetricsWriter (launch/run.py) feeds every metrics line to:

- TensorBoard (tensorboardX, which needs numpy + protobuf only, no torch or TensorFlow): one
  events.out.tfevents.* file per writer in the run directory, global step = iteration t, with the tags of
  CleanRL / RLlib style dashboards:
    charts/J1, charts/J2, charts/J3       per-iteration estimate of J^m(theta_t) (the B actor episodes)
    charts/J1_se ...                      its standard error
    charts/grad_norm                      ||g_t||_2 = ||sum_m lambda_t^m g_t^m|| over all agents
    charts/lambda_disagreement            max_i ||lambda-hat_i - mean_j lambda-hat_j||_1
    charts/lambda1 ...                    mean over agents of lambda_{i,t}
    charts/consensus_disagreement         relative spread of the last consensus value
    perf/wall_time, perf/samples, perf/messages_per_agent, perf/bytes_per_agent
    faults/messages_lost, faults/values_missing
  and the run's config.json (when present) as text under "hyperparameters" (a markdown table of flat keys).
  Fronts (`momarl front`) add `eval/hypervolume` (step = number of finished runs).
  Read them with `tensorboard --logdir runs/` (tensorboard is not a dependency of this project).
- progress.csv: one row per metrics line, flat columns (lists become name_1 .. name_M), header written once;
  a re-opened run appends under the existing header, and only iterations not logged yet (see RunLogs).
"""

from __future__ import annotations

import csv
import json
import math
import os
import uuid
from pathlib import Path

from momarl.agent_node.runtime.rundir import RunDir

HPARAMS_TAG = "hyperparameters"

# metrics.jsonl field -> TensorBoard tag (lists: tag + "1" .. tag + "M", or the per-objective names below)
_SCALAR_TAGS = {
    "g_norm": "charts/grad_norm",
    "lam_disagreement": "charts/lambda_disagreement",
    "lam_spread": "charts/lambda_spread",
    "consensus_disagreement": "charts/consensus_disagreement",
    "wall_time": "perf/wall_time",
    "samples": "perf/samples",
    "messages_per_agent": "perf/messages_per_agent",
    "bytes_per_agent": "perf/bytes_per_agent",
    "messages_lost": "faults/messages_lost",
    "values_missing": "faults/values_missing",
}
_VECTOR_TAGS = {"j_mean": "charts/J{m}", "j_se": "charts/J{m}_se", "lam_mean": "charts/lambda{m}",
                "lam_hat_mean": "charts/lambda_hat{m}"}


def _number(v) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, int | float):
        return float(v)
    return None


def scalars_of_record(rec: dict) -> dict[str, float]:
    """TensorBoard tag -> value for one metrics line (non-finite values are kept: TensorBoard shows NaN)."""
    out: dict[str, float] = {}
    for key, tag in _SCALAR_TAGS.items():
        v = _number(rec.get(key))
        if v is not None:
            out[tag] = v
    for key, pattern in _VECTOR_TAGS.items():
        values = rec.get(key)
        if isinstance(values, list | tuple):
            for m, x in enumerate(values, start=1):
                v = _number(x)
                if v is not None:
                    out[pattern.format(m=m)] = v
    return out


def flatten(obj, prefix: str = "") -> dict[str, object]:
    """Nested dicts -> dotted keys; lists of scalars -> key_1 .. key_n; other values as they are."""
    out: dict[str, object] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, list | tuple) and all(not isinstance(x, dict | list | tuple) for x in obj):
        for i, x in enumerate(obj, start=1):
            out[f"{prefix}_{i}"] = x
    else:
        out[prefix] = json.dumps(obj) if isinstance(obj, list | tuple) else obj
    return out


def hparams_markdown(config: dict) -> str:
    """CleanRL's hyper-parameter text: a two-column markdown table of the flattened config."""
    rows = [f"|{k}|{v}|" for k, v in flatten(config).items()]
    return "|param|value|\n|-|-|\n" + "\n".join(rows)


class TensorBoardLog:
    """A tensorboardX SummaryWriter on `logdir` with scalar and text helpers."""

    def __init__(self, logdir: Path, flush_secs: int = 10):
        from tensorboardX import SummaryWriter

        self.logdir = Path(logdir)
        # tensorboardX names the file by the second and host only; two writers in one second would share it
        suffix = f".{os.getpid()}.{uuid.uuid4().hex[:8]}"
        self._writer = SummaryWriter(logdir=str(self.logdir), flush_secs=flush_secs, filename_suffix=suffix)

    def scalars(self, values: dict[str, float], step: int) -> None:
        for tag, v in values.items():
            self._writer.add_scalar(tag, v, global_step=step)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        self._writer.add_text(tag, text, global_step=step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class ProgressCsv:
    """progress.csv: flat columns, header once; appends under an existing header (extra keys dropped)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fields: list[str] | None = None
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                header = f.readline().strip()
            self._fields = header.split(",") if header else None
        self._file = self.path.open("a", newline="")
        self._writer: csv.DictWriter | None = None

    def write(self, rec: dict) -> None:
        row = flatten(rec)
        if self._writer is None:
            new = self._fields is None
            self._fields = self._fields or list(row)
            self._writer = csv.DictWriter(self._file, fieldnames=self._fields, extrasaction="ignore", restval="")
            if new:
                self._writer.writeheader()
        self._writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


class RunLogs:
    """TensorBoard events + progress.csv in `run_dir`, fed one metrics.jsonl record at a time.

    Each iteration is logged once: a record whose t is not above the last t already in progress.csv is skipped,
    so re-writing metrics.jsonl (`momarl finalize` merging a multi-process run) adds only what is missing. The
    hyper-parameter text is written with the first progress.csv of the folder.
    """

    def __init__(self, run_dir: Path, config: dict | None = None):
        self.run_dir = Path(run_dir)
        files = RunDir(self.run_dir)
        csv_path = files.progress_csv
        fresh = not csv_path.exists() or csv_path.stat().st_size == 0
        self.last_t = None if fresh else _last_t(csv_path)
        self.tb = TensorBoardLog(self.run_dir)
        self.csv = ProgressCsv(csv_path)
        for path in (files.config, files.run_config):  # train; launch / compose
            if config is not None:
                break
            try:
                config = json.loads(path.read_text())
            except (OSError, ValueError):
                config = None
        if fresh and isinstance(config, dict):
            self.tb.text(HPARAMS_TAG, hparams_markdown(config))

    def write(self, rec: dict) -> None:
        step = rec.get("t")
        step = int(step) if isinstance(step, int) and not isinstance(step, bool) else None
        if step is not None and self.last_t is not None and step <= self.last_t:
            return
        self.tb.scalars(scalars_of_record(rec), step)
        self.csv.write(rec)
        if step is not None:
            self.last_t = step

    def close(self) -> None:
        self.tb.close()
        self.csv.close()


def _last_t(path: Path) -> int | None:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in reversed(rows):
        try:
            return int(row.get("t") or "")
        except ValueError:
            continue
    return None
