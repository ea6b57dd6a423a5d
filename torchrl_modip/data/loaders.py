"""Offline datasets -> one TED TensorDict of transitions (Minari, classic D4RL hdf5, Robomimic).

Why one module: the three formats differ only in how their episodes are read. They share the
checks (`_validate`, every problem a `DatasetError` naming source, field and fix) and the TED
assembly (`_concat_episodes`, `_to_ted`), so every loader returns the same layout:
``"observation"``, ``"action"``, ``("next", "observation" | "reward" | "terminated" |
"truncated" | "done")`` and ``"episode"``; float32 values, bool ``[N, 1]`` flags, int64 ids.

Memory: each array is read from disk once and copied once, by the single concatenation that
builds the final array (cast to float32 on the way); tensors wrap those arrays with
``torch.from_numpy``, so no further copy is made.

Minari data is read with Minari's own API: torchrl 0.14.1's ``MinariExperienceReplay`` returns
all-zero tensors when converting local datasets.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import h5py
import minari
import numpy as np
import torch
from gymnasium import spaces
from minari.dataset.minari_dataset import parse_dataset_id
from minari.storage import get_dataset_path
from tensordict import TensorDict, TensorDictBase

from torchrl_modip.data.errors import DatasetError

# Actions may exceed [-1, 1] by this much (float round-off of a clipped value); they are then
# clipped onto the bounds. Anything further out is an error: MODIP's planner and policies
# sample in [-1, 1], so an unnormalised dataset would silently train on unreachable actions.
ACTION_ATOL = 1e-6

# Observations and rewards beyond this magnitude are refused: float32 arithmetic on them
# overflows (the sum of their squares over a million elements, as a loss or a normaliser
# takes it, is inf), so every update would be skipped as non-finite while the values look finite.
MAX_MAGNITUDE = float(np.sqrt(np.finfo(np.float32).max / 1e6))  # about 1.8e16

# Robomimic's low_dim observation keys, in the order the lift/can/square envs concatenate them.
ROBOMIMIC_LOW_DIM_KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")

MINARI_ROOT_ENV = "MINARI_DATASETS_PATH"

_HDF5_FIX = "Re-create or re-download the file; check it opens with `h5py.File(path, 'r')`."
_EMPTY_FIX = "A dataset needs at least one step; re-create or re-download it."


def _validate(
    source: str, fields: Mapping[str, np.ndarray], *, action_field: str | None = None
) -> None:
    """Check per-step fields of one episode (or file): non-empty, equal lengths, finite values
    of a magnitude float32 arithmetic can take (:data:`MAX_MAGNITUDE`), actions in [-1, 1].
    Field names are the source's own (``"data/demo_3/actions"``)."""
    ref_name, ref_len = None, None
    for name, array in fields.items():
        if len(array) == 0:
            raise DatasetError(source, "is empty (0 rows)", field=name, fix=_EMPTY_FIX)
        if ref_name is None:
            ref_name, ref_len = name, len(array)
        elif len(array) != ref_len:
            raise DatasetError(
                source,
                f"has {len(array)} rows but '{ref_name}' has {ref_len}",
                field=name,
                fix="Every per-step field needs one row per step; re-export the dataset.",
            )
        if np.issubdtype(array.dtype, np.floating):
            bad = ~np.isfinite(array.reshape(len(array), -1)).all(axis=1)
            if bad.any():
                row = int(bad.argmax())
                kind = "NaN" if np.isnan(array[row]).any() else "inf"
                raise DatasetError(
                    source,
                    f"contains {kind} values (in {int(bad.sum())} row(s), first at row {row})",
                    field=name,
                    fix="Drop or repair those steps, or re-create the dataset.",
                )
            big = (np.abs(array) > MAX_MAGNITUDE).reshape(len(array), -1).any(axis=1)
            if big.any():
                raise DatasetError(
                    source,
                    f"has values of magnitude above {MAX_MAGNITUDE:.1e}, where float32 "
                    f"arithmetic overflows (range [{array.min():.3g}, {array.max():.3g}], "
                    f"{int(big.sum())} row(s), first at row {int(big.argmax())})",
                    field=name,
                    fix="Rescale the field or drop those steps, then re-create the dataset.",
                )
    if action_field is not None:
        actions = fields[action_field]
        out = (np.abs(actions) > 1.0 + ACTION_ATOL).reshape(len(actions), -1).any(axis=1)
        if out.any():
            row = int(out.argmax())
            raise DatasetError(
                source,
                f"has actions outside [-1, 1] (min {actions.min():.6g}, max "
                f"{actions.max():.6g}, first at row {row}, tolerance {ACTION_ATOL})",
                field=action_field,
                fix="Rescale actions to the env's [-1, 1] action range before saving.",
            )


