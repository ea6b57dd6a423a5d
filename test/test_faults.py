"""Faults lose no work (docs/faults.md): SIGTERM/SIGINT, corrupt or wrong-version checkpoints,
unwritable run directories and failed writes, non-finite updates, envs that raise, copied
run directories. Each test injects the fault into a tiny real run (test_training's configs)."""

from __future__ import annotations

import errno
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from test_training import TINY, hopper_cfg
from torch import nn
from torchrl.envs import Transform

from torchrl_modip import evaluate as evaluate_cli
from torchrl_modip.data import DatasetError, dataset_fingerprint, load_d4rl_hdf5, load_minari
from torchrl_modip.envs import make_env
from torchrl_modip.training import ConfigError, MODIPTrainer, load_checkpoint
from torchrl_modip.training import checkpoint as checkpoint_mod
from torchrl_modip.training import setup as setup_mod
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.outputs import lock_run_dir
from torchrl_modip.training.recording import collect
from torchrl_modip.training.trainer import RunStopped

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "examples" / "modip_d4rl.py"
ENV = {"OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PATH": "/usr/bin:/bin"}
HERE = {**ENV, "PYTHONPATH": str(ROOT)}  # this checkout's package, from any working directory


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
    updater = trainer.agent.updater
    before = {k: v.clone() for k, v in updater.model_loss.state_dict().items()}
    metrics = trainer.agent.update_model(batch)
    assert metrics["skipped_model"] == 1.0
    after = updater.model_loss.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # networks and EMA targets
    assert not updater.model_optim.state  # no Adam step taken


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
    make = setup_mod.make_collect_env

    def crashing(*args):
        env = make(*args)
        env.append_transform(CrashAt(7))
        return env

    monkeypatch.setattr(setup_mod, "make_collect_env", crashing)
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


# ---------------------------------------------------------------------------- one process per run
def last_error_line(stderr: str) -> str:
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert "Traceback" not in stderr, stderr[-3000:]
    return lines[-1]


def test_second_process_is_refused_while_a_run_holds_its_directory(
    minari_root,  # noqa: F811
    tmp_path,
    monkeypatch,
):
    trainer = stopped_run(minari_root, tmp_path, monkeypatch)
    monkeypatch.undo()
    holder = MODIPTrainer(trainer.cfg.replace(resume=True), run_dir=trainer.run_dir)
    before = csv_steps(trainer.run_dir, "train/loss_q")
    cmd = [sys.executable, "-m", "torchrl_modip.train", "preset=smoke"]
    cmd += [*hopper_cfg_args(minari_root), f"run_dir={trainer.run_dir}", "resume=true"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=HERE, timeout=300, cwd=ROOT)
    assert out.returncode == 2, out.stderr[-2000:]
    line = last_error_line(out.stderr)
    assert line.startswith("error: run_dir:") and f"pid {os.getpid()}" in line
    assert csv_steps(trainer.run_dir, "train/loss_q") == before  # nothing written by the second
    assert holder.train()["env_steps"] == 40
    assert csv_steps(trainer.run_dir, "train/loss_q") == [20, 40]


def test_lock_of_a_killed_process_is_gone(tmp_path):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pathlib import Path; "
         "from torchrl_modip.training.outputs import lock_run_dir; "
         "lock = lock_run_dir(Path(sys.argv[1])); print('locked', flush=True); time.sleep(600)",
         str(tmp_path)],
        stdout=subprocess.PIPE, text=True, env=HERE,
    )  # fmt: skip
    assert holder.stdout.readline().strip() == "locked"
    with pytest.raises(ConfigError, match=f"in use by another process \\(pid {holder.pid},"):
        lock_run_dir(tmp_path)
    holder.kill()
    holder.wait()
    lock_run_dir(tmp_path).release()  # SIGKILL leaves no stale lock


# ---------------------------------------------------------------------------- model-stage file
def test_pretrained_model_survives_in_place_damage_to_last(
    minari_root,  # noqa: F811
    tmp_path,
    monkeypatch,
):
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path))

    def killed_during_bc():
        raise KeyboardInterrupt  # the process dies before BC's first checkpoint

    monkeypatch.setattr(trainer, "_pretrain_bc", killed_during_bc)
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    ckpts = trainer.run_dir / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["last.pt", "pretrained_model.pt"]
    with open(ckpts / "last.pt", "r+b") as f:  # damaged in place (not replaced)
        f.truncate(1000)
    pretrained = load_checkpoint(ckpts / "pretrained_model.pt")
    assert (pretrained["state"]["stage"], pretrained["state"]["stage_step"]) == ("bc", 0)


