"""Scripted Lift demonstrations: the demonstrator lifts the cube, its hdf5 file reads as Robomimic
data for the lift task, and a bad argument fails in one line without writing anything."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from torchrl_modip.data import check_dataset_matches_env, dataset_fingerprint, load_robomimic_hdf5
from torchrl_modip.data.scripted_lift import ScriptedLiftPolicy, main
from torchrl_modip.envs import make_env, make_gym_env
from torchrl_modip.training import TrainConfig, load_task_dataset

pytestmark = pytest.mark.robosuite

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def test_demonstrator_lifts_the_cube_on_make_env():
    # Its demos take 25-45 steps (100 seeds); 60 steps also fails a slow, jammed grasp (the
    # fingers not turned to the cube's faces).
    env = make_env("lift", seed=0)
    for i in range(5):
        env.set_seed(100 + i)
        rollout = env.rollout(60, ScriptedLiftPolicy(seed=i), break_when_any_done=True)
        assert rollout["next", "success"].any(), f"episode {i} not lifted in 60 steps"
        assert rollout["action"].abs().max() <= 1.0
    env.close()


def test_two_demos_load_as_the_lift_task_dataset(tmp_path, capsys):
    path = tmp_path / "lift.hdf5"
    assert main([f"out={path}", "demos=2", "seed=0"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["demos"] == 2 and summary["success_rate"] == 1.0
    assert [p.name for p in tmp_path.iterdir()] == ["lift.hdf5"]  # no temporary file left

    td = load_robomimic_hdf5(path)
    assert summary["fingerprint"] == dataset_fingerprint(td)
    env = make_env("lift")
    check_dataset_matches_env(td, env)  # the task's observation and action sizes
    env.close()
    assert td["action"].abs().max() <= 1.0
    assert td["episode"].unique().tolist() == [0, 1]
    for demo in (0, 1):
        steps = td[td["episode"] == demo]
        terminated = steps["next", "terminated"].squeeze(-1)
        assert terminated[-1] and not terminated[:-1].any()  # ends at success, not before
        assert steps["next", "reward"].squeeze(-1).tolist() == terminated.float().tolist()
        assert torch.equal(steps["next", "observation"][:-1], steps["observation"][1:])
    first, _ = make_gym_env("lift").reset(seed=0)  # demo 0 starts from the seed-0 reset
    np.testing.assert_array_equal(td["observation"][0].numpy(), first)

    with h5py.File(path) as file:
        data = file["data"]
        assert json.loads(data.attrs["env_args"])["env_name"] == "Lift"
        assert data.attrs["total"] == len(td)
        assert sum(data[d].attrs["num_samples"] for d in data) == len(td)

    with initialize_config_dir(str(CONFIG_DIR), version_base=None):
        cfg = compose("config", overrides=["task=lift", f"task.dataset={path}"])
    task = TrainConfig.from_dict(OmegaConf.to_container(cfg, resolve=True)).task
    assert torch.equal(load_task_dataset(task)["action"], td["action"])


@pytest.mark.parametrize(
    "bad",
    [["demos=0"], ["demos=2", "noise=-1"], ["demos=2", "colour=red"], ["demos=2", "out=x.txt"]],
)
def test_bad_argument_is_one_error_line_and_writes_nothing(tmp_path, capsys, bad):
    argv = [f"out={tmp_path / 'sub' / 'lift.hdf5'}", *bad]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("scripted_lift: error:")
    assert list(tmp_path.iterdir()) == []