def _node(file: h5py.File, key: str, source: str, kind: type = h5py.Dataset):
    """``file[key]`` checked to be a ``kind`` (Dataset or Group), or a DatasetError that lists
    what the parent group holds."""
    node = file.get(key)
    if not isinstance(node, kind):
        parent = key.rpartition("/")[0]
        parent_node = file.get(parent) if parent else file
        found = sorted(parent_node.keys()) if isinstance(parent_node, h5py.Group) else []
        raise DatasetError(
            source,
            f"is missing (found in '/{parent}': {found})",
            field=key,
            fix="The file does not follow the expected layout; see the loader's docstring.",
        )
    return node


def _read(file: h5py.File, key: str, source: str) -> np.ndarray:
    """One hdf5 dataset, read once into a numpy array."""
    return _node(file, key, source)[()]


@contextmanager
def _open_hdf5(path: str | os.PathLike) -> Iterator[h5py.File]:
    """Open an hdf5 file for reading, turning missing and corrupt files into DatasetError."""
    source = str(path)
    if not Path(path).is_file():
        raise DatasetError(source, "file not found", fix="Check the path.")
    try:
        with h5py.File(path, "r") as file:
            yield file
    except OSError as err:  # h5py raises OSError for non-hdf5, truncated and unreadable files
        raise DatasetError(source, f"cannot be read as HDF5 ({err})", fix=_HDF5_FIX) from err


def _concat_episodes(episodes: Sequence[Sequence[np.ndarray]]) -> np.ndarray:
    """Episodes (row blocks) of feature blocks (columns) -> one new float32 [N, D] array.

    This is the one copy a loader makes; feature blocks are laid side by side in order.
    """
    rows = sum(len(blocks[0]) for blocks in episodes)
    cols = sum(int(np.prod(b.shape[1:])) for b in episodes[0])
    out = np.empty((rows, cols), dtype=np.float32)
    row = 0
    for blocks in episodes:
        n, col = len(blocks[0]), 0
        for block in blocks:
            block = block.reshape(n, -1)
            out[row : row + n, col : col + block.shape[1]] = block
            col += block.shape[1]
        row += n
    return out


