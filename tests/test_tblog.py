"""launch/tblog.py: TensorBoard event files read back record by record (TFRecord framing with masked CRC-32C
checked here, independently of the writer), and progress.csv."""

from __future__ import annotations

import csv
import json
import struct

import numpy as np
import pytest

pytest.importorskip("tensorboardX")

from tensorboardX.proto import event_pb2  # noqa: E402

from momarl.launch.tblog import RunLogs, TensorBoardLog, hparams_markdown, scalars_of_record  # noqa: E402


def _crc32c_table():
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_crc32c_known_value():
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value


def read_events(path) -> list:
    """TFRecord: uint64 length, uint32 masked_crc(length), data, uint32 masked_crc(data); data = Event proto."""
    raw = path.read_bytes()
    events, pos = [], 0
    while pos < len(raw):
        header = raw[pos:pos + 8]
        (length,) = struct.unpack("<Q", header)
        (len_crc,) = struct.unpack("<I", raw[pos + 8:pos + 12])
        assert len_crc == masked_crc(header), "length CRC mismatch"
        data = raw[pos + 12:pos + 12 + length]
        (data_crc,) = struct.unpack("<I", raw[pos + 12 + length:pos + 16 + length])
        assert data_crc == masked_crc(data), "data CRC mismatch"
        ev = event_pb2.Event()
        ev.ParseFromString(data)
        events.append(ev)
        pos += 16 + length
    assert pos == len(raw)
    return events


def scalars_in(events) -> dict[str, list[tuple[int, float]]]:
    out: dict[str, list] = {}
    for ev in events:
        for v in ev.summary.value:
            if v.HasField("simple_value"):
                out.setdefault(v.tag, []).append((ev.step, v.simple_value))
    return out


def record(t: int) -> dict:
    return {"t": t, "j_mean": [-1.0 - t, -2.0, 0.25 * t], "j_se": [0.1, 0.2, 0.3], "g_norm": 3.0 / t,
            "lam_mean": [0.5, 0.25, 0.25], "lam_disagreement": 1e-3 * t, "wall_time": 0.5, "samples": 400,
            "messages_per_agent": 12.0, "bytes_per_agent": 1024.0, "messages_lost": 0, "values_missing": 0,
            "lam_hat_mean": [0.2, 0.3, 0.5], "consensus_disagreement": 0.0}


def test_run_logs_event_file_and_progress_csv(tmp_path):
    config = {"algorithm": "distributed", "seed": 3, "env": {"n_agents": 3, "gamma": [0.9, 0.9, 0.9]},
              "params": {"eta_theta": 20.0, "kappa": 1}}
    (tmp_path / "config.json").write_text(json.dumps(config))
    logs = RunLogs(tmp_path)
    for t in (1, 2, 3):
        logs.write(record(t))
    logs.close()
    files = list(tmp_path.glob("events.out.tfevents.*"))
    assert len(files) == 1
    events = read_events(files[0])
    assert events[0].file_version.startswith("brain.Event:")
    sc = scalars_in(events)
    assert sc["charts/J1"] == [(1, -2.0), (2, -3.0), (3, -4.0)]
    assert sc["charts/J3"] == [(1, 0.25), (2, 0.5), (3, 0.75)]
    assert [s for s, _ in sc["charts/grad_norm"]] == [1, 2, 3]
    np.testing.assert_allclose([v for _, v in sc["charts/grad_norm"]], [3.0, 1.5, 1.0], rtol=1e-7)  # float32
    np.testing.assert_allclose([v for _, v in sc["charts/lambda_disagreement"]], [1e-3, 2e-3, 3e-3], rtol=1e-6)
    assert {"charts/J2", "charts/lambda1", "perf/wall_time", "faults/messages_lost"} <= set(sc)
    texts = [v for ev in events for v in ev.summary.value if v.tag.startswith("hyperparameters")]
    assert len(texts) == 1
    body = texts[0].tensor.string_val[0].decode()
    assert "|params.eta_theta|20.0|" in body and "|env.gamma_2|0.9|" in body

    with (tmp_path / "progress.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    assert rows[1]["t"] == "2" and float(rows[1]["j_mean_1"]) == -3.0 and float(rows[2]["j_mean_3"]) == 0.75
    assert "lam_mean_3" in rows[0] and "g_norm" in rows[0]


def test_reopened_run_logs_only_new_iterations(tmp_path):
    logs = RunLogs(tmp_path, config={"seed": 1})
    logs.write(record(1))
    logs.write(record(2))
    logs.close()
    logs = RunLogs(tmp_path, config={"seed": 1})  # e.g. finalize re-writing all of metrics.jsonl
    for t in (1, 2, 3):
        logs.write(record(t))
    logs.close()
    lines = (tmp_path / "progress.csv").read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("t,")
    assert [line.split(",")[0] for line in lines[1:]] == ["1", "2", "3"]
    events = [ev for f in sorted(tmp_path.glob("events.out.tfevents.*")) for ev in read_events(f)]
    assert sorted(s for s, _ in scalars_in(events)["charts/J1"]) == [1, 2, 3]  # each step once, over 2 files
    assert sum(v.tag.startswith("hyperparameters") for ev in events for v in ev.summary.value) == 1


def test_metrics_writer_feeds_tensorboard_and_csv(tmp_path):
    from momarl.launch.run import MetricsWriter

    w = MetricsWriter(tmp_path / "metrics.jsonl")
    for t in (1, 2):
        w.write(record(t))
    w.close()
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 2
    assert len((tmp_path / "progress.csv").read_text().splitlines()) == 3
    (f,) = tmp_path.glob("events.out.tfevents.*")
    assert scalars_in(read_events(f))["charts/J2"] == [(1, -2.0), (2, -2.0)]


def test_front_hypervolume_tag(tmp_path):
    tb = TensorBoardLog(tmp_path)
    tb.scalars({"eval/hypervolume": 1.5}, 1)
    tb.scalars({"eval/hypervolume": 2.5}, 2)
    tb.close()
    (f,) = tmp_path.glob("events.out.tfevents.*")
    assert scalars_in(read_events(f))["eval/hypervolume"] == [(1, 1.5), (2, 2.5)]


def test_scalars_of_record_and_markdown():
    sc = scalars_of_record(record(2))
    assert sc["charts/J1"] == -3.0 and sc["charts/J2_se"] == 0.2 and sc["charts/lambda_hat3"] == 0.5
    assert hparams_markdown({"a": {"b": 1}, "c": [1, 2]}) == "|param|value|\n|-|-|\n|a.b|1|\n|c_1|1|\n|c_2|2|"


def test_tensorboard_reader_when_installed(tmp_path):
    """TensorBoard's own reader, if tensorboard happens to be installed (it is not a dependency)."""
    ea_mod = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    logs = RunLogs(tmp_path, config={"seed": 1})
    logs.write(record(1))
    logs.close()
    acc = ea_mod.EventAccumulator(str(tmp_path))
    acc.Reload()
    assert acc.Scalars("charts/J1")[0].value == -2.0
