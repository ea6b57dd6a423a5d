"""Real-environment tests for torchrl_modip.envs (every task resets, steps and passes spec checks).

Envs are built once per module and shared (robosuite's model loading and numba code cost
seconds); each test resets before using one.
"""

import mujoco
import numpy as np
import pytest
import torch
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import (
    OBS_ELEMENT_GOALS,
    OBS_ELEMENT_INDICES,
)
from torchrl.envs.utils import check_env_specs

from torchrl_modip.envs import KITCHEN_OBS_SLICES, TASKS, make_env, obs_layout, task_info

# gymnasium's passive checker notes that FrankaKitchen returns the same desired_goal dict each step.
pytestmark = pytest.mark.filterwarnings("ignore:.*share an object:UserWarning")

KITCHEN = [t for t in TASKS if TASKS[t].suite == "kitchen"]
ROBOSUITE = [t for t in TASKS if TASKS[t].suite == "robosuite"]


@pytest.fixture(scope="module")
def envs():
    cache = {}

    def get(task):
        if task not in cache:
            cache[task] = make_env(task, seed=0)
        return cache[task]

    yield get
    for env in cache.values():
        env.close()


def _gym(env):
    """The innermost gymnasium env (KitchenEnv or RobosuiteGymEnv) behind a make_env env."""
    return env.base_env._env.unwrapped


