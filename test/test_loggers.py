"""TorchRL's TensorBoard, MLflow and W&B (offline) loggers used for real: a short
run stopped by SIGTERM and resumed logs each step once, read back with each library's own
reader. Needs ``pip install -e ".[loggers]"``."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
from test_faults import resume, stopped_run

STEPS = [20, 40]  # train/* of the tiny run: online.log_every=20, 40 online steps, stopped at 20


def _run(root: Path, tmp_path: Path, monkeypatch, logger: str) -> Path:
    trainer = stopped_run(root, tmp_path, monkeypatch, f"logger={logger}")
    monkeypatch.undo()
    resume(trainer)
    return trainer.run_dir


def test_tensorboard(minari_root, tmp_path, monkeypatch):  # noqa: F811
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = _run(minari_root, tmp_path, monkeypatch, "tensorboard")
    (log_dir,) = (run_dir / "logs").iterdir()  # one experiment, both processes' event files
    events = EventAccumulator(str(log_dir))
    events.Reload()
    assert [e.step for e in events.Scalars("train/loss_q")] == STEPS
    assert [e.step for e in events.Scalars("eval/planner_metric")] == [0, 40]


def test_mlflow(minari_root, tmp_path, monkeypatch):  # noqa: F811
    pytest.importorskip("mlflow")
    from mlflow import MlflowClient

    run_dir = _run(minari_root, tmp_path, monkeypatch, "mlflow")
    client = MlflowClient(f"sqlite:///{run_dir / 'logs' / 'mlflow.db'}")
    (experiment,) = [e for e in client.search_experiments() if e.name != "Default"]
    (run,) = client.search_runs([experiment.experiment_id])  # the resumed run continued it
    history = client.get_metric_history(run.info.run_id, "train/loss_q")
    assert sorted(m.step for m in history) == STEPS
    assert sorted(
        m.step for m in client.get_metric_history(run.info.run_id, "eval/planner_metric")
    ) == [0, 40]


def _wandb_records(path: Path):
    """The records of a ``run-<id>.wandb`` file: W&B's LevelDB-style log (a 7-byte file
    header, 32 KiB blocks, each record a 7-byte ``<crc32, length, type>`` header and its data,
    types 1 full, 2 first, 3 middle, 4 last). wandb 0.31 ships no Python reader for it."""
    data, index, block, chunks = path.read_bytes(), 7, 32768, []
    while index + 7 <= len(data):
        if block - index % block < 7:  # the block's tail is padding
            index += block - index % block
            continue
        _, length, kind = struct.unpack("<IHB", data[index : index + 7])
        chunks.append(data[index + 7 : index + 7 + length])
        index += 7 + length
        if kind in (1, 4):
            yield b"".join(chunks)
            chunks = []


def _wandb_history(path: Path) -> list[dict]:
    """The history rows (logged steps) of an offline W&B run file."""
    from wandb.proto import wandb_internal_pb2

    rows = []
    for data in _wandb_records(path):
        record = wandb_internal_pb2.Record()
        record.ParseFromString(data)
        if record.WhichOneof("record_type") == "history":
            rows.append(
                {
                    item.key or "/".join(item.nested_key): json.loads(item.value_json)
                    for item in record.history.item
                }
            )
    return rows


def test_wandb_offline(minari_root, tmp_path, monkeypatch):  # noqa: F811
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run_dir = _run(minari_root, tmp_path, monkeypatch, "wandb")
    files = sorted((run_dir / "logs" / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len({f.name for f in files}) == 1  # the resumed process wrote to the same run id
    rows = [row for f in files for row in _wandb_history(f)]
    steps = [row["train/step"] for row in rows if "train/loss_q" in row]  # TorchRL's key
    assert steps == STEPS, rows[:3]
