"""Record a local Minari dataset from one of the project's tasks.

    python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> episodes=<n> \\
        [policy=random|<checkpoint>|sac:<checkpoint>] [action_noise=0] [seed=0] \\
        [root=<minari root>] [overwrite=false] [device=cpu]
    python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> \\
        replay=<run_dir>/last.pt [upto=<run_dir>/return_<t>.pt] [root=...] [overwrite=false]

Why: without network there is no D4RL download, so the project makes its own data. Episodes are
recorded by Minari's ``DataCollector`` around the task's gymnasium env (``envs.make_gym_env``,
the env behind ``make_env``) and saved with ``create_dataset`` into the Minari root (``root=``,
else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``). The result is an ordinary Minari
dataset in the same layout as Minari's own (kitchen keeps its Dict observations, like
``D4RL/kitchen``), read by ``torchrl_modip.data.load_minari`` or by Minari itself. Episode ``i``
is reset with seed ``seed + i``, so every episode is reproducible on its own.

Behaviour policies (``policy=``):

- ``random`` (default): actions uniform in [-1, 1] from a numpy generator seeded with ``seed``.
- ``<checkpoint path>``: a trained agent, ``torchrl_modip.training.load_policy(path, device)``
  (MODIP's planner), called under ``torch.no_grad()`` on a TensorDict holding the flat
  ``"observation"`` that ``make_env`` would give; keys it writes besides ``"action"`` (the
  planner's warm-start plan) are carried to the next step of the episode.
- ``sac:<checkpoint path>``: a SAC behaviour policy of ``python -m torchrl_modip.behaviour``
  (``last.pt`` or a ``return_<t>.pt`` snapshot), acting deterministically (``tanh(loc)``, the
  policy its evaluation scored), through the same path as a MODIP checkpoint.

``replay=<run_dir>/last.pt [upto=<run_dir>/return_<t>.pt]`` records no episodes: it stores the
replay buffer of a ``behaviour`` run, up to the transitions collected until snapshot ``upto``
(D4RL's ``medium-replay``), as a Minari dataset (``collect_replay``).

Recording is all or nothing: episodes are recorded into a hidden staging root inside the Minari
root (``.collect-<pid>-*``, invisible to Minari) and the finished dataset is moved under its id
at the end, swapped atomically with the old one under ``overwrite=true``. Interrupted
(SIGINT/SIGTERM: one line, exit 130/143), failed or out of room, nothing appears under the id
and an old dataset is left as it was. Room is checked before every episode against what the
episode will write (the HDF5 library crashes the process on a write to a full disk).

``action_noise=<std>`` adds Gaussian noise of that standard deviation to every action, clipped to
[-1, 1] (numpy generator seeded with ``[seed, 1]``): D4RL-style data from a deterministic policy
with some spread of actions and states.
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
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import torch
from minari.data_collector import EpisodeBuffer
from minari.namespace import create_namespace, list_local_namespaces
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

from torchrl_modip.cli import boolean, parse_key_values
from torchrl_modip.data.errors import DatasetError
from torchrl_modip.data.loaders import (
    dataset_fingerprint,
    flat_observation,
    load_minari,
    minari_root,
    parse_minari_id,
)
from torchrl_modip.envs import make_gym_env
from torchrl_modip.runtime import RunStopped, StopSignals, keep_freed_memory

USAGE = (
    "usage: python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> "
    "episodes=<n> [policy=random|<checkpoint>|sac:<checkpoint>] [action_noise=0] [seed=0] "
    "[root=<minari root>] [overwrite=false] [device=cpu]\n"
    "       python -m torchrl_modip.collect task=<task> dataset_id=<namespace/name-vN> "
    "replay=<run_dir>/last.pt [upto=<run_dir>/return_<t>.pt] [root=...] [overwrite=false]"
)

Policy = Callable[[object], np.ndarray]  # raw gymnasium observation -> action


def _load_sac_policy(path: str, env: gym.Env, device: str) -> Callable:
    from torchrl_modip.behaviour import load_sac_policy  # entry point: imports point downward

    space = env.observation_space  # the Box behind flat_observation
    space = space["observation"] if isinstance(space, gym.spaces.Dict) else space
    actor = load_sac_policy(path, space.shape[-1]).to(device)

    def deterministic(td):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(td)

    return deterministic


def _check_policy_task(checkpoint: dict, path: str, task: str) -> None:
    """Refuse a MODIP checkpoint trained on another task, by name: shapes alone fail late (a
    matmul error) or not at all (HalfCheetah and Walker2d are both 17/6)."""
    trained_on = checkpoint.get("config", {}).get("task", {}).get("name")
    if trained_on not in (None, task):  # None: not ours, load_policy says so
        raise ValueError(f"policy={path} is a checkpoint of task {trained_on}, not of task {task}")


def make_behaviour_policy(
    policy: str, env: gym.Env, *, task: str, seed: int = 0, device: str = "cpu"
) -> tuple[Policy, Callable[[], None]]:
    """``"random"``, a checkpoint path or ``"sac:<path>"`` -> (act(observation) -> action,
    start_episode()); a MODIP checkpoint must have been trained on ``task``."""
    if policy == "random":
        rng, shape = np.random.default_rng(seed), env.action_space.shape
        return (lambda obs: rng.uniform(-1.0, 1.0, shape).astype(np.float32)), (lambda: None)
    path = policy.removeprefix("sac:")
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"policy={policy!r} is neither 'random' nor a checkpoint file (or sac:<file>)"
        )
    if path != policy:
        actor = _load_sac_policy(path, env, device)
    else:
        try:  # entry point: imports point downward
            from torchrl_modip.training import load_checkpoint, load_policy
        except ImportError as err:
            raise ImportError(
                f"policy=<checkpoint> needs torchrl_modip.training.load_policy ({err}); "
                "use policy=random"
            ) from err
        _check_policy_task(load_checkpoint(policy), policy, task)
        actor = load_policy(policy, device)
    state = TensorDict(device=device)  # what the actor carries between steps of an episode

    def act(obs) -> np.ndarray:
        nonlocal state
        flat = flat_observation(obs, env.observation_space)
        state["observation"] = torch.as_tensor(flat, dtype=torch.float32, device=device)
        with torch.no_grad():
            state = actor(state)
        # A copy: DataCollector keeps references, and an actor may reuse its output buffer.
        return np.array(state.pop("action").cpu(), dtype=np.float32)

    def start_episode() -> None:
        nonlocal state
        state = TensorDict(device=device)

    return act, start_episode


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


def collect(
    task: str,
    dataset_id: str,
    episodes: int,
    *,
    policy: str = "random",
    action_noise: float = 0.0,
    seed: int = 0,
    root: str | Path | None = None,
    overwrite: bool = False,
    device: str = "cpu",
) -> Path:
    """Record ``episodes`` episodes of ``task`` into the Minari dataset ``dataset_id``.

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
        act, start_episode = make_behaviour_policy(policy, env, task=task, seed=seed, device=device)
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
                        algorithm_name=f"torchrl_modip.collect policy={policy} "
                        f"action_noise={action_noise}",
                        author="torchrl_modip",
                        code_permalink="torchrl_modip/collect.py",
                        description=f"{episodes} episodes of {task}, policy {policy}, "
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


