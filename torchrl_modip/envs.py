"""TorchRL environments for the MODIP benchmark tasks.

``make_env(task)`` returns a TorchRL env with one flat float32 ``"observation"`` vector, actions
in [-1, 1] and TED done keys (``terminated`` and ``truncated`` kept apart). Sparse tasks also
write ``"success"`` (bool ``[1]``, so ``("next", "success")`` after a step). Every task is first a
gymnasium env (``make_gym_env``: what Minari's ``DataCollector`` records), then wrapped by
TorchRL's ``GymWrapper``, so offline datasets and online rollouts see the same vectors.

Task families and why they are set up this way:

- ``halfcheetah``, ``hopper``, ``walker2d``: gymnasium MuJoCo ``*-v5`` (the version Minari's
  ``mujoco/*`` datasets were recorded with), 1000-step episodes; Hopper/Walker2d terminate when
  unhealthy.
- ``kitchen-*``: gymnasium-robotics ``FrankaKitchen-v1`` with exactly the arguments Minari's
  ``D4RL/kitchen/*-v2`` datasets were recorded with (minari-dataset-generation-scripts,
  ``scripts/D4RL/kitchen/create_franka_dataset.py``): ``remove_task_when_completed=False``,
  ``terminate_on_tasks_completed=False``, 280 steps for ``complete`` and 450 for ``partial`` and
  ``mixed``. The reward is then the number of target subtasks solved in the current state, and
  ``success`` is "all of them". The observation is the dict's 59-dim ``"observation"`` entry, the
  array Minari stores under ``observations["observation"]`` (see ``KITCHEN_OBS_SLICES``); the
  goal entries are constant per task and dropped.
- ``lift``, ``can``, ``square``: robosuite ``Lift``, ``PickPlaceCan``, ``NutAssemblySquare``
  (Panda, ``BASIC`` composite controller = OSC_POSE arm + gripper, 20 Hz, no renderer or
  cameras, sparse reward) seen through ``RobosuiteGymEnv``, which concatenates Robomimic's
  low_dim keys (``obs_layout``). Episodes last Robomimic's evaluation horizon (400 steps for
  the ``ph`` datasets) and terminate on success, as Robomimic rollouts do
  (``terminate_on_success``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import (
    DoubleToFloat,
    EnvBase,
    GymWrapper,
    TransformedEnv,
)
from torchrl.envs.gym_like import BaseInfoDictReader
from torchrl.envs.libs import utils as _torchrl_gym_utils

# torchrl.envs.libs.utils keeps the ImportError of its `import gym` (not installed: gymnasium is
# used) in IMPORT_ERROR, and that error's traceback keeps alive, until the interpreter exits,
# every frame of the code that first imported the module (GymEnv does, building its first env),
# locals included. A collector made in such a function then outlives it, and at exit TorchRL's
# SharedMemWeightSyncScheme.__del__ puts "stop" on an mp.Queue, whose feeder thread cannot start
# during finalization: the process never exits. Imported here, with the traceback dropped, no
# caller's frame is kept.
if _torchrl_gym_utils.IMPORT_ERROR is not None:
    _torchrl_gym_utils.IMPORT_ERROR.with_traceback(None)

__all__ = [
    "DatasetKind",
    "KITCHEN_OBS_SLICES",
    "TASKS",
    "RobosuiteGymEnv",
    "SuccessReader",
    "TaskInfo",
    "make_env",
    "make_gym_env",
    "obs_layout",
    "task_info",
]


# How a dataset is read: the loaders of torchrl_modip.data (load_minari, load_d4rl_hdf5,
# load_robomimic_hdf5); a Minari id or an hdf5 path.
DatasetKind = Literal["minari", "d4rl_hdf5", "robomimic_hdf5"]


@dataclass(frozen=True)
class TaskInfo:
    """Static facts about a task: what the env is and which offline data goes with it.

    ``obs_layout`` names the pieces of the observation vector in order, as keys of the source
    data: Minari's observation entry for MuJoCo/kitchen, Robomimic's ``obs/<key>`` groups for
    robosuite. ``subtasks`` is the kitchen target-task list (empty elsewhere).
    ``fails_by_termination``: the env ends an episode on a failure state (Hopper and Walker2d
    fall), so the world model learns a termination head (``model.termination``); robosuite's
    episodes end on success instead, where an imagined continuation keeps earning the success
    reward and ranks the same.
    """

    name: str
    suite: str  # "mujoco" | "kitchen" | "robosuite"
    env_id: str  # gymnasium id that make_gym_env builds
    sparse: bool
    max_episode_steps: int
    dataset_kind: DatasetKind  # of default_dataset
    default_dataset: str
    obs_layout: tuple[tuple[str, int], ...]
    subtasks: tuple[str, ...] = ()
    fails_by_termination: bool = False

    @property
    def reward_max(self) -> float:
        """Largest per-step reward of a sparse task: the number of kitchen subtasks (the reward
        counts the solved ones), 1 for a success flag. The world model's sparse reward head
        predicts on this scale."""
        return float(len(self.subtasks) or 1)


# Pieces of FrankaKitchen-v1's 59-dim observation (gymnasium-robotics KitchenEnv._get_obs):
# robot joint positions and velocities (7 arm + 2 fingers), then the kitchen objects' qpos
# (knobs/burners, light, cabinets, microwave, kettle free joint) and qvel.
KITCHEN_OBS_SLICES = {
    "robot_qpos": slice(0, 9),
    "robot_qvel": slice(9, 18),
    "object_qpos": slice(18, 39),
    "object_qvel": slice(39, 59),
}

# D4RL's target subtasks; Minari's D4RL/kitchen datasets use the same lists.
_KITCHEN_SLIDER = ("microwave", "kettle", "light switch", "slide cabinet")
_KITCHEN_BURNER = ("microwave", "kettle", "bottom burner", "light switch")

# Robomimic's low_dim "object" entry is robosuite's "object-state"; sizes per task.
_ROBOSUITE_ENVS = {
    "lift": ("Lift", 10),
    "can": ("PickPlaceCan", 14),
    "square": ("NutAssemblySquare", 14),
}
_ROBOMIMIC_HORIZON = 400  # robomimic DATASET_REGISTRY horizon for the lift/can/square ph data


def _mujoco(name: str, env_id: str, obs_dim: int, falls: bool = False) -> TaskInfo:
    return TaskInfo(
        name=name,
        suite="mujoco",
        env_id=env_id,
        sparse=False,
        max_episode_steps=1000,
        dataset_kind="minari",
        default_dataset=f"mujoco/{name}/medium-v0",
        obs_layout=(("observation", obs_dim),),
        fails_by_termination=falls,
    )


def _kitchen(variant: str, subtasks: tuple[str, ...], steps: int) -> TaskInfo:
    return TaskInfo(
        name=f"kitchen-{variant}",
        suite="kitchen",
        env_id="FrankaKitchen-v1",
        sparse=True,
        max_episode_steps=steps,
        dataset_kind="minari",
        default_dataset=f"D4RL/kitchen/{variant}-v2",
        obs_layout=(("observation", 59),),
        subtasks=subtasks,
    )


def _robosuite(name: str) -> TaskInfo:
    env_name, object_dim = _ROBOSUITE_ENVS[name]
    return TaskInfo(
        name=name,
        suite="robosuite",
        env_id=f"torchrl_modip/{env_name}-v0",
        sparse=True,
        max_episode_steps=_ROBOMIMIC_HORIZON,
        dataset_kind="robomimic_hdf5",
        # relative to the working directory: where to put the file robomimic downloads
        default_dataset=f"datasets/robomimic/{name}/ph/low_dim_v15.hdf5",
        obs_layout=(
            ("object", object_dim),
            ("robot0_eef_pos", 3),
            ("robot0_eef_quat", 4),
            ("robot0_gripper_qpos", 2),
        ),
    )


TASKS: dict[str, TaskInfo] = {
    t.name: t
    for t in (
        _mujoco("halfcheetah", "HalfCheetah-v5", 17),
        _mujoco("hopper", "Hopper-v5", 11, falls=True),
        _mujoco("walker2d", "Walker2d-v5", 17, falls=True),
        _kitchen("complete", _KITCHEN_SLIDER, 280),
        _kitchen("partial", _KITCHEN_SLIDER, 450),
        _kitchen("mixed", _KITCHEN_BURNER, 450),
        _robosuite("lift"),
        _robosuite("can"),
        _robosuite("square"),
    )
}


def task_info(name: str) -> TaskInfo:
    """The ``TaskInfo`` of ``name``; unknown names raise ``ValueError`` listing the known ones."""
    if name not in TASKS:
        raise ValueError(f"Unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[name]


def obs_layout(task: str) -> list[tuple[str, int]]:
    """(source key, size) pieces that concatenate, in order, to the task's observation."""
    return list(task_info(task).obs_layout)


