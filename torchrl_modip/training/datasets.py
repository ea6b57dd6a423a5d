"""The task's envs and offline dataset, as the trainer needs them (from the typed config)."""

from __future__ import annotations

from tensordict import TensorDict
from torchrl.envs import EnvBase, StepCounter, Transform

from torchrl_modip.data import DatasetError, load_d4rl_hdf5, load_minari, load_robomimic_hdf5
from torchrl_modip.data.loaders import check_minari_env
from torchrl_modip.envs import make_env, task_info
from torchrl_modip.training.config import TaskConfig


def make_task_env(
    task: TaskConfig,
    *,
    seed: int | None = None,
    device: str = "cpu",
    primer: Transform | None = None,
) -> EnvBase:
    """``make_env(task.name)``, truncated at ``task.max_episode_steps`` when that is shorter
    than the task's own limit, with the planner's warm-start ``primer`` appended."""
    env = make_env(task.name, seed=seed, device=device)
    if task.max_episode_steps < task_info(task.name).max_episode_steps:
        env.append_transform(StepCounter(max_steps=task.max_episode_steps))
    if primer is not None:
        env.append_transform(primer.clone().to(env.device))  # the planner may sit on a GPU
    return env


def dataset_is_absent(err: DatasetError) -> bool:
    """True when a loader failed because the data is not here (not because it is broken)."""
    return err.problem.startswith(("not found", "file not found", "download failed"))


def load_task_dataset(task: TaskConfig) -> TensorDict:
    """The task's offline TED dataset, read with the loader ``task.dataset_kind`` names.

    Raises ``DatasetError`` (see :func:`dataset_is_absent`) when it is missing or invalid, or
    when a Minari dataset was recorded on another env than the task's; the entry point decides
    whether to record a local one with ``torchrl_modip.collect``.
    """
    if task.dataset_kind == "d4rl_hdf5":
        return load_d4rl_hdf5(task.dataset)
    if task.dataset_kind == "robomimic_hdf5":
        return load_robomimic_hdf5(task.dataset)
    data = load_minari(task.dataset, root=task.dataset_root, download=task.download)
    check_minari_env(task.dataset, task_info(task.name).env_id, root=task.dataset_root)
    return data
