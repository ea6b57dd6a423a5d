"""Faults lose no work (docs/faults.md): SIGTERM/SIGINT, corrupt or wrong-version checkpoints,
unwritable run directories and failed writes, non-finite updates, envs that raise, copied
run directories. Each test injects the fault into a tiny real run (test_training's configs)."""

from __future__ import annotations

import errno
import importlib.util
import shutil
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule
from test_training import TINY, hopper_cfg
from torch import nn
from torchrl.envs import Transform

from torchrl_modip import evaluate as evaluate_cli
from torchrl_modip.envs import make_env
from torchrl_modip.training import ConfigError, MODIPTrainer, load_checkpoint
from torchrl_modip.training import checkpoint as checkpoint_mod
from torchrl_modip.training import trainer as trainer_mod
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.trainer import RunStopped

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "examples" / "modip_d4rl.py"
ENV = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PATH": "/usr/bin:/bin"}


def stop_at_first_online_checkpoint(trainer: MODIPTrainer, monkeypatch) -> None:
    """Deliver SIGTERM to this process right after the first online checkpoint."""
    save, sent = trainer.save, []

    def save_then_signal():
        path = save()
        if trainer.state.stage == "online" and trainer.state.env_steps > 0 and not sent:
            sent.append(signal.SIGTERM)
            signal.raise_signal(signal.SIGTERM)
        return path

    monkeypatch.setattr(trainer, "save", save_then_signal)


def csv_steps(run_dir: Path, name: str) -> list[int]:
    path = next((run_dir / "logs").glob(f"*/scalars/{name}.csv"))
    return [int(line.split(",")[0]) for line in path.read_text().splitlines()]


def stopped_run(root: Path, tmp_path: Path, monkeypatch, *overrides: str) -> MODIPTrainer:
    """A tiny run (40 online steps, checkpoints every 20) stopped by SIGTERM at env step 20."""
    trainer = MODIPTrainer(hopper_cfg(root, tmp_path, *overrides))
    stop_at_first_online_checkpoint(trainer, monkeypatch)
    with pytest.raises(RunStopped) as info:
        trainer.train()
    assert info.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handlers are restored
    return trainer


def resume(trainer: MODIPTrainer, run_dir: Path | None = None) -> dict:
    cfg = trainer.cfg.replace(resume=True)
    return MODIPTrainer(cfg, run_dir=run_dir or trainer.run_dir).train()


# ---------------------------------------------------------------------------- signals
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_checkpoints_and_resumes(minari_root, tmp_path, sig):  # noqa: F811
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        str(SCRIPT),
        "preset=smoke",
        *hopper_cfg_args(minari_root),
        f"run_dir={run_dir}",
        "online.total_steps=200",
        "eval.every=100",
        "online.checkpoint_every=60",
    ]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = run_dir / "checkpoints" / "last.pt"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
        if ckpt.is_file() and torch.load(ckpt, weights_only=False)["state"]["env_steps"] >= 60:
            break
    time.sleep(0.3)
    proc.send_signal(sig)
    stderr = proc.communicate(timeout=120)[1].decode()
    assert proc.returncode == 128 + sig, stderr[-2000:]
    last_line = stderr.strip().splitlines()[-1]
    assert last_line.startswith(f"stopped by {signal.Signals(sig).name} at stage online")
    stopped_at = torch.load(ckpt, weights_only=False)["state"]["env_steps"]
    assert 60 <= stopped_at < 200

    out = subprocess.run(cmd + ["resume=true"], capture_output=True, text=True, env=ENV)
    assert out.returncode == 0, out.stderr[-2000:]
    assert torch.load(ckpt, weights_only=False)["state"]["env_steps"] == 200
    assert csv_steps(run_dir, "train/loss_q") == list(range(20, 201, 20))
    assert csv_steps(run_dir, "eval/planner_metric") == [0, 100, 200]


def hopper_cfg_args(root: Path) -> list[str]:
    """test_training's TINY overrides and dataset, as command-line arguments."""
    return [
        f"task.dataset_root={root}",
        "task.dataset=test/hopper/random-v0",
        *[a for a in TINY if not a.startswith(("online.total_steps", "eval.every"))],
    ]


# ---------------------------------------------------------------------------- checkpoints
def test_corrupt_last_falls_back_to_previous(minari_root, tmp_path, monkeypatch, capsys):  # noqa: F811
    trainer = stopped_run(minari_root, tmp_path, monkeypatch)
    ckpts = trainer.run_dir / "checkpoints"
    last = ckpts / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])  # truncated
    capsys.readouterr()
    results = resume(trainer)
    note = [line for line in capsys.readouterr().err.splitlines() if line.startswith("resume:")]
    assert len(note) == 1 and str(last) in note[0] and "previous.pt" in note[0]
    assert results["env_steps"] == 40 and (ckpts / "last.pt.corrupt").is_file()
    assert load_checkpoint(ckpts / "previous.pt")["state"]["stage"] == "online"


