"""The task's envs and offline dataset, as the trainer needs them (from the typed config).

No network, no data: :func:`ensure_task_dataset` implements ``TaskConfig``'s fallback. When the
task's *default* dataset is absent and cannot be downloaded, it says so in one line and records
a local Minari dataset with :func:`~torchrl_modip.training.recording.collect`
(``task.collect_policy`` - ``random`` by default, or a checkpoint of a trained agent - for
``task.collect_episodes`` episodes) as :func:`local_dataset_id`, reused by later runs. A dataset
the user named is never replaced: if it is missing, that is the error.
"""

from __future__ import annotations

import dataclasses
import socket

from tensordict import TensorDict
from torchrl.envs import EnvBase, StepCounter, Transform

from torchrl_modip.data import DatasetError, load_d4rl_hdf5, load_minari, load_robomimic_hdf5
from torchrl_modip.data.loaders import check_minari_env
from torchrl_modip.envs import make_env, task_info
from torchrl_modip.training.config import TaskConfig
from torchrl_modip.training.recording import collect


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
    when a Minari dataset was recorded on another env than the task's; :func:`ensure_task_dataset`
    decides whether to record a local one.
    """
    if task.dataset_kind == "d4rl_hdf5":
        return load_d4rl_hdf5(task.dataset)
    if task.dataset_kind == "robomimic_hdf5":
        return load_robomimic_hdf5(task.dataset)
    data = load_minari(task.dataset, root=task.dataset_root, download=task.download)
    check_minari_env(task.dataset, task_info(task.name).env_id, root=task.dataset_root)
    return data


def local_dataset_id(task: TaskConfig) -> str:
    """Minari id of the dataset recorded when the task's own is unavailable."""
    tag = "random" if task.collect_policy == "random" else "agent"
    return f"local/{task.name}/{tag}{task.collect_episodes}-v0"


def _hub_reachable(host: str = "huggingface.co") -> bool:
    """Whether Minari's remote (Hugging Face) resolves: skips a download that would only retry."""
    try:
        socket.getaddrinfo(host, 443)
    except OSError:
        return False
    return True


def ensure_task_dataset(
    task: TaskConfig, *, seed: int = 0, explicit: bool = False
) -> tuple[TaskConfig, TensorDict]:
    """``(task, dataset)``: the task's dataset, or a locally recorded one (see the module doc),
    with the ``TaskConfig`` that names the dataset actually loaded.

    ``explicit``: the dataset was named by the user, so a missing one is an error (recording a
    random-policy dataset in its place would train on data nobody asked for). ``seed`` seeds
    the recording.
    """
    try:
        return task, load_task_dataset(dataclasses.replace(task, download=False))
    except DatasetError as err:
        if not dataset_is_absent(err):
            raise
        missing = err
    if task.download and task.dataset_kind == "minari" and _hub_reachable():
        try:
            return task, load_task_dataset(task)
        except DatasetError as err:
            if not dataset_is_absent(err):
                raise
            missing = err
    if explicit or not task.make_if_missing:
        raise missing
    local = dataclasses.replace(
        task, dataset=local_dataset_id(task), dataset_kind="minari", download=False
    )
    try:
        data = load_task_dataset(local)
        print(f"{task.dataset} is not available; using local dataset {local.dataset}.")
        return local, data
    except DatasetError as err:
        if not dataset_is_absent(err):
            raise
    print(
        f"{task.dataset} is not available locally and cannot be downloaded: recording "
        f"{task.collect_episodes} episodes with policy={task.collect_policy} as "
        f"{local.dataset} (torchrl_modip.collect)."
    )
    collect(
        task.name,
        local.dataset,
        task.collect_episodes,
        policy=task.collect_policy,
        seed=seed,
        root=task.dataset_root,
    )
    return local, load_task_dataset(local)