def collect_replay(
    task: str,
    dataset_id: str,
    replay: str | Path,
    *,
    upto: str | Path | None = None,
    root: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Record the replay buffer of a ``behaviour`` run (its ``last.pt``) as the Minari dataset
    ``dataset_id``, cut to the transitions collected until the snapshot ``upto`` when given:
    D4RL's medium-replay is ``upto=<run_dir>/return_<medium>.pt``. Nothing is re-run: these are
    the transitions the agent collected (random warm-up and exploration noise included)."""
    from torchrl_modip.behaviour import replay_transitions  # entry point: imports point downward

    _check_dataset_id(dataset_id)
    transitions = replay_transitions(replay, upto)
    env = make_gym_env(task)
    if transitions["observation"].shape[-1:] != env.observation_space.shape:
        raise ValueError(
            f"{replay} holds {transitions['observation'].shape[-1]}-dim observations, "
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
                    algorithm_name=f"torchrl_modip.behaviour SAC replay buffer (upto={upto})",
                    author="torchrl_modip",
                    code_permalink="torchrl_modip/collect.py",
                    description=f"replay buffer of {replay} up to {upto or 'its end'}: "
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


_ARGS: dict[str, Callable[[str], object]] = {
    "task": str,
    "dataset_id": str,
    "episodes": int,
    "policy": str,
    "action_noise": float,
    "seed": int,
    "root": str,
    "overwrite": boolean,
    "device": str,
    "replay": str,
    "upto": str,
}
_REQUIRED = ("task", "dataset_id", "episodes")
_REPLAY_ARGS = ("task", "dataset_id", "replay", "upto", "root", "overwrite")


def parse_args(argv: Sequence[str]) -> dict[str, object]:
    """``key=value`` arguments -> keyword arguments; ValueError names the bad one."""
    if not any(arg.startswith("replay=") for arg in argv):
        kwargs = parse_key_values(argv, _ARGS, _REQUIRED)
        if "upto" in kwargs:
            raise ValueError("upto= goes with replay=<last.pt>")
        return kwargs
    kwargs = parse_key_values(argv, _ARGS, ("task", "dataset_id"))
    extra = [key for key in kwargs if key not in _REPLAY_ARGS]
    if extra:
        raise ValueError(f"replay= records stored transitions; drop {', '.join(extra)}")
    return kwargs


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 on success, 2 with one ``collect: error: ...`` line on a usage or data error,
    1 on a failed write, 128 + the signal when stopped by SIGTERM/SIGINT (one line)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(f"{USAGE}\n\n{__doc__}")
        return 0
    keep_freed_memory()  # the planner's buffers are not page-faulted on every plan
    try:
        kwargs = parse_args(argv)
        if "replay" in kwargs:
            collect_replay(**kwargs)
        else:
            collect(**kwargs)
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"collect: error: {err} (see --help)", file=sys.stderr)
        return 2
    except RunStopped as stop:  # its line is printed
        return stop.code
    except OSError as err:  # a failed write (no space, no permission): nothing under the id
        print(f"collect: error: {err}; nothing was written under that id", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
