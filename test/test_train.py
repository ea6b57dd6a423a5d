"""``python -m torchrl_modip.train``: the installed entry point (a wheel in a fresh venv), Hydra's
flags and sweeps, and the inputs it refuses before any work."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest
import torch
import yaml
from conftest import TINY_SIZES

from torchrl_modip import train

ROOT = Path(__file__).resolve().parent.parent
ENV = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
# The smoke preset shrunk further so that one run takes seconds on one thread.
TINY = [
    "preset=smoke",
    *TINY_SIZES,
    "online.total_steps=20",
    "online.frames_per_batch=20",
    "eval.every=20",
    "task.download=false",
    "task.collect_episodes=1",
]


def hopper_args(root: Path, tmp_path: Path) -> list[str]:
    return [
        *TINY,
        f"task.dataset_root={root}",
        "task.dataset=test/hopper/random-v0",
        f"runs_root={tmp_path / 'runs'}",
    ]


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# ------------------------------------------------------------------- Hydra's flags and sweeps
def test_hydra_help_and_cfg_job(capsys):
    assert train.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "== Configuration groups ==" in out and "preset: paper, quick, smoke" in out
    assert "recipe: competent, default" in out
    assert "task: can, halfcheetah, hopper, kitchen-complete" in out  # from envs.TASKS
    assert train.main(["--cfg", "job", "task=walker2d", "seed=3"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["task"]["name"] == "walker2d" and cfg["seed"] == 3


@pytest.mark.parametrize(
    "args, expected",
    [
        (["-m", "seed=0,1", "foo=1"], "Could not override 'foo'"),
        (["-m", "planner.num_samples=16,abc"], "planner.num_samples: expected an integer"),
        (["--multirun", "task=hopper,nope"], "Could not find 'task/nope'"),
        (["-m", "seed=0,1", "init_from=none.pt"], "init_from: .*none.pt"),
    ],
)
def test_sweep_checks_every_job_before_the_first_runs(args, expected, tmp_path, capsys):
    assert train.main([*args, f"runs_root={tmp_path}"]) == 2
    assert re.search(expected, one_error_line(capsys))
    assert not any(tmp_path.iterdir())


@pytest.mark.integration
def test_sweep_one_run_directory_per_job(minari_root, tmp_path):
    cmd = [sys.executable, "-m", "torchrl_modip.train", "-m", "seed=0,1"]
    out = subprocess.run(
        cmd + hopper_args(minari_root, tmp_path),
        capture_output=True,
        text=True,
        env=ENV,
        cwd=tmp_path,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    runs = sorted((tmp_path / "runs").glob("*/*/results.json"))
    assert [p.parent.parent.name for p in runs] == ["hopper-smoke-none-s0", "hopper-smoke-none-s1"]
    assert [yaml.safe_load((p.parent / "config.yaml").read_text())["seed"] for p in runs] == [0, 1]
    assert len(list((tmp_path / "multirun").glob("*/*/multirun.yaml"))) == 1  # Hydra's own


# ------------------------------------------------------------------ the installed package
@pytest.mark.packaging
@pytest.mark.integration
def test_installed_wheel_trains_from_another_directory(minari_root, tmp_path):
    """``pip install <wheel>`` (not editable) in a fresh venv: configs come from the package."""
    src = tmp_path / "src"  # a copy: building in the checkout would leave build/ behind
    src.mkdir()
    for name in ("setup.py", "pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("torchrl_modip", "configs"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    wheels, env_dir = tmp_path / "wheels", tmp_path / "venv"
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", wheels, src],
        check=True,
        timeout=300,
    )
    (wheel,) = wheels.glob("torchrl_modip-*.whl")
    venv.create(env_dir, system_site_packages=True)  # torch & co. come from this interpreter
    python = env_dir / "bin" / "python"
    subprocess.run(
        [python, "-m", "pip", "-q", "install", "--no-deps", "--ignore-installed", wheel],
        check=True,
        timeout=300,
    )
    shutil.rmtree(src)
    workdir = tmp_path / "elsewhere"
    workdir.mkdir()
    # the installed package only: no PYTHONPATH pointing at a source tree
    env = {k: v for k, v in ENV.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [env_dir / "bin" / "torchrl-modip-train", *hopper_args(minari_root, tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=workdir,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "MODIP planner" in out.stdout
    where = subprocess.run(
        [python, "-c", "import torchrl_modip.configs as c; print(c.__file__)"],
        capture_output=True,
        text=True,
        env=env,
        cwd=workdir,
        check=True,
    ).stdout
    assert Path(where).is_relative_to(env_dir)


# ---------------------------------------------------------- wrong inputs, refused up front
@pytest.mark.parametrize(
    "args, expected",
    [
        (["task.dataset=test/hopper/randon-v0"], "Minari dataset 'test/hopper/randon-v0'"),
        (["task.dataset_kind=d4rl_hdf5", "task.dataset=/nope/hopper.hdf5"], "/nope/hopper.hdf5"),
    ],
)
def test_explicit_missing_dataset_is_an_error(minari_root, tmp_path, capsys, args, expected):
    """Only the default dataset may be replaced by a recorded one; a named one must exist."""
    assert train.main([*hopper_args(minari_root, tmp_path), *args]) == 2
    assert expected in one_error_line(capsys)
    assert not (minari_root / "local").exists() and not (tmp_path / "runs").exists()


def test_dataset_of_another_env_is_refused_by_name(minari_root, tmp_path, capsys):
    """Walker2d's data has HalfCheetah's shapes (17/6); Minari's env_spec tells them apart."""
    args = [*hopper_args(minari_root, tmp_path), "task=halfcheetah"]
    assert train.main([*args, "task.dataset=test/walker2d/random-v0"]) == 2
    line = one_error_line(capsys)
    assert "recorded on Walker2d-v5, but the task's env is HalfCheetah-v5" in line