# ---------------------------------------------------------------------------- dataset identity
def test_resume_refuses_other_data_under_the_same_id(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    collect("hopper", "test/hopper/random-v0", 6, root=root, seed=0)
    old = dataset_fingerprint(load_minari("test/hopper/random-v0", root=root))
    trainer = stopped_run(root, tmp_path, monkeypatch)
    monkeypatch.undo()
    assert (
        load_checkpoint(trainer.run_dir / "checkpoints" / "last.pt")["dataset_fingerprint"] == old
    )
    collect("hopper", "test/hopper/random-v0", 6, root=root, seed=1, overwrite=True)
    new = dataset_fingerprint(load_minari("test/hopper/random-v0", root=root))
    with pytest.raises(ValueError, match=f"fingerprint {old}.*fingerprint {new}.*resume=false"):
        MODIPTrainer(trainer.cfg.replace(resume=True), run_dir=trainer.run_dir)


# ---------------------------------------------------------------------------- leftovers, links
def test_fallback_resume_leaves_no_temporary_files(minari_root, tmp_path, monkeypatch):  # noqa: F811
    trainer = stopped_run(minari_root, tmp_path, monkeypatch)
    monkeypatch.undo()
    ckpts = trainer.run_dir / "checkpoints"
    (ckpts / "last.pt").write_bytes(b"garbage")
    resumed = MODIPTrainer(trainer.cfg.replace(resume=True), run_dir=trainer.run_dir)
    # last.pt is restored as a copy of previous.pt: damage to one in place leaves the other
    assert not (ckpts / "last.pt").samefile(ckpts / "previous.pt")
    assert resumed.train()["env_steps"] == 40
    assert not [p.name for p in ckpts.iterdir() if ".tmp" in p.name]


def test_hard_linked_copy_leaves_the_original_untouched(minari_root, tmp_path, monkeypatch):  # noqa: F811
    trainer = stopped_run(minari_root, tmp_path, monkeypatch)
    monkeypatch.undo()
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-al", str(trainer.run_dir), str(copy)], check=True)
    original = {p: p.read_bytes() for p in trainer.run_dir.rglob("*") if p.is_file()}
    resume(trainer, run_dir=copy)
    assert {p: p.read_bytes() for p in original} == original
    assert csv_steps(copy, "train/loss_q") == [20, 40]
    assert csv_steps(trainer.run_dir, "train/loss_q") == [20]


# ---------------------------------------------------------------------------- full disk
FILE_SIZE_LIMIT = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))
from torchrl_modip import {module}
sys.exit({module}.main(sys.argv[2:]))
"""


def test_checkpoint_too_large_for_the_disk_is_one_line(minari_root, tmp_path):  # noqa: F811
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-c", FILE_SIZE_LIMIT.format(module="train"), "1000000"]
    cmd += ["preset=smoke", *hopper_cfg_args(minari_root), f"run_dir={run_dir}"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=HERE, timeout=300, cwd=ROOT)
    assert out.returncode == 1, out.stderr[-2000:]
    line = last_error_line(out.stderr)
    assert line.startswith("error: cannot write checkpoint") and "File too large" in line
    assert "is intact" in line
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["state"]["stage"] == "online"


def test_full_disk_at_a_log_write_is_one_line(minari_root, tmp_path, capsys):  # noqa: F811
    trainer = MODIPTrainer(hopper_cfg(minari_root, tmp_path))
    scalars = Path(trainer.logger.experiment.log_dir) / "scalars" / "pretrain_bc"
    scalars.mkdir(parents=True)
    for key in trainer.agent.update_bc(trainer.buffer.sample(0)):
        (scalars / f"{key}.csv").symlink_to("/dev/full")  # every write: ENOSPC from the kernel
    with pytest.raises(RunStopped) as info:
        trainer.train()
    assert info.value.code == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("error: cannot write") and "No space left on device" in line
    last = trainer.run_dir / "checkpoints" / "last.pt"
    assert f"the last checkpoint {last} is intact" in line
    assert load_checkpoint(last)["state"]["stage"] == "bc"


# ---------------------------------------------------------------------------- collect
def test_interrupted_overwrite_keeps_the_old_dataset(tmp_path):
    root, dataset_id = tmp_path / "minari", "test/hopper/a-v0"
    collect("hopper", dataset_id, 1, root=root)
    old = dataset_fingerprint(load_minari(dataset_id, root=root))
    cmd = [sys.executable, "-m", "torchrl_modip.collect", "task=hopper", f"dataset_id={dataset_id}",
           "episodes=500", f"root={root}", "overwrite=true", "seed=1"]  # fmt: skip
    for sig in (signal.SIGINT, signal.SIGTERM):
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=HERE, cwd=ROOT)
        deadline = time.time() + 120
        while not list(root.glob(".collect-*/tmp*/main_data.hdf5")) and time.time() < deadline:
            time.sleep(0.1)  # recording has started
        proc.send_signal(sig)
        stderr = proc.communicate(timeout=120)[1]
        assert proc.returncode == 128 + sig, stderr[-2000:]
        line = last_error_line(stderr)
        assert line.startswith(f"collect: stopped by {signal.Signals(sig).name}")
        assert dataset_fingerprint(load_minari(dataset_id, root=root)) == old
        assert sorted(p.name for p in root.iterdir()) == ["test"]  # no staging left behind


def test_staging_of_a_killed_collect_is_removed(tmp_path):
    root = tmp_path / "minari"
    stale = root / ".collect-999999999-x" / "tmpabc"  # no such pid (above Linux's pid_max)
    stale.mkdir(parents=True)
    (stale / "main_data.hdf5").write_bytes(b"half a recording")
    collect("hopper", "test/hopper/a-v0", 1, root=root)
    assert sorted(p.name for p in root.iterdir()) == ["test"]


def test_collect_into_a_full_root_is_one_line(tmp_path):
    root = tmp_path / "minari"
    cmd = [sys.executable, "-c", FILE_SIZE_LIMIT.format(module="collect"), "300000"]
    cmd += ["task=hopper", "dataset_id=test/hopper/full-v0", "episodes=50", f"root={root}"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=HERE, timeout=300, cwd=ROOT)
    assert out.returncode == 2, out.stderr[-2000:]  # not -11: h5py is never asked to write
    line = last_error_line(out.stderr)
    assert line.startswith("collect: error: Minari root") and "test/hopper/full-v0" in line
    assert sorted(p.name for p in root.iterdir()) == []  # no tmp*/main_data.hdf5 left


def test_interrupted_fallback_recording_leaves_no_dataset(tmp_path):
    root = tmp_path / "minari"
    cmd = [sys.executable, "-m", "torchrl_modip.train", "preset=smoke", "task=hopper",
           f"task.dataset_root={root}", "task.download=false", "task.collect_episodes=500",
           f"runs_root={tmp_path / 'runs'}"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=HERE
    )
    deadline = time.time() + 180
    while not list(root.glob(".collect-*/tmp*/main_data.hdf5")) and time.time() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    stderr = proc.communicate(timeout=120)[1]
    assert proc.returncode == 128 + signal.SIGTERM, stderr[-2000:]
    assert last_error_line(stderr).startswith("collect: stopped by SIGTERM")
    assert not (root / "local" / "hopper" / "random500-v0").exists()
    assert not list(root.glob(".collect-*"))


# ---------------------------------------------------------------------------- extreme values
def test_overflowing_rewards_are_refused_at_load(tmp_path):
    path = tmp_path / "hopper.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((50, 11), np.float32)
        f["actions"] = np.zeros((50, 3), np.float32)
        f["rewards"] = np.full(50, 1e30, np.float32)
        f["terminals"] = np.zeros(50, bool)
        f["timeouts"] = np.zeros(50, bool)
    with pytest.raises(DatasetError, match="field 'rewards'.*above 1.8e\\+16.*1e\\+30"):
        load_d4rl_hdf5(path)


def with_rewards(td, value: float, rows: slice):
    td = td.clone()
    td.get(("next", "reward"))[rows] = value
    return td


def test_divergence_before_any_checkpoint_says_so(minari_root, tmp_path, capsys):  # noqa: F811
    td = with_rewards(load_minari("test/hopper/random-v0", root=minari_root), 1e30, slice(None))
    cfg = hopper_cfg(minari_root, tmp_path, "optim.max_nonfinite=3")
    trainer = MODIPTrainer(cfg, dataset=td)
    with pytest.raises(RunStopped):
        trainer.train()
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no checkpoint was written yet" in line and "is from before" not in line
    assert not (trainer.run_dir / "checkpoints" / "last.pt").exists()


def test_skipped_updates_are_warned_and_counted(minari_root, tmp_path, capsys):  # noqa: F811
    td = load_minari("test/hopper/random-v0", root=minari_root)
    td = with_rewards(td, 1e30, slice(0, len(td), len(td) // 10))  # 10 of the steps
    results = MODIPTrainer(hopper_cfg(minari_root, tmp_path), dataset=td).train()
    assert results["skipped_updates"] > 0
    saved = json.loads((Path(results["run_dir"]) / "results.json").read_text())
    assert saved["skipped_updates"] == results["skipped_updates"]
    warnings = [line for line in capsys.readouterr().err.splitlines() if "skipped" in line]
    counts = [int(re.search(r"skipped (\d+) update", line).group(1)) for line in warnings]
    assert all(line.startswith("warning: stage ") for line in warnings)
    assert sum(counts) == results["skipped_updates"]


# ---------------------------------------------------------------------------- interpreter exit
EXIT_SCRIPT = """
from torchrl.collectors import MultiSyncCollector

from torchrl_modip.envs import make_env
from torchrl_modip.modules import Critic, LatentWorldModel
from torchrl_modip.planners import DPGuidedMPPIPlanner


def env_fn():
    return make_env("halfcheetah", seed=0)


def main():
    env = env_fn()  # the first env built inside main: TorchRL used to keep this frame alive
    planner = DPGuidedMPPIPlanner(
        LatentWorldModel(17, 6), Critic(50, 6), env.action_spec,
        num_samples=16, num_elites=4, iterations=1,
    )
    collector = MultiSyncCollector([env_fn], planner, frames_per_batch=10, total_frames=10)
    for _ in collector:
        pass
    collector.shutdown()
    print("main returned", flush=True)


if __name__ == "__main__":
    main()
"""


def test_script_with_a_multiprocess_collector_exits(tmp_path):
    script = tmp_path / "script.py"
    script.write_text(EXIT_SCRIPT)
    out = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=HERE, cwd=ROOT,
        timeout=150,
    )  # fmt: skip
    assert out.returncode == 0 and "main returned" in out.stdout, out.stderr[-2000:]
