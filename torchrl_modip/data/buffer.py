"""Offline/online replay mixing with a time-varying online fraction (paper App. C, RLPD-style).

Two TorchRL replay buffers, each a ``ReplayBuffer`` over a lazy (RAM) or memory-mapped TensorDict
storage sampled by a ``SliceSampler`` keyed on ``"episode"`` (or its transition-uniform variant,
``TransitionSliceSampler``): one holds the offline dataset, the other grows with the collectors'
batches. (Not ``TensorDictReplayBuffer``: it writes an ``"index"``
entry into every extended batch, which fails for a one-step write into a two-dimensional storage
in torchrl 0.14.1, and we use neither that entry nor priorities.) Every minibatch takes exactly
``round(beta(t) * batch_size)`` sequences from the online part, because TorchRL's
``ReplayBufferEnsemble`` matches a ratio only on average and ``OfflineToOnlineReplayBuffer`` does
not sample sequences.

Why slices never cross an episode: the sampler cuts the storage wherever ``"episode"`` changes
between neighbouring rows, so each episode must sit in contiguous rows in time order. The offline
dataset is stored as given (episodes contiguous, as every loader produces them). The online part
is a two-dimensional storage ``[online_capacity // n_envs, n_envs]``: column ``j`` is env ``j``'s
stream in time order, so the steps of several envs never interleave inside a column, and the
sampler's circular-buffer logic (wrap-around at capacity, the write cursor as a forced cut)
handles overwriting.

Why online action chunks are exact: a step's ``"action_chunk"`` needs the next
``chunk_len - 1`` actions of its env, which may arrive in the next collector batch. ``extend``
therefore holds back the last ``chunk_len - 1`` steps of every env's stream (whether or not
their episode has ended) and writes them, with their chunks completed, on the next call.
Online data thus enters the buffer with a fixed lag of ``chunk_len - 1`` steps per env; these
held-back steps are not counted by ``len``.

Why the buffer numbers online episodes: a collector's ``("collector", "traj_ids")`` start at 0,
so the collector built after a resume would reuse ids of episodes already stored (two episodes
with one id in neighbouring rows would be sampled as one). Collector ids are offset by the
first id not yet used when the buffer was restored, which its ``state_dict`` carries.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ReplayBuffer,
    SliceSampler,
)

from torchrl_modip.data.chunks import add_action_chunks

# TED entries kept from the offline dataset (those it has) and required from online batches.
STORED_KEYS: tuple[NestedKey, ...] = (
    "observation",
    "action",
    "episode",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "done"),
    ("next", "success"),
)
_REQUIRED_KEYS = ("observation", "action", "episode")
_COLLECTOR_TRAJ_KEY = ("collector", "traj_ids")


class TransitionSliceSampler(SliceSampler):
    """A ``SliceSampler`` drawing every valid slice start with the same probability.

    Why: ``SliceSampler`` picks a stored episode run uniformly, then a start within it
    (TD-MPC2's sampling), so a step of a short episode starts slices more often than a step of
    a long one; RLPD samples transitions uniformly. Here a run is picked with probability
    proportional to its number of valid starts (``length - slice_len + 1``), then, as in
    ``SliceSampler``, a start uniformly within it: each valid start has probability
    ``1 / (total valid starts)``. Run boundaries (episode cuts, wrap-around, the write cursor,
    two-dimensional storages) and index assembly stay TorchRL's; only the run choice of
    torchrl 0.14.1's ``_sample_slices`` is replaced, for ``strict_length=True`` without span.
    """

    def _sample_slices(
        self, lengths, start_idx, stop_idx, seq_length, num_slices, storage_length, *, storage
    ):
        # One uniform draw over all valid starts, mapped to the run holding it.
        cum_starts = (lengths - seq_length + 1).clamp_min(0).cumsum(0)
        picks = torch.randint(
            int(cum_starts[-1]), (num_slices,), device=lengths.device, generator=self._rng
        )
        traj_idx = torch.searchsorted(cum_starts, picks, right=True)
        return self._get_index(
            lengths=lengths,
            start_idx=start_idx,
            stop_idx=stop_idx,
            seq_length=seq_length,
            num_slices=num_slices,
            storage_length=storage_length,
            traj_idx=traj_idx,
            storage=storage,
        )


_SAMPLERS = {"episode": SliceSampler, "transition": TransitionSliceSampler}


def _check_offline(offline: TensorDictBase) -> tuple[NestedKey, ...]:
    """Validates the offline layout; returns the per-step entries both parts will store."""
    if offline.batch_dims != 1 or offline.batch_size[0] == 0:
        raise ValueError(
            f"The offline dataset must be a non-empty flat TensorDict [N], "
            f"got batch size {offline.batch_size}."
        )
    keys = set(offline.keys(include_nested=True))
    missing = [key for key in _REQUIRED_KEYS if key not in keys]
    if missing:
        raise KeyError(f"The offline dataset lacks the entries {missing}.")
    return tuple(key for key in STORED_KEYS if key in keys)


class OfflineOnlineBuffer:
    """Samples ``[batch_size, slice_len]`` sequences mixing offline and online data.

    Args:
        offline: flat TED TensorDict ``[N]`` (see ``torchrl_modip.data`` loaders); the steps of
            each episode contiguous and in time order. It is copied once into the storage.

    Keyword Args:
        online_capacity: online transitions kept (all envs together); the oldest are overwritten.
            Rounded down to a multiple of the number of envs of the first ``extend``.
        slice_len: consecutive steps per sequence (H + 1 for a horizon-H loss).
        batch_size: sequences per ``sample`` call.
        beta0, beta_final, beta_steps: the online-fraction schedule ``beta(t)`` of App. C.
        chunk_len: when given, every stored step carries ``"action_chunk"``
            ``[chunk_len, A]`` (computed with ``add_action_chunks`` when the offline data lacks
            it); when ``None`` no chunk is stored.
        storage: ``"lazy"`` (RAM, ``LazyTensorStorage``) or ``"memmap"``
            (``LazyMemmapStorage``, files under ``scratch_dir`` or a temporary folder).
        scratch_dir: folder for the memory-mapped files.
        seed: seeds a dedicated ``torch.Generator`` shared by both samplers, making ``sample``
            reproducible; ``None`` uses torch's global generator.
        sampler: how each part draws its sequences. ``"episode"`` (TD-MPC2, TorchRL's
            ``SliceSampler``): a stored episode run of at least ``slice_len`` steps uniformly,
            then a start uniformly within it, so steps of short episodes are drawn more often.
            ``"transition"`` (RLPD, :class:`TransitionSliceSampler`): every valid start equally
            likely, whatever the length of its episode.

    Sampled TensorDicts hold the stored TED entries exactly as stored (the sampler writes no
    truncation marks) plus ``"is_online"`` (bool ``[batch_size, slice_len, 1]``). Rows are
    ordered offline first, then online; ``sampler`` decides how each part picks them.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_modip.data import OfflineOnlineBuffer
        >>> n, flag = 40, torch.zeros(40, 1, dtype=torch.bool)
        >>> nxt = TensorDict(
        ...     observation=torch.randn(n, 11), reward=torch.randn(n, 1),
        ...     terminated=flag, truncated=flag, done=flag, batch_size=[n],
        ... )
        >>> offline = TensorDict(
        ...     observation=torch.randn(n, 11), action=torch.zeros(n, 3),
        ...     episode=torch.arange(n) // 10, next=nxt, batch_size=[n],
        ... )  # 4 episodes of 10 steps
        >>> buffer = OfflineOnlineBuffer(
        ...     offline, online_capacity=100, slice_len=5, batch_size=8,
        ...     beta0=0.25, beta_final=0.5, beta_steps=10, seed=0,
        ... )
        >>> buffer.sample(0).batch_size, buffer.num_online(0)  # no online data yet
        (torch.Size([8, 5]), 0)
        >>> buffer.extend(offline[:20].clone())  # one env's batch of 20 steps
        >>> buffer.num_online(0), buffer.num_online(10)  # round(beta(t) * 8)
        (2, 4)
        >>> int(buffer.sample(10)["is_online"][:, 0].sum())
        4
    """

    def __init__(
        self,
        offline: TensorDictBase,
        *,
        online_capacity: int,
        slice_len: int,
        batch_size: int,
        beta0: float = 0.05,
        beta_final: float = 0.5,
        beta_steps: int = 200_000,
        chunk_len: int | None = None,
        storage: str = "lazy",
        scratch_dir: str | None = None,
        seed: int | None = None,
        sampler: str = "episode",
    ):
        if sampler not in _SAMPLERS:
            raise ValueError(f"sampler must be 'episode' or 'transition', got {sampler!r}.")
        if storage not in ("lazy", "memmap"):
            raise ValueError(f"storage must be 'lazy' or 'memmap', got {storage!r}.")
        if not (0.0 <= beta0 <= 1.0 and 0.0 <= beta_final <= 1.0):
            raise ValueError(f"beta0 and beta_final must lie in [0, 1], got {beta0}, {beta_final}.")
        if min(online_capacity, slice_len, batch_size) < 1 or beta_steps < 0:
            raise ValueError(
                "online_capacity, slice_len and batch_size must be >= 1 and beta_steps >= 0."
            )
        if chunk_len is not None and chunk_len < 1:
            raise ValueError(f"chunk_len must be >= 1 or None, got {chunk_len}.")
        self.online_capacity = online_capacity
        self.slice_len = slice_len
        self.batch_size = batch_size
        self.beta0 = beta0
        self.beta_final = beta_final
        self.beta_steps = beta_steps
        self.chunk_len = chunk_len
        self.storage = storage
        self.scratch_dir = scratch_dir
        self.sampler = sampler
        self._generator = None if seed is None else torch.Generator().manual_seed(seed)
        # Held-back steps per env stream, so that online chunks are complete when written.
        self._lag = 0 if chunk_len is None else chunk_len - 1

        self._step_keys = _check_offline(offline)
        offline = self._prepare_offline(offline)
        self._dtypes = {key: offline.get(key).dtype for key in self._step_keys}
        self._offline = self._make_buffer(offline.batch_size[0], ndim=1, name="offline")
        self._offline.extend(offline)
        if not self._offline.can_sample(slice_len):
            raise ValueError(f"The offline dataset has no episode of at least {slice_len} steps.")
        self._online: ReplayBuffer | None = None
        self._n_envs: int | None = None
        self._pending: TensorDictBase | None = None
        self._next_episode = 0  # first online episode id not used yet
        self._episode_base = 0  # added to the current collector's trajectory ids

    def _prepare_offline(self, offline: TensorDictBase) -> TensorDictBase:
        chunk = offline.get("action_chunk", default=None)
        offline = offline.select(*self._step_keys)
        if self.chunk_len is None:
            return offline
        if chunk is None:
            return add_action_chunks(offline, self.chunk_len)
        if chunk.shape[1] != self.chunk_len:
            raise ValueError(
                f"The offline 'action_chunk' holds {chunk.shape[1]} actions, "
                f"but chunk_len={self.chunk_len}."
            )
        offline.set("action_chunk", chunk)
        return offline

    def _make_buffer(self, max_size: int, *, ndim: int, name: str) -> ReplayBuffer:
        if self.storage == "lazy":
            storage = LazyTensorStorage(max_size, ndim=ndim)
        else:
            scratch = None if self.scratch_dir is None else os.path.join(self.scratch_dir, name)
            storage = LazyMemmapStorage(max_size, scratch_dir=scratch, ndim=ndim)
        sampler = _SAMPLERS[self.sampler](
            slice_len=self.slice_len,
            traj_key="episode",
            cache_values=True,  # boundaries are recomputed only after a write
            strict_length=True,  # only full slices of one episode
            truncated_key=None,  # return the stored done/truncated flags untouched
            init_key=None,
        )
        return ReplayBuffer(storage=storage, sampler=sampler, generator=self._generator)

    def beta(self, step: int) -> float:
        """Online fraction of the minibatch at online iteration ``step``."""
        progress = 1.0 if self.beta_steps == 0 else min(max(step, 0) / self.beta_steps, 1.0)
        # App. C: beta(t) = beta0 + (beta_final - beta0) * min(t / T_beta, 1)
        return self.beta0 + (self.beta_final - self.beta0) * progress

    def num_online(self, step: int) -> int:
        """Online sequences in ``sample(step)``: ``round(beta(step) * batch_size)`` (Python's
        ``round``), or 0 while the online part holds no full ``slice_len`` sequence."""
        if self._online is None or not self._online.can_sample(self.slice_len):
            return 0
        return min(max(round(self.beta(step) * self.batch_size), 0), self.batch_size)

    def sample(self, step: int) -> TensorDictBase:
        """Draws ``[batch_size, slice_len]``: offline sequences first, then online ones."""
        n_online = self.num_online(step)
        parts = [
            self._draw(buffer, count, is_online)
            for buffer, count, is_online in (
                (self._offline, self.batch_size - n_online, False),
                (self._online, n_online, True),
            )
            if count
        ]
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)

    def sample_offline(self) -> TensorDictBase:
        """Draws ``[batch_size, slice_len]`` offline sequences only, whatever ``beta``."""
        return self._draw(self._offline, self.batch_size, False)

    def _draw(self, buffer: ReplayBuffer, count: int, is_online: bool) -> TensorDictBase:
        data = buffer.sample(count * self.slice_len).reshape(count, self.slice_len)
        data.set("is_online", torch.full((count, self.slice_len, 1), is_online))
        return data

    def extend(self, td: TensorDictBase) -> None:
        """Adds a collector batch ``[n_envs, T]`` (or ``[T]`` for one env) to the online part.

        Episode ids are read from ``"episode"`` (they must then differ between consecutive
        episodes of one env) or, when absent, from the collector's ``("collector", "traj_ids")``,
        offset so that a collector built after :meth:`load_state_dict` starts new ids.
        Only the stored TED entries are kept. The number of envs must stay the same across calls.
        With ``chunk_len``, the last ``chunk_len - 1`` steps of each env are held back until the
        next call (see the module docstring).
        """
        if td.batch_dims == 1:
            td = td.unsqueeze(0)
        elif td.batch_dims != 2:
            raise ValueError(f"extend expects a batch [n_envs, T] or [T], got {td.batch_size}.")
        if self._n_envs is not None and td.batch_size[0] != self._n_envs:
            raise ValueError(
                f"extend got {td.batch_size[0]} envs, earlier batches had {self._n_envs}."
            )
        self._n_envs = td.batch_size[0]
        window = self._prepare_online(td)
        if self._pending is not None:
            window = torch.cat([self._pending, window], 1)
        n_envs, length = window.batch_size
        ready = max(length - self._lag, 0)
        if self._lag:
            self._pending = window[:, ready:].clone()
        if self.chunk_len is not None:
            window = add_action_chunks(window.reshape(-1), self.chunk_len).reshape(n_envs, length)
        if ready:
            self._online_buffer(n_envs).extend(window[:, :ready])

    def _prepare_online(self, td: TensorDictBase) -> TensorDictBase:
        episode = td.get("episode", default=None)
        if episode is None:
            traj = td.get(_COLLECTOR_TRAJ_KEY, default=None)
            if traj is None:
                raise KeyError(
                    "The online batch has neither 'episode' nor ('collector', 'traj_ids')."
                )
            episode = traj + self._episode_base
        self._next_episode = max(self._next_episode, int(episode.max()) + 1)
        out = TensorDict({}, batch_size=td.batch_size)
        for key in self._step_keys:
            value = episode.reshape(td.batch_size) if key == "episode" else td.get(key, None)
            if value is None:
                raise KeyError(f"The online batch lacks {key!r}, which the offline data has.")
            out.set(key, value.to(self._dtypes[key]))
        return out

    def _online_buffer(self, n_envs: int) -> ReplayBuffer:
        if self._online is None:
            rows = self.online_capacity // n_envs
            if rows < self.slice_len:
                raise ValueError(
                    f"online_capacity={self.online_capacity} leaves fewer than slice_len="
                    f"{self.slice_len} steps per env for {n_envs} envs."
                )
            self._online = self._make_buffer(rows * n_envs, ndim=2, name="online")
        return self._online

    def state_dict(self) -> dict:
        """The online part (TorchRL buffer state, env count, held-back steps) and the sampling
        generator; the offline part is rebuilt from the dataset, so it is not saved."""
        return {
            "online": None if self._online is None else self._online.state_dict(),
            "n_envs": self._n_envs,
            "pending": self._pending,
            "next_episode": self._next_episode,
            "generator": None if self._generator is None else self._generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restores what :meth:`state_dict` saved (into a buffer built with the same arguments)."""
        self._n_envs, self._pending = state["n_envs"], state["pending"]
        # The collector that follows a restore numbers its trajectories from 0 again.
        self._next_episode = self._episode_base = state["next_episode"]
        if state["online"] is not None:
            online = self._online_buffer(self._n_envs)
            online.load_state_dict(state["online"])
            if self._generator is not None:  # loading replaced the shared generator by a copy
                online.set_rng(self._generator)
        if state["generator"] is not None and self._generator is not None:
            self._generator.set_state(state["generator"])

    def add_offline_entry(
        self,
        key: NestedKey,
        fn: Callable[[TensorDictBase], torch.Tensor],
        *,
        chunk_size: int = 8192,
    ) -> None:
        """Adds the per-step entry ``key`` to every offline step and requires it of every later
        online batch: ``fn(steps)`` maps stored steps ``[n]`` to a tensor ``[n, ...]`` and is
        called on chunks of ``chunk_size`` steps.

        For values computed once per step by something trained after the buffer was built
        (MODIP: the frozen BC policy's regulariser targets, drawn when fine-tuning starts). The
        offline part is rebuilt with the entry, since TorchRL storages take no new entry in
        place (memory-mapped ones are locked); sampling goes on with the same generator and
        draws the same sequences. An online part written before (a resumed run) must hold the
        entry already.
        """
        if key in self._step_keys:
            raise ValueError(f"The buffer's steps already hold {key!r}.")
        if self.online_holds(key) is False:
            raise ValueError(
                f"The buffer's online steps were written without {key!r}, so it cannot be "
                "added now; keep the setting that decides it unchanged when a run resumes."
            )
        n = len(self._offline)
        steps = self._offline.storage[:n].clone()
        steps.set(key, torch.cat([fn(steps[i : i + chunk_size]) for i in range(0, n, chunk_size)]))
        self._step_keys = (*self._step_keys, key)
        self._dtypes[key] = steps.get(key).dtype
        # a new scratch folder: the old memory-mapped files stay in use until this returns
        self._offline = self._make_buffer(n, ndim=1, name=f"offline{len(self._step_keys)}")
        self._offline.extend(steps)

    def online_holds(self, key: NestedKey) -> bool | None:
        """Whether the online steps written so far (stored or held back) hold ``key``;
        ``None`` before the first one."""
        written = [] if self._online is None else [self._online.storage[:1]]
        written += [] if self._pending is None else [self._pending]
        return all(key in steps.keys(True) for steps in written) if written else None

    @property
    def step_keys(self) -> tuple[NestedKey, ...]:
        """The per-step entries stored from the offline data and required of online batches."""
        return self._step_keys

    @property
    def offline_buffer(self) -> ReplayBuffer:
        """The TorchRL buffer holding the offline dataset (read it, do not extend it)."""
        return self._offline

    @property
    def online_buffer(self) -> ReplayBuffer | None:
        """The TorchRL buffer of online data (storage ``[steps per env, n_envs]``), ``None``
        before the first write."""
        return self._online

    def __len__(self) -> int:
        """Transitions stored: offline plus online (held-back online steps excluded)."""
        return len(self._offline) + (0 if self._online is None else len(self._online))
