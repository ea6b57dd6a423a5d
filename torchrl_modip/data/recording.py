"""Recording Minari datasets: episodes of a policy on a task's gymnasium env, or stored
transitions, written all or nothing.

Episodes are recorded by Minari's ``DataCollector`` around the task's gymnasium env
(``envs.make_gym_env``, the env behind ``make_env``) and saved with ``create_dataset`` into the
Minari root (``root=``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``): an ordinary
Minari dataset in Minari's own layout, read by :func:`~torchrl_modip.data.load_minari` or by
Minari itself. Episode ``i`` is reset with seed ``seed + i``. The policy is any
``act(observation) -> action`` on the raw gymnasium observation (:data:`Policy`); which policies
a name such as ``random`` or ``sac:<file>`` stands for is the caller's
(``torchrl_modip.training.recording``).

All or nothing: a recording goes into a hidden staging root inside the Minari root
(``.collect-<pid>-*``, invisible to Minari) and the finished dataset is moved under its id at the
end, swapped atomically with the old one under ``overwrite``. Stopped (SIGINT/SIGTERM:
:class:`~torchrl_modip.runtime.RunStopped`, one line), failed or out of room, nothing appears
under the id and an old dataset is left as it was. Room is checked before every episode against
what the episode will write (the HDF5 library crashes the process on a write to a full disk).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import resource
import shutil
import signal
import sys
import tempfile
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import torch
from minari.data_collector import EpisodeBuffer
from minari.namespace import create_namespace, list_local_namespaces
from tensordict import TensorDictBase
from tqdm import tqdm

from torchrl_modip.data.errors import DatasetError
from torchrl_modip.data.loaders import (
    dataset_fingerprint,
    load_minari,
    minari_root,
    parse_minari_id,
)
from torchrl_modip.envs import make_gym_env
from torchrl_modip.runtime import RunStopped, StopSignals

# Where the datasets' metadata says they come from: the command that records them.
CODE_PERMALINK = "torchrl_modip/collect.py"
Policy = Callable[[object], np.ndarray]  # raw gymnasium observation -> action
# env -> (act, start_episode): built once the env exists, start_episode() before every reset
PolicyFactory = Callable[[gym.Env], tuple[Policy, Callable[[], None]]]


def random_policy(space: gym.spaces.Box, seed: int) -> tuple[Policy, Callable[[], None]]:
    """Actions uniform in [-1, 1] from a numpy generator seeded with ``seed``."""
    rng, shape = np.random.default_rng(seed), space.shape
    return (lambda obs: rng.uniform(-1.0, 1.0, shape).astype(np.float32)), (lambda: None)


def with_action_noise(act: Policy, std: float, seed: int) -> Policy:
    """``act`` plus N(0, std^2) noise per action dimension, clipped to [-1, 1]."""
    if std == 0:
        return act
    rng = np.random.default_rng([seed, 1])  # not the random policy's stream

    def noisy(obs) -> np.ndarray:
        action = act(obs)
        return np.clip(action + rng.normal(0.0, std, action.shape), -1.0, 1.0).astype(np.float32)

    return noisy


def _check_action_space(space: gym.Space, task: str) -> None:
    if not (
        isinstance(space, gym.spaces.Box) and np.all(space.low == -1) and np.all(space.high == 1)
    ):
        raise ValueError(f"task {task}: the gymnasium action space {space} is not [-1, 1]")


def _check_dataset_id(dataset_id: str) -> None:
    if parse_minari_id(dataset_id)[0] is None:
        raise DatasetError(
            repr(dataset_id),
            "has no namespace",
            fix="Use namespace/name-vN, e.g. local/hopper/random-v0.",
        )


def _check_free(dataset_id: str, overwrite: bool) -> Path:
    """The dataset's directory in the current Minari root; an existing one is a DatasetError
    unless ``overwrite`` (it is replaced only once the new recording is complete)."""
    path = minari.storage.get_dataset_path(dataset_id)
    if path.exists() and not overwrite:
        raise DatasetError(
            f"Minari dataset '{dataset_id}' ({path})",
            "already exists",
            fix="Pick another name or version, or pass overwrite=true to replace it.",
        )
    return path


_STAGING = ".collect-"  # hidden: Minari lists no hidden directory as a dataset or namespace
_RENAME_EXCHANGE = 2  # renameat2 flag (linux/fs.h)
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two directories (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    C library or filesystem has no such call."""
    try:
        renameat2 = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).renameat2
    except (OSError, AttributeError, TypeError):
        return False
    path, flags = ctypes.c_char_p, ctypes.c_uint
    renameat2.argtypes = [ctypes.c_int, path, ctypes.c_int, path, flags]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _swap_in(new: Path, final: Path) -> None:
    """Put the recorded dataset directory ``new`` at ``final``; an old dataset there ends up
    at ``new`` (deleted with the staging root)."""
    final.parent.mkdir(parents=True, exist_ok=True)
    if not final.exists():
        os.rename(new, final)
    elif not _exchange(new, final):  # two renames: the old one is moved aside for an instant
        aside = new.with_name(new.name + ".old")
        os.rename(final, aside)
        os.rename(new, final)
        os.rename(aside, new)