class RobosuiteGymEnv(gym.Env):
    """A robosuite task as a gymnasium env with Robomimic's flat low_dim observation.

    robosuite has no TorchRL wrapper, and its own gym wrapper reports the horizon as a
    termination; here the horizon is gymnasium's ``TimeLimit`` (truncation) and the episode
    terminates on success. The reward is the sparse success indicator (robosuite's
    ``reward_shaping=False`` reward at ``reward_scale=1``); ``info["success"]`` repeats it.
    robosuite samples object placements from numpy's global RNG, so each reset reseeds it from
    this env's ``np_random``: resets are reproducible after ``reset(seed=...)``.
    """

    metadata = {"render_modes": []}

    def __init__(self, task: str):
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        info = task_info(task)
        self._layout = info.obs_layout
        self.env = robosuite.make(
            _ROBOSUITE_ENVS[task][0],
            robots="Panda",
            controller_configs=load_composite_controller_config(controller="BASIC"),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            reward_scale=1.0,
            control_freq=20,
            horizon=info.max_episode_steps,
            ignore_done=True,
        )
        low, high = self.env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32))
        dim = sum(size for _, size in self._layout)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)

    def _flat(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        pieces = [obs["object-state" if k == "object" else k] for k, _ in self._layout]
        return np.concatenate(pieces).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        np.random.seed(int(self.np_random.integers(2**31)))
        self.env.reset()
        # robosuite's reset observation leaves object-to-gripper entries at zero until sensors
        # refresh; Robomimic re-reads them (reset_to) before acting and in its datasets.
        return self._flat(self.env._get_observations(force_update=True)), {"success": False}

    def step(self, action):
        obs, _, _, _ = self.env.step(np.asarray(action, dtype=np.float64))
        success = bool(self.env._check_success())
        return self._flat(obs), float(success), success, False, {"success": success}

    def close(self):
        self.env.close()


def _register_robosuite() -> None:
    """Register the robosuite tasks with gymnasium, so ``gym.make`` gives them a ``TimeLimit``
    and an ``env.spec`` (which Minari's ``DataCollector`` records and ``recover_environment``
    rebuilds)."""
    for info in TASKS.values():
        if info.suite == "robosuite" and info.env_id not in gym.registry:
            gym.register(
                id=info.env_id,
                entry_point="torchrl_modip.envs:RobosuiteGymEnv",
                kwargs={"task": info.name},
                max_episode_steps=info.max_episode_steps,
            )


_register_robosuite()


def make_gym_env(task: str) -> gym.Env:
    """The gymnasium env behind ``make_env(task)`` (with its ``TimeLimit`` and ``spec``)."""
    info = task_info(task)
    kwargs: dict[str, Any] = {}
    if info.suite == "kitchen":
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        kwargs = dict(
            tasks_to_complete=list(info.subtasks),
            remove_task_when_completed=False,
            terminate_on_tasks_completed=False,
        )
    return gym.make(info.env_id, max_episode_steps=info.max_episode_steps, **kwargs)


class SuccessReader(BaseInfoDictReader):
    """Writes ``"success"`` (bool ``[1]``) from a gym info dict, with its spec.

    ``is_success`` maps the info dict to a bool; it is called on reset infos too, so the key is
    present at every step.
    """

    def __init__(self, is_success: Callable[[dict], bool]):
        self.is_success = is_success

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("success", torch.tensor([bool(self.is_success(info_dict))]))

    @property
    def info_spec(self) -> Composite:
        return Composite(success=Categorical(2, shape=(1,), dtype=torch.bool))


def _success_fn(info: TaskInfo) -> Callable[[dict], bool]:
    if info.suite == "kitchen":
        # With remove_task_when_completed=False, step_task_completions lists every target
        # subtask solved in the current state (empty in reset infos).
        n = len(info.subtasks)
        return lambda d: len(d["step_task_completions"]) == n
    return lambda d: d["success"]


def make_env(task: str, *, seed: int | None = None, device: str | torch.device = "cpu") -> EnvBase:
    """TorchRL env for ``task`` (see ``TASKS``): flat float32 ``"observation"``, actions in
    [-1, 1], TED done keys, plus ``"success"`` on sparse tasks. ``seed`` seeds resets.
    """
    info = task_info(task)
    gym_env = make_gym_env(task)
    if info.suite == "kitchen":  # the goal entries are constant per task: keep the vector only
        gym_env = gym.wrappers.FilterObservation(gym_env, ["observation"])
    base = GymWrapper(gym_env, device=device)
    if info.sparse:
        base.set_info_dict_reader(SuccessReader(_success_fn(info)))
    env = TransformedEnv(base, DoubleToFloat())
    if seed is not None:
        env.set_seed(seed)
    return env