@pytest.mark.parametrize("task", TASKS)
def test_specs_and_rollout(envs, task):
    env, info = envs(task), task_info(task)
    check_env_specs(env)
    obs_spec = env.observation_spec["observation"]
    assert obs_spec.shape == (sum(n for _, n in info.obs_layout),)
    assert obs_spec.dtype == torch.float32
    assert torch.all(env.action_spec.space.low == -1) and torch.all(env.action_spec.space.high == 1)
    assert env.base_env._env.spec.max_episode_steps == info.max_episode_steps

    td = env.rollout(3, break_when_any_done=False)
    assert td["observation"].shape == (3, *obs_spec.shape)
    assert td["observation"].dtype == td["next", "observation"].dtype == torch.float32
    assert td["next", "reward"].shape == (3, 1) and td["next", "reward"].dtype == torch.float32
    for key in ("terminated", "truncated", "done"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape == (3, 1)
    if info.sparse:
        assert td["next", "success"].dtype == torch.bool and td["next", "success"].shape == (3, 1)
    else:
        assert "success" not in td["next"].keys()


@pytest.mark.parametrize("task", TASKS)
def test_seeded_reset_is_reproducible(envs, task):
    env = envs(task)
    obs = []
    for seed in (7, 7, 8):
        env.set_seed(seed)
        obs.append(env.reset()["observation"])
    torch.testing.assert_close(obs[0], obs[1], rtol=0, atol=0)
    assert not torch.equal(obs[0], obs[2])


def test_make_env_seed_argument():
    a = make_env("hopper", seed=3).reset()["observation"]
    b = make_env("hopper", seed=3).reset()["observation"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_hopper_terminates_without_truncation(envs):
    torch.manual_seed(0)
    td = envs("hopper").rollout(1000)  # random actions: the hopper falls
    assert len(td) < 1000
    assert td["next", "terminated"][-1].item() and not td["next", "truncated"][-1].item()
    assert not td["next", "done"][:-1].any()


def test_halfcheetah_truncates_at_1000_steps(envs):
    td = envs("halfcheetah").rollout(1005)
    assert len(td) == 1000
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    assert not td["next", "done"][:-1].any()


@pytest.mark.parametrize("task", ["kitchen-complete", "kitchen-mixed"])
def test_kitchen_reward_counts_solved_subtasks(envs, task):
    """Put the sim into states with 0..n target subtasks solved: reward = count, success = all."""
    env, subtasks = envs(task), task_info(task).subtasks
    kitchen = _gym(env)
    td = env.reset()
    td["action"] = torch.zeros(env.action_spec.shape)
    for k in range(len(subtasks) + 1):
        for name in subtasks[:k]:
            kitchen.data.qpos[OBS_ELEMENT_INDICES[name]] = OBS_ELEMENT_GOALS[name]
        kitchen.data.qvel[:] = 0
        mujoco.mj_forward(kitchen.model, kitchen.data)
        out = env.step(td)["next"]
        assert out["reward"].item() == k
        assert out["success"].item() == (k == len(subtasks))
        assert not out["done"].item()  # like Minari's datasets: no termination on success


def test_kitchen_observation_layout(envs):
    """The 59-dim vector is robot qpos/qvel then object qpos/qvel (up to the obs noise)."""
    env = envs("kitchen-partial")
    obs = env.reset()["observation"].numpy()
    data = _gym(env).data
    for name, sim in [
        ("robot_qpos", data.qpos[:9]),
        ("robot_qvel", data.qvel[:9]),
        ("object_qpos", data.qpos[9:]),
        ("object_qvel", data.qvel[9:]),
    ]:
        np.testing.assert_allclose(obs[KITCHEN_OBS_SLICES[name]], sim, atol=0.05)
    assert obs[KITCHEN_OBS_SLICES["object_qpos"]][22 - 9] == pytest.approx(data.qpos[22], abs=1e-2)


@pytest.mark.robosuite
@pytest.mark.parametrize("task", ROBOSUITE)
def test_robosuite_obs_is_robomimic_low_dim(envs, task):
    env = envs(task)
    obs = env.reset()["observation"].numpy()
    raw = _gym(env).env._get_observations(force_update=True)
    names = [name for name, _ in obs_layout(task)]
    assert names == ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    expected = np.concatenate([raw["object-state" if n == "object" else n] for n in names])
    assert [raw["object-state" if n == "object" else n].size for n in names] == [
        size for _, size in obs_layout(task)
    ]
    np.testing.assert_allclose(obs, expected, rtol=1e-6, atol=1e-6)
    assert obs.shape == ({"lift": 19, "can": 23, "square": 23}[task],)


@pytest.mark.robosuite
def test_lift_success_is_rewarded_and_terminates(envs):
    env = envs("lift")
    td = env.reset()
    td["action"] = torch.zeros(env.action_spec.shape)
    first = env.step(td)["next"]
    assert first["reward"].item() == 0 and not first["success"].item()
    assert not first["done"].item()

    rs = _gym(env).env
    joint = rs.cube.joints[0]
    qpos = rs.sim.data.get_joint_qpos(joint).copy()
    qpos[2] += 0.3  # lift the cube well above robosuite's success height
    rs.sim.data.set_joint_qpos(joint, qpos)
    rs.sim.forward()
    out = env.step(td)["next"]
    assert out["reward"].item() == 1 and out["success"].item()
    assert out["terminated"].item() and not out["truncated"].item()


def test_task_table():
    assert task_info("kitchen-complete").subtasks == (
        "microwave",
        "kettle",
        "light switch",
        "slide cabinet",
    )
    assert task_info("kitchen-partial").subtasks == task_info("kitchen-complete").subtasks
    assert task_info("kitchen-mixed").subtasks == (
        "microwave",
        "kettle",
        "bottom burner",
        "light switch",
    )
    steps = {t: info.max_episode_steps for t, info in TASKS.items()}
    assert steps == {
        "halfcheetah": 1000,
        "hopper": 1000,
        "walker2d": 1000,
        "kitchen-complete": 280,
        "kitchen-partial": 450,
        "kitchen-mixed": 450,
        "lift": 400,
        "can": 400,
        "square": 400,
    }
    assert {t for t, info in TASKS.items() if info.sparse} == set(KITCHEN + ROBOSUITE)
    assert {info.dataset_kind for t, info in TASKS.items() if t in ROBOSUITE} == {"robomimic_hdf5"}
    assert task_info("halfcheetah").default_dataset == "mujoco/halfcheetah/medium-v0"
    assert task_info("kitchen-mixed").default_dataset == "D4RL/kitchen/mixed-v2"
    assert task_info("square").default_dataset == "datasets/robomimic/square/ph/low_dim_v15.hdf5"


@pytest.mark.parametrize("call", [make_env, task_info, obs_layout])
def test_unknown_task_lists_known_tasks(call):
    with pytest.raises(ValueError, match="Unknown task 'ant'") as err:
        call("ant")
    assert all(name in str(err.value) for name in TASKS)