def _remove_stale_staging(root: Path) -> None:
    """Staging roots of collects that were killed (SIGKILL, a crash): their pid is gone."""
    for path in root.glob(f"{_STAGING}*"):
        pid = path.name.removeprefix(_STAGING).partition("-")[0]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's
        return True
    return True


def _check_stop(stop: StopSignals, dataset_id: str) -> None:
    """After SIGTERM/SIGINT: stop (:class:`RunStopped`, 128 + signal; :func:`_staged` prints
    its line, also when ``collect`` runs inside another command such as the trainer's)."""
    if stop.signum is not None:
        name = signal.Signals(stop.signum).name
        raise RunStopped(
            f"collect: stopped by {name} while recording {dataset_id}; nothing was written "
            "under that id (an old dataset there is unchanged)",
            128 + stop.signum,
        )


@contextmanager
def _staged(dataset_id: str, overwrite: bool) -> Iterator[StopSignals]:
    """Record ``dataset_id`` into a staging root (Minari's root for the block), then move it
    under its id in the current root; the staging root is always removed.

    SIGTERM/SIGINT during the block set the yielded :class:`StopSignals` (a second signal acts
    at once); the recording checks it (:func:`_check_stop`) and, stopped or not, the block's
    end does, so a recording cut short never reaches its id."""
    final = _check_free(dataset_id, overwrite)
    root = minari.storage.get_dataset_path()
    _remove_stale_staging(root)
    staging = Path(tempfile.mkdtemp(prefix=f"{_STAGING}{os.getpid()}-", dir=root))
    try:
        with StopSignals() as stop, minari_root(staging):
            yield stop
            _check_stop(stop, dataset_id)
        namespace = parse_minari_id(dataset_id)[0]
        if namespace not in list_local_namespaces():
            create_namespace(namespace)
        _swap_in(staging / dataset_id, final)
    except RunStopped as stopped:
        print(stopped, file=sys.stderr)  # after the progress bar's last line
        raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _step_bytes(env: gym.Env) -> int:
    """Bytes Minari stores per step: observation, action, reward and two flags."""
    obs = gym.spaces.flatten_space(env.observation_space)
    act = gym.spaces.flatten_space(env.action_space)
    return obs.shape[0] * obs.dtype.itemsize + act.shape[0] * act.dtype.itemsize + 8 + 2


def _check_room(directory: Path, needed: int, dataset_id: str) -> None:
    """Refuse to write ``needed`` more bytes into ``directory`` when its filesystem (or the
    process's file-size limit) has less room. Why before the write: h5py ends the process with
    a segmentation fault when a write fails, so no error could be reported after it."""
    room = shutil.disk_usage(directory).free
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY:
        largest = max((p.stat().st_size for p in directory.rglob("*") if p.is_file()), default=0)
        room = min(room, limit - largest)
    if room < needed:
        raise DatasetError(
            f"Minari root {directory.parent}",
            f"has room for {max(room, 0)} more bytes; recording {dataset_id} needs about "
            f"{needed} more",
            fix="Free space (or raise the file-size limit) or pass another root=; nothing was "
            "written under that id.",
        )


