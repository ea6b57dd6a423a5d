"""Atomic checkpoints, the previous one kept beside the latest, and RNG state capture.

A checkpoint is one ``torch.save`` file. It is written to a temporary file in the same
directory, flushed and fsync'ed, then moved over the old one with ``os.replace`` (atomic on
POSIX), and the directory entry is fsync'ed: a crash at any point leaves either the previous
checkpoint or the new one, never a torn file. A file can still go bad afterwards (a disk that
filled while another tool copied it, a truncated transfer), so the trainer also keeps the
checkpoint before the latest (``previous=``) and falls back to it
(:func:`load_checkpoint_or_previous`).
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINT_VERSION = 1  # the "version" entry of the trainer's checkpoints this code reads


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (truncated, corrupt, not a checkpoint, unknown
    version); the message is one line naming the file."""


def keep_copy(src: Path, dst: Path) -> None:
    """Atomically make ``dst`` hold ``src``'s content as a hard link (a copy where the
    filesystem has no links). Only for a ``src`` that is replaced, never rewritten in place,
    next: the rotation of ``last.pt`` into ``previous.pt``."""
    if dst.exists() and os.path.samefile(src, dst):
        return  # already one file (rename() between two links of one file does nothing)
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copy2(src, tmp)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)


def copy_file(src: Path, dst: Path) -> None:
    """Atomically make ``dst`` an independent copy of ``src`` (own data, fsync'ed): a file
    that must survive whatever later happens to ``src``, such as the model stage's checkpoint
    beside the rotating ``last.pt``."""
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        with open(src, "rb") as fin, open(tmp, "wb") as fout:
            shutil.copyfileobj(fin, fout)
            fout.flush()
            os.fsync(fout.fileno())
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(dst.parent)


def _fsync_dir(directory: Path) -> None:
    dir_fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class _WriteRecorder:
    """A binary file that keeps the ``OSError`` of a failed write: ``torch.save`` turns it
    into a ``RuntimeError`` without the errno (``unexpected pos ...``), so a full disk would
    not read as one."""

    def __init__(self, file):
        self.file, self.error = file, None

    def write(self, data) -> int:
        try:
            return self.file.write(data)
        except OSError as err:
            self.error = err
            raise

    def flush(self) -> None:
        self.file.flush()


def _torch_save(state: dict[str, Any], file) -> None:
    """``torch.save`` to an open file; a failed write raises its own ``OSError``."""
    recorder = _WriteRecorder(file)
    try:
        torch.save(state, recorder)
        file.flush()
    except RuntimeError as err:
        if recorder.error is not None:
            raise recorder.error from err
        raise


def save_checkpoint(
    state: dict[str, Any], path: str | os.PathLike, *, previous: str | os.PathLike | None = None
) -> Path:
    """Write ``state`` to ``path`` atomically and return the path.

    With ``previous``, the checkpoint at ``path`` becomes ``previous`` first, so two good
    checkpoints exist at every moment. A failed write (no space, no permission) raises the
    ``OSError`` and leaves both files as they were.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            _torch_save(state, f)
            os.fsync(f.fileno())
        if previous is not None and path.is_file():
            keep_copy(path, Path(previous))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises ``FileNotFoundError`` when there is none, :class:`CheckpointError` when the file
    is unreadable or of a ``"version"`` other than :data:`CHECKPOINT_VERSION` (files without
    one, such as the baselines', are not version-checked).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        # Our own files hold numpy RNG states and plain config dicts: not weights-only loadable.
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise CheckpointError(
            f"{path}: unreadable checkpoint, truncated or corrupt ({reason})"
        ) from err
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a checkpoint (holds a {type(ckpt).__name__})")
    version = ckpt.get("version", CHECKPOINT_VERSION)
    if version != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {version!r}, this torchrl_modip reads version "
            f"{CHECKPOINT_VERSION}"
        )
    return ckpt


def load_checkpoint_or_previous(path: Path, previous: Path) -> tuple[dict, str | None]:
    """``(checkpoint, note)``: the one at ``path``, or, when it is unusable and ``previous``
    is good, the previous one with a one-line ``note`` saying so.

    On the fallback the bad file is moved to ``<path>.corrupt`` (kept for inspection) and
    ``previous`` becomes the latest again (a copy: a later in-place damage to one of the two
    leaves the other), so the next save does not rotate the bad file into ``previous``.
    """
    try:
        return load_checkpoint(path), None
    except CheckpointError as err:
        if not previous.is_file():
            raise
        ckpt = load_checkpoint(previous)
        os.replace(path, path.with_name(f"{path.name}.corrupt"))
        copy_file(previous, path)
        return ckpt, f"{err}; resuming from the previous checkpoint {previous} instead"


def rng_state() -> dict[str, Any]:
    """The torch, CUDA, numpy and python RNG states, to make a resumed run continue the draws."""
    state = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def check_same_dataset(ckpt: dict, fingerprint: str, dataset: str, checkpoint: Path) -> None:
    """Refuse to continue ``ckpt`` on data other than it was trained on: a dataset id (or file)
    re-recorded since holds other data under the same name, and the resumed networks, buffer
    and normalisation would silently train on it. Checkpoints without a fingerprint (from
    before it was stored) are not checked."""
    saved = ckpt.get("dataset_fingerprint")
    if saved is not None and saved != fingerprint:
        raise CheckpointError(
            f"{checkpoint}: the run was trained on dataset {dataset} with fingerprint {saved}, "
            f"but {dataset} now holds other data (fingerprint {fingerprint}); restore the "
            "dataset the run was trained on to resume it, or start a new run on these data "
            "(resume=false, another run_dir)"
        )
