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
    """Atomically make ``dst`` a copy of ``src`` (a hard link where the filesystem has them)."""
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copy2(src, tmp)
    os.replace(tmp, dst)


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
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        if previous is not None and path.is_file():
            keep_copy(path, Path(previous))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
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
    ``previous`` becomes the latest again, so the next save does not rotate the bad file
    into ``previous``.
    """
    try:
        return load_checkpoint(path), None
    except CheckpointError as err:
        if not previous.is_file():
            raise
        ckpt = load_checkpoint(previous)
        os.replace(path, path.with_name(f"{path.name}.corrupt"))
        keep_copy(previous, path)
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