def record_episodes(
    task: str,
    dataset_id: str,
    episodes: int,
    make_policy: PolicyFactory,
    *,
    label: str,
    action_noise: float = 0.0,
    seed: int = 0,
    root: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Record ``episodes`` episodes of ``task`` acted by ``make_policy(env)`` (plus
    :func:`with_action_noise`) into the Minari dataset ``dataset_id``; ``label`` names the
    policy in the dataset's metadata.

    Returns the dataset's directory. Raises DatasetError for a malformed id or (without
    ``overwrite``) one that already exists, ValueError for an unknown task, ``episodes < 1`` or
    ``action_noise < 0``.
    """
    _check_dataset_id(dataset_id)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    with minari_root(root):
        path = _check_free(dataset_id, overwrite)
        env = make_gym_env(task)
        _check_action_space(env.action_space, task)
        act, start_episode = make_policy(env)
        act = with_action_noise(act, action_noise, seed)
        # An episode is written when it ends: room for twice its steps, plus HDF5 overhead.
        episode_bytes = 2 * _step_bytes(env) * (env.spec.max_episode_steps or 1000) + (1 << 16)
        with _staged(dataset_id, overwrite) as stop:
            collector = minari.DataCollector(env)  # its temporary files: in the staging root
            staging = Path(collector.datasets_path)
            bar = tqdm(range(episodes), desc=f"collect {task}", unit="episode")
            try:
                for i in bar:
                    _check_room(staging, episode_bytes, dataset_id)
                    obs, _ = collector.reset(seed=seed + i)
                    start_episode()
                    done = False
                    while not done:
                        obs, _, terminated, truncated, _ = collector.step(act(obs))
                        done = terminated or truncated
                        _check_stop(stop, dataset_id)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # Minari nags about optional metadata
                    collector.create_dataset(
                        dataset_id=dataset_id,
                        algorithm_name=f"torchrl_modip.collect policy={label} "
                        f"action_noise={action_noise}",
                        author="torchrl_modip",
                        code_permalink=CODE_PERMALINK,
                        description=f"{episodes} episodes of {task}, policy {label}, "
                        f"action noise std {action_noise}, seed {seed}",
                    )
            finally:
                bar.close()
                collector.close()
    print(_summary(task, dataset_id, path, root))
    return path


def replay_episodes(transitions: TensorDictBase, obs_dtype: np.dtype) -> list[EpisodeBuffer]:
    """TED transitions in collection order (one env) -> Minari episode buffers.

    Episodes end where ``("next", "done")`` is set, and the last one where the transitions end.
    An episode that ends without termination is marked truncated at its last step: a time limit,
    an episode cut by a resumed run, or the cut at a snapshot's ``replay_count``.
    """
    done = transitions["next", "done"].reshape(-1)
    ends = (done.nonzero().flatten() + 1).tolist()
    if not ends or ends[-1] != len(transitions):
        ends.append(len(transitions))
    episodes, start = [], 0
    for i, end in enumerate(ends):
        ep = transitions[start:end]
        terminations = ep["next", "terminated"].reshape(-1).numpy().copy()
        truncations = ep["next", "truncated"].reshape(-1).numpy().copy()
        truncations[-1] = not terminations[-1]
        last_obs = ep["next", "observation"][-1:]
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=torch.cat([ep["observation"], last_obs]).numpy().astype(obs_dtype),
                actions=ep["action"].numpy().copy(),
                rewards=ep["next", "reward"].reshape(-1).numpy().astype(np.float64),
                terminations=terminations,
                truncations=truncations,
            )
        )
        start = end
    return episodes


def record_transitions(
    task: str,
    dataset_id: str,
    load: Callable[[], TensorDictBase],
    *,
    source: str,
    algorithm_name: str,
    description: str,
    root: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Record the TED transitions ``load()`` returns (one env, in collection order, from
    ``source``) as the Minari dataset ``dataset_id`` of ``task``; nothing is re-run. The
    metadata's description is ``description`` followed by the episode and step counts."""
    _check_dataset_id(dataset_id)
    transitions = load()
    env = make_gym_env(task)
    if transitions["observation"].shape[-1:] != env.observation_space.shape:
        raise ValueError(
            f"{source} holds {transitions['observation'].shape[-1]}-dim observations, "
            f"task {task} has {env.observation_space.shape}"
        )
    episodes = replay_episodes(transitions, env.observation_space.dtype)
    with minari_root(root):
        path = _check_free(dataset_id, overwrite)
        with _staged(dataset_id, overwrite):
            staging = minari.storage.get_dataset_path()
            _check_room(staging, 2 * _step_bytes(env) * len(transitions) + (1 << 16), dataset_id)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Minari nags about optional metadata
                minari.create_dataset_from_buffers(
                    dataset_id=dataset_id,
                    buffer=episodes,
                    env=env,
                    algorithm_name=algorithm_name,
                    author="torchrl_modip",
                    code_permalink=CODE_PERMALINK,
                    description=f"{description}: "
                    f"{len(episodes)} episodes, {len(transitions)} steps of {task}",
                )
    env.close()
    print(_summary(task, dataset_id, path, root))
    return path


def _summary(task: str, dataset_id: str, path: Path, root: str | Path | None) -> str:
    """What was written, read back as a run will read it: size, episode returns and the
    fingerprint that results made on these data carry (``dataset_fingerprint``)."""
    td = load_minari(dataset_id, root=root)
    ids, episode = td["episode"].flatten().unique(return_inverse=True)
    returns = torch.zeros(len(ids)).index_add_(0, episode, td["next", "reward"].flatten())
    return (
        f"wrote {len(returns)} episodes ({len(td)} steps) of {task} to {path} (id {dataset_id}): "
        f"return {returns.mean():.1f} mean ({returns.min():.1f}, {returns.max():.1f}), "
        f"fingerprint {dataset_fingerprint(td)}"
    )