def test_unavailable_device_is_refused_before_recording(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # also on a GPU machine
    empty = tmp_path / "empty_root"
    args = [*TINY, f"task.dataset_root={empty}", f"runs_root={tmp_path / 'runs'}"]
    assert train.main([*args, "device=cuda"]) == 2
    assert "device: cuda is not available" in one_error_line(capsys)
    assert not empty.exists()


@pytest.fixture
def seen(monkeypatch) -> list:
    """The configs the entry point builds trainers with (no trainer is built)."""
    configs = []

    class Trainer:
        def __init__(self, cfg):
            configs.append(cfg)
            raise FileNotFoundError("stopped before training")

    monkeypatch.setattr(train, "MODIPTrainer", Trainer)
    return configs


@pytest.fixture
def finished_run(minari_root, tmp_path) -> list[str]:
    """The arguments of a finished tiny run, with its run_dir."""
    args = [*hopper_args(minari_root, tmp_path), f"run_dir={tmp_path / 'run'}"]
    assert train.main(args) == 0
    return args


def test_resume_refuses_changes_to_the_run_by_name(finished_run, capsys):
    capsys.readouterr()
    args = [*finished_run, "resume=true", "online.total_steps=40"]
    changes = ["planner.num_samples=32", "seed=1", "recipe=competent", "ablation=prior_mlp"]
    assert train.main([*args, *changes]) == 2
    line = one_error_line(capsys)
    assert "resume=true cannot change planner.num_samples (16 -> 32), seed (0 -> 1), " in line
    assert "recipe (default -> competent), ablation (none -> prior_mlp)" in line
    assert "online.total_steps (" not in line


def test_resume_applies_safe_overrides_to_the_saved_config(finished_run, tmp_path, seen):
    """The trainer gets the checkpoint's config plus the safe changes; keys the user did not
    give keep their saved value, even where today's defaults differ."""
    args = ["preset=smoke", f"run_dir={tmp_path / 'run'}", "resume=true"]  # no tiny sizes
    assert train.main([*args, "online.total_steps=40", "eval.episodes=2", "logger=none"]) == 2
    (cfg,) = seen
    assert (cfg.online.total_steps, cfg.eval.episodes, cfg.logger) == (40, 2, "none")
    assert cfg.planner.num_samples == 16 and cfg.resume and cfg.run_dir == str(tmp_path / "run")


def test_resume_reads_the_previous_checkpoint_when_the_last_is_corrupt(
    finished_run, tmp_path, seen, capsys
):
    """The config is read through the trainer's fallback, which is announced once."""
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])  # truncated
    capsys.readouterr()
    train.main([*finished_run, "resume=true"])
    notes = [line for line in capsys.readouterr().err.splitlines() if line.startswith("resume:")]
    assert len(notes) == 1 and "previous.pt" in notes[0]
    assert seen[0].planner.num_samples == 16 and (last.parent / "last.pt.corrupt").is_file()


def test_resume_extends_a_finished_run(finished_run, tmp_path):
    """A finished 20-step run resumed with online.total_steps=40 goes back online to step 40."""
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    assert torch.load(ckpt, weights_only=False)["state"]["env_steps"] == 20
    assert train.main([*finished_run, "resume=true", "online.total_steps=40", "eval.every=40"]) == 0
    state = torch.load(ckpt, weights_only=False)["state"]
    assert state["stage"] == "done" and state["env_steps"] == 40