def _to_ted(
    source: str,
    *,
    observation: np.ndarray,
    action: np.ndarray,
    next_observation: np.ndarray,
    reward: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    episode: np.ndarray,
) -> TensorDict:
    """[N, ...] numpy arrays -> TED TensorDict sharing their memory; done = terminated|truncated."""
    n = len(observation)
    if n == 0:
        raise DatasetError(source, "contains no transitions", fix=_EMPTY_FIX)

    def f32(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32).reshape(n, -1))

    def flag(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(x).astype(bool, copy=False).reshape(n, 1))

    action = f32(action).clamp_(-1.0, 1.0)  # in place: only round-off (<= ACTION_ATOL) remains
    terminated, truncated = flag(terminated), flag(truncated)
    return TensorDict(
        {
            "observation": f32(observation),
            "action": action,
            "episode": torch.from_numpy(np.asarray(episode, dtype=np.int64)),
            "next": {
                "observation": f32(next_observation),
                "reward": f32(reward),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
        },
        batch_size=[n],
    )


# ----------------------------------------------------------------------------------------------
# Minari


@contextmanager
def minari_root(root: str | os.PathLike | None) -> Iterator[Path]:
    """Point Minari at ``root`` (via ``$MINARI_DATASETS_PATH``) for the block; None keeps the
    current setting. Yields the root in use. Minari reads the variable on every call."""
    previous = os.environ.get(MINARI_ROOT_ENV)
    if root is not None:
        os.environ[MINARI_ROOT_ENV] = str(root)
    try:
        yield get_dataset_path()
    finally:
        if root is not None:
            if previous is None:
                os.environ.pop(MINARI_ROOT_ENV)
            else:
                os.environ[MINARI_ROOT_ENV] = previous


def parse_minari_id(dataset_id: str) -> tuple[str | None, str, int]:
    """Minari's ``(namespace/)name-vN`` parse, raising DatasetError for a malformed id."""
    try:
        return parse_dataset_id(dataset_id)
    except (ValueError, TypeError) as err:
        raise DatasetError(
            repr(dataset_id),
            "is not a Minari dataset id",
            fix="Use the form namespace/name-vN, for example mujoco/hopper/expert-v0.",
        ) from err


def _get_instructions(dataset_id: str, root: Path) -> str:
    return (
        f"Get it on a machine with network with `MINARI_DATASETS_PATH={root} minari download "
        f"{dataset_id}` (or load_minari(..., download=True)) and copy {root / dataset_id} here, "
        f"or record one locally with `python -m torchrl_modip.collect task=<task> "
        f"dataset_id={dataset_id} episodes=<n> root={root}`."
    )


def flat_observation(observation, space: spaces.Space):
    """The flat observation vector of a gymnasium observation (or a Minari episode's stack):
    Box as is; Dict spaces (goal-conditioned envs, D4RL kitchen) their ``"observation"``
    entry, the vector ``make_env`` returns for those tasks."""
    return observation if isinstance(space, spaces.Box) else observation["observation"]


def load_minari(
    dataset_id: str, *, root: str | os.PathLike | None = None, download: bool = False
) -> TensorDict:
    """Read a Minari dataset into a TED TensorDict.

    Args:
        dataset_id: Minari id, e.g. ``"mujoco/hopper/medium-v0"``.
        root: the Minari datasets root to read from; default ``$MINARI_DATASETS_PATH`` or
            Minari's default (``~/.minari/datasets``).
        download: fetch the dataset with ``minari.download_dataset`` first if it is not local
            (needs network).

    Observations must be a Box or a Dict with a Box ``"observation"`` entry (used alone);
    actions a Box. Terminated/truncated come from Minari; ``"episode"`` is Minari's episode id.

    Raises:
        DatasetError: the dataset is missing (says where it looked and how to get it), the
            download failed, the data is unreadable or fails validation.
    """
    parse_minari_id(dataset_id)
    with minari_root(root) as root_path:
        path = get_dataset_path(dataset_id)
        source = f"Minari dataset '{dataset_id}' ({path})"
        if download and not (path / "data").exists():
            try:
                minari.download_dataset(dataset_id)
            except Exception as err:  # network, auth and remote errors come in many types
                raise DatasetError(
                    source,
                    f"download failed ({type(err).__name__}: {err})",
                    fix=_get_instructions(dataset_id, root_path),
                ) from err
        if not (path / "data").exists():
            raise DatasetError(
                source,
                f"not found (looked in {path / 'data'}, Minari root {root_path})",
                fix=_get_instructions(dataset_id, root_path),
            )
        try:
            dataset = minari.load_dataset(dataset_id)
            return _minari_to_ted(dataset, source)
        except (OSError, KeyError, ValueError) as err:
            if isinstance(err, DatasetError):
                raise
            raise DatasetError(
                source,
                f"cannot be read ({type(err).__name__}: {err})",
                fix=f"Delete {path} and download or collect it again.",
            ) from err


def _minari_to_ted(dataset: minari.MinariDataset, source: str) -> TensorDict:
    obs_space, act_space = dataset.observation_space, dataset.action_space
    flat_obs = isinstance(obs_space, spaces.Box) or (
        isinstance(obs_space, spaces.Dict)
        and isinstance(obs_space.spaces.get("observation"), spaces.Box)
    )
    if not flat_obs or not isinstance(act_space, spaces.Box):
        raise DatasetError(
            source,
            f"unsupported spaces (observation {obs_space}, action {act_space})",
            field="observations" if not flat_obs else "actions",
            fix="Supported: Box or Dict-with-'observation' observations and Box actions.",
        )
    ids, obs, act, rew, term, trunc = [], [], [], [], [], []
    for ep in dataset.iterate_episodes():
        o = flat_observation(ep.observations, obs_space)
        prefix = f"episode_{ep.id}/"
        _validate(source, {prefix + "observations": o})
        _validate(
            source,
            {
                prefix + "actions": ep.actions,
                prefix + "rewards": ep.rewards,
                prefix + "terminations": ep.terminations,
                prefix + "truncations": ep.truncations,
            },
            action_field=prefix + "actions",
        )
        ids.append(ep.id)
        obs.append(o)
        act.append((ep.actions,))
        rew.append((ep.rewards,))
        term.append(ep.terminations)
        trunc.append(ep.truncations)
    if not ids:
        raise DatasetError(source, "contains no episodes", fix="Collect or download it again.")
    return _to_ted(
        source,
        observation=_concat_episodes([(o[:-1],) for o in obs]),
        next_observation=_concat_episodes([(o[1:],) for o in obs]),
        action=_concat_episodes(act),
        reward=_concat_episodes(rew),
        terminated=np.concatenate(term),
        truncated=np.concatenate(trunc),
        episode=np.repeat(np.asarray(ids, dtype=np.int64), [len(t) for t in term]),
    )


# ----------------------------------------------------------------------------------------------
# D4RL hdf5


def load_d4rl_hdf5(path: str | os.PathLike) -> TensorDict:
    """Read a classic D4RL hdf5 file into a TED TensorDict.

    Layout: ``observations [N, D]``, ``actions [N, A]``, ``rewards [N]``, ``terminals [N]``,
    ``timeouts [N]`` and optionally ``next_observations [N, D]``. Episodes end at
    ``terminals | timeouts`` (ids count episodes from 0); the file's last row also ends one.

    Without ``next_observations`` (D4RL ``-v0`` files, many user-made files), the next
    observation of row i is row i+1. A terminal row is kept (as D4RL's own
    ``qlearning_dataset`` keeps it) so that the critic sees terminations; its next observation,
    the next episode's first one in the file, is replaced by the row's own observation, a
    harmless filler: every TD target masks the bootstrap by ``1 - terminated``, so it never
    enters a target. A row that ends its episode by time-out (or ends the file) without
    terminating has no successor and is dropped; the row before it becomes the episode's
    truncated end.
    """
    source = str(path)
    names = ("observations", "actions", "rewards", "terminals", "timeouts")
    with _open_hdf5(path) as file:
        fields = {name: _read(file, name, source) for name in names}
        if "next_observations" in file:
            fields["next_observations"] = _read(file, "next_observations", source)
    _validate(source, fields, action_field="actions")
    obs, terminals = fields["observations"], fields["terminals"].astype(bool)
    ends = terminals | fields["timeouts"].astype(bool)
    ends[-1] = True
    episode = np.concatenate([[0], np.cumsum(ends[:-1])])
    cut = ends & ~terminals  # ends by time-out or by the end of the file
    if "next_observations" in fields:
        rows, next_obs = slice(None), fields["next_observations"]
        terminated, truncated = terminals, cut
    else:
        rows = np.flatnonzero(~cut)
        terminated = terminals[rows]
        successor = np.where(terminated, rows, rows + 1)  # a terminal row: its own (filler)
        next_obs, truncated = obs[successor], cut[successor]
    return _to_ted(
        source,
        observation=obs[rows],
        action=fields["actions"][rows],
        next_observation=next_obs,
        reward=fields["rewards"][rows],
        terminated=terminated,
        truncated=truncated,
        episode=episode[rows],
    )


# ----------------------------------------------------------------------------------------------
# Robomimic hdf5


def load_robomimic_hdf5(
    path: str | os.PathLike, *, obs_keys: Sequence[str] | None = None
) -> TensorDict:
    """Read a Robomimic hdf5 file (``data/demo_i/{obs,next_obs}/<key>``, ``actions``,
    ``rewards``, ``dones``) into a TED TensorDict.

    Observations concatenate ``obs_keys`` in order (default: Robomimic's low_dim keys, the
    order of the lift/can/square envs). Demos are read in numeric order (demo_2 before
    demo_10); ``"episode"`` is the demo number. ``terminated = dones``; a demo's last step
    is truncated when it is not done.
    """
    source = str(path)
    keys = tuple(ROBOMIMIC_LOW_DIM_KEYS if obs_keys is None else obs_keys)
    ids, obs, next_obs, act, rew, dones = [], [], [], [], [], []
    with _open_hdf5(path) as file:
        data = _node(file, "data", source, h5py.Group)
        names = sorted(
            (k for k in data.keys() if re.fullmatch(r"demo_\d+", k)), key=lambda k: int(k[5:])
        )
        for name in names:
            pre = f"data/{name}/"
            fields = {
                pre + leaf: _read(file, pre + leaf, source)
                for leaf in [f"{part}/{key}" for part in ("obs", "next_obs") for key in keys]
                + ["actions", "rewards", "dones"]
            }
            _validate(source, fields, action_field=pre + "actions")
            ids.append(int(name[5:]))
            obs.append([fields[f"{pre}obs/{key}"] for key in keys])
            next_obs.append([fields[f"{pre}next_obs/{key}"] for key in keys])
            act.append((fields[pre + "actions"],))
            rew.append((fields[pre + "rewards"],))
            dones.append(fields[pre + "dones"].astype(bool))
    if not ids:
        raise DatasetError(
            source, "contains no demos", field="data", fix="Expected groups data/demo_<i>."
        )
    truncated = [np.zeros_like(d) for d in dones]
    for done, trunc in zip(dones, truncated):
        trunc[-1] = not done[-1]
    return _to_ted(
        source,
        observation=_concat_episodes(obs),
        next_observation=_concat_episodes(next_obs),
        action=_concat_episodes(act),
        reward=_concat_episodes(rew),
        terminated=np.concatenate(dones),
        truncated=np.concatenate(truncated),
        episode=np.repeat(np.asarray(ids, dtype=np.int64), [len(d) for d in dones]),
    )


# ----------------------------------------------------------------------------------------------


def dataset_fingerprint(td: TensorDictBase) -> str:
    """A short hash (16 hex digits) of a dataset's content: every tensor, by key, with its shape
    and dtype. Equal for equal data whatever file, format or machine it came from, so a result
    can name the data it was made on (a recording that differs by one value differs here)."""
    digest = hashlib.sha256()
    for key in sorted(td.keys(include_nested=True, leaves_only=True), key=str):
        value = td.get(key)
        if not isinstance(value, torch.Tensor):
            continue
        value = value.detach().cpu().contiguous()
        digest.update(f"{key}|{tuple(value.shape)}|{value.dtype}|".encode())
        digest.update(value.numpy().tobytes())
    return digest.hexdigest()[:16]


def check_dataset_matches_env(td: TensorDict, env, *, name: str = "dataset") -> None:
    """Raise DatasetError unless ``td``'s observation and action sizes match ``env``'s specs.

    Why: a dataset recorded for another task (or another observation layout) otherwise fails
    much later as an opaque matmul shape error, or worse, trains silently on wrong features.
    """
    batch_dims = len(env.batch_size)
    env_shapes = {
        "observation": tuple(env.observation_spec["observation"].shape[batch_dims:]),
        "action": tuple(env.action_spec.shape[batch_dims:]),
    }
    for key, env_shape in env_shapes.items():
        if key not in td.keys():
            raise DatasetError(name, "is missing", field=key, fix="Load it with a data loader.")
        data_shape = tuple(td[key].shape[td.batch_dims :])
        if data_shape != env_shape:
            raise DatasetError(
                name,
                f"has {key} shape {data_shape} but the env expects {env_shape}",
                field=key,
                fix="Use a dataset recorded for this task (same observation layout).",
            )


def check_minari_env(
    dataset_id: str, env_id: str, *, root: str | os.PathLike | None = None
) -> None:
    """Raise DatasetError unless the Minari dataset was recorded on the gymnasium env ``env_id``.

    Why: shapes do not tell tasks apart (HalfCheetah and Walker2d are both 17/6), so
    :func:`check_dataset_matches_env` accepts another task's data. Minari stores the recording
    env's spec with the dataset; one without a spec (``env_spec`` None) cannot be checked.
    """
    with minari_root(root):
        spec = minari.load_dataset(dataset_id).spec.env_spec
    if spec is not None and spec.id != env_id:
        raise DatasetError(
            f"Minari dataset '{dataset_id}'",
            f"was recorded on {spec.id}, but the task's env is {env_id}",
            field="env_spec",
            fix="Use a dataset recorded on the task's env, or pick the task it was recorded for.",
        )