@pytest.mark.parametrize("damage", ["truncated", "garbage", "version"])
def test_evaluate_bad_checkpoint_one_line(tmp_path, capsys, damage):
    path = tmp_path / "last.pt"
    checkpoint_mod.save_checkpoint({"version": 99, "agent": {}}, path)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:50])
    elif damage == "garbage":
        path.write_bytes(b"not a checkpoint")
    assert evaluate_cli.main([f"checkpoint={path}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0]
    if damage == "version":
        assert "version 99" in err[0]


def test_unwritable_run_dir_refused_before_work(minari_root, tmp_path):  # noqa: F811
    (tmp_path / "file").write_text("")
    cfg = hopper_cfg(minari_root, tmp_path, f"run_dir={tmp_path / 'file' / 'run'}")
    with pytest.raises(ConfigError, match="^run_dir: cannot write checkpoints in"):
        MODIPTrainer(cfg)


def test_failed_write_keeps_previous_checkpoint(minari_root, tmp_path, monkeypatch, capsys):  # noqa: F811
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path))
    save, calls = checkpoint_mod.torch.save, []

    def full_disk(obj, f, *args, **kwargs):
        calls.append(obj["state"]["stage"])
        if obj["state"]["stage"] == "online" and obj["state"]["env_steps"] > 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        save(obj, f, *args, **kwargs)

    monkeypatch.setattr(checkpoint_mod.torch, "save", full_disk)
    with pytest.raises(RunStopped) as info:
        trainer.train()
    assert info.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: cannot write checkpoint") and "No space" in err[-1]
    ckpts = trainer.run_dir / "checkpoints"
    kept = ["last.pt", "pretrained_model.pt", "previous.pt"]  # the model stage's end: init_from
    assert sorted(p.name for p in ckpts.iterdir()) == kept
    assert load_checkpoint(ckpts / "last.pt")["state"]["stage"] == "online"


# ---------------------------------------------------------------------------- non-finite
def test_nonfinite_update_is_skipped(minari_root, tmp_path):  # noqa: F811
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path))
    batch = trainer.buffer.sample(0)
    batch.get(("next", "reward"))[0] = float("nan")
    before = {k: v.clone() for k, v in trainer.model_loss.state_dict().items()}
    metrics = trainer._model_update(batch)
    assert metrics["skipped_model"] == 1.0
    after = trainer.model_loss.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # networks and EMA targets
    assert not trainer.model_optim.state  # no Adam step taken


def test_diverging_run_stops_keeping_last_checkpoint(minari_root, tmp_path, monkeypatch, capsys):  # noqa: F811
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path, "optim.max_nonfinite=3"))
    sample = trainer.buffer.sample

    def nan_reward_after_step_20(t):
        batch = sample(t)
        if trainer.state.env_steps > 20:
            batch.get(("next", "reward")).fill_(float("nan"))
        return batch

    monkeypatch.setattr(trainer.buffer, "sample", nan_reward_after_step_20)
    with pytest.raises(RunStopped) as info:
        trainer.train()
    assert info.value.code == 1
    assert "3 consecutive updates had a non-finite" in capsys.readouterr().err
    assert trainer.state.skipped_updates == 3
    ckpt = load_checkpoint(trainer.run_dir / "checkpoints" / "last.pt")
    assert ckpt["state"]["env_steps"] == 20 and ckpt["state"]["skipped_updates"] == 0
    assert all(v.isfinite().all() for v in ckpt["model_loss"].values() if v.is_floating_point())


# ---------------------------------------------------------------------------- run directory
def test_copied_run_logs_into_its_own_directory(minari_root, tmp_path, monkeypatch):  # noqa: F811
    trainer = stopped_run(minari_root, tmp_path, monkeypatch)
    copy = tmp_path / "copy"
    shutil.copytree(trainer.run_dir, copy)
    monkeypatch.undo()
    resume(trainer)
    resume(trainer, run_dir=copy)
    for run_dir in (trainer.run_dir, copy):
        assert csv_steps(run_dir, "train/loss_q") == [20, 40]
        assert csv_steps(run_dir, "eval/planner_metric") == [0, 40]


# ---------------------------------------------------------------------------- envs that raise
class CrashAt(Transform):
    """Raises from inside the env's step at its ``at``-th step, as a simulator would."""

    def __init__(self, at: int):
        super().__init__()
        self.steps, self.at = 0, at

    def _step(self, tensordict, next_tensordict):
        self.steps += 1
        if self.steps == self.at:
            raise RuntimeError("MuJoCo instability")
        return next_tensordict


def crashing_hopper(at: int):
    env = make_env("hopper", seed=0)
    env.append_transform(CrashAt(at))
    return env


def test_env_error_in_trainer_truncates_and_continues(minari_root, tmp_path, monkeypatch):  # noqa: F811
    make = trainer_mod._make_collect_env

    def crashing(*args):
        env = make(*args)
        env.append_transform(CrashAt(7))
        return env

    monkeypatch.setattr(trainer_mod, "_make_collect_env", crashing)
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path))
    results = trainer.train()
    assert results["env_steps"] == 40 and trainer.state.env_errors >= 2
    logged = next((trainer.run_dir / "logs").glob("*/scalars")) / "train/env_errors.csv"
    assert int(float(logged.read_text().splitlines()[-1].split(",")[1])) == trainer.state.env_errors


RAY = pytest.param(
    "ray",
    marks=[
        pytest.mark.slow,
        pytest.mark.ray,
        pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="needs Ray"),
    ],
)


@pytest.mark.parametrize("kind", ["sync", "async", RAY])
def test_env_error_in_collector_ends_episode(kind):
    policy = TensorDictModule(
        nn.Sequential(nn.Linear(11, 3), nn.Tanh()), ["observation"], ["action"]
    )
    collector = OnlineCollector(
        kind, [partial(crashing_hopper, 5)], policy, frames_per_batch=12, total_frames=24
    )
    try:
        batch = torch.cat([b.reshape(-1) for b in collector], 0)  # ray: [1, T] batches
    finally:
        collector.shutdown()
    error = batch.get(("next", "env_error")).squeeze(-1)
    assert error.sum() >= 2  # the rebuilt env crashes again at its own 5th step
    for key in ("done", "truncated"):
        assert batch.get(("next", key)).squeeze(-1)[error].all()
    assert not batch.get(("next", "terminated")).squeeze(-1)[error].any()
    traj = batch.get(("collector", "traj_ids"))
    first = int(error.nonzero()[0])
    assert traj[first + 1] == traj[first] + 1  # the next step starts a fresh episode
