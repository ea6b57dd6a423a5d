"""The online stage's collector: in-process (``sync``) or in a worker process (``async``).

``sync`` (TorchRL ``Collector``): collection and updates take turns in one process, so one of
two cores idles half the time. ``async`` (TorchRL ``MultiAsyncCollector``, one worker): the
worker's copy of the planner collects the next batch while the learner updates; after each
update round the learner sends the new weights (:meth:`OnlineCollector.sync`). Every step is
tagged with the version (online updates done) of the weights that planned it, so the staleness
of the data, in updates behind, is measured, not guessed.

Several envs (``num_envs > 1``) step in one ``SerialEnv`` and are planned for in one batched
planner call, in either mode. Each env is wrapped in :class:`RebuildOnError`, so an env that
raises mid-episode (in this process or in the worker) is rebuilt and the run goes on.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from functools import partial

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector, MultiAsyncCollector
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, SerialEnv
from torchrl.weight_update import MultiProcessWeightSyncScheme

COLLECTORS = ("sync", "async")


class PolicyVersion(nn.Module):
    """Writes the version of the acting weights beside each action (a buffer, so it travels
    with the weights when they are sent to a worker)."""

    def __init__(self):
        super().__init__()
        self.register_buffer("version", torch.zeros((), dtype=torch.long))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return self.version.expand(action.shape[:-1]).clone()


class RebuildOnError(EnvBase):
    """The env ``make_env()`` builds, rebuilt when a step raises (a MuJoCo instability, a
    robosuite exception) instead of ending the run.

    The failed step ends the episode as truncated (``done`` and ``truncated``, not
    ``terminated``), with zero reward and the observation it started from, and writes
    ``("next", "env_error")`` so the learner counts it; the collector then resets, so the next
    step starts a fresh episode of the rebuilt env. A wrapper, not a ``Transform``: a
    transform's ``_step`` runs after the base env's step, the call that raised.
    """

    def __init__(self, make_env: Callable[[], EnvBase]):
        env = make_env()
        super().__init__(device=env.device, batch_size=env.batch_size)
        self._make_env, self.env = make_env, env
        self.full_observation_spec = self.env.full_observation_spec.clone()
        self.full_observation_spec["env_error"] = Unbounded(
            (*self.batch_size, 1), dtype=torch.bool, device=self.device
        )
        self.full_state_spec = self.env.full_state_spec.clone()
        self.full_action_spec = self.env.full_action_spec.clone()
        self.full_reward_spec = self.env.full_reward_spec.clone()
        self.full_done_spec = self.env.full_done_spec.clone()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        # A shallow copy: a SerialEnv passes its own tensordict, which _reset must not return.
        tensordict = None if tensordict is None else tensordict.copy()
        return self.env.reset(tensordict, **kwargs).set("env_error", self._flag(False))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        try:
            return self.env._step(tensordict).set("env_error", self._flag(False))
        except Exception as err:  # whatever the simulator raises; the run must go on
            print(f"env raised {type(err).__name__}: {err}; rebuilt, episode truncated")
            self.env.close(raise_if_closed=False)
            self.env = self._make_env()
        out = self.full_observation_spec.zero()
        out.update(tensordict.select(*self.full_observation_spec.keys(True, True), strict=False))
        out.update(self.full_reward_spec.zero()).update(self.full_done_spec.zero())
        for key in ("done", "truncated"):
            out.get(key).fill_(True)
        return out.set("env_error", self._flag(True))

    def _flag(self, value: bool) -> torch.Tensor:
        return torch.full((*self.batch_size, 1), value, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.env.set_seed(seed)


def _make_envs(env_fns: list[Callable[[], EnvBase]]) -> EnvBase:
    """One env, or a ``SerialEnv`` of several, each a :class:`RebuildOnError` (module level, so
    a worker can unpickle it)."""
    env_fns = [partial(RebuildOnError, fn) for fn in env_fns]
    return env_fns[0]() if len(env_fns) == 1 else SerialEnv(len(env_fns), env_fns)


class OnlineCollector:
    """Iterates collector batches of the planner's steps, each step carrying ``"policy_version"``.

    Args:
        kind: ``"sync"`` or ``"async"`` (see the module docstring).
        env_fns: picklable env factories, one per env.
        planner: the acting policy (its networks are the learner's own).
        **kwargs: passed to the TorchRL collector (``frames_per_batch``, devices, ...).
    """

    def __init__(
        self,
        kind: str,
        env_fns: list[Callable[[], EnvBase]],
        planner: nn.Module,
        **kwargs,
    ):
        if kind not in COLLECTORS:
            raise ValueError(f"collector must be one of {COLLECTORS}, got {kind!r}")
        self.kind, self.tag = kind, PolicyVersion()
        policy = TensorDictSequential(
            planner, TensorDictModule(self.tag, ["action"], ["policy_version"])
        )
        make_envs = partial(_make_envs, env_fns)
        self._scheme = None
        if kind == "sync":
            self.collector = Collector(make_envs(), policy, **kwargs)
        else:
            # Own scheme, shut down with the collector: torchrl 0.14.1's default one blocks at
            # interpreter exit.
            self._scheme = MultiProcessWeightSyncScheme()
            self.collector = MultiAsyncCollector(
                [make_envs], policy, weight_sync_schemes={"policy": self._scheme}, **kwargs
            )

    def __iter__(self) -> Iterator[TensorDictBase]:
        return iter(self.collector)

    def sync(self, version: int) -> None:
        """After an update round: tag the weights with ``version``; a worker receives them."""
        self.tag.version.fill_(version)
        if self.kind == "async":
            self.collector.update_policy_weights_()

    @staticmethod
    def staleness(batch: TensorDictBase, version: int) -> float:
        """Mean updates between the weights that planned ``batch`` and ``version``."""
        return float(version - batch.get("policy_version").double().mean())

    def shutdown(self) -> None:
        self.collector.shutdown()
        if self._scheme is not None:
            self._scheme.shutdown()
