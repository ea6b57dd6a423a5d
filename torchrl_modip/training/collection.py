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

``ray`` (TorchRL ``RayCollector``, more than one machine): each of the ``num_envs`` envs steps in
its own Ray actor (1 CPU, on any node of the cluster) with its own copy of the planner. Every
batch holds ``frames_per_batch / num_envs`` steps of each actor, stacked ``[num_envs, T]`` like
the ``SerialEnv`` batch of ``sync`` (the buffer stores each actor's stream in its own column);
after each update round the learner sends the new weights to every actor (TorchRL's
``RayWeightSyncScheme``, over a torch.distributed gloo group) before the next batch, so the
data is planned with the current weights (staleness 0) and collection is spread over the actors
but not overlapped with learning. ``ray_address=None`` starts a local Ray (``num_envs`` CPUs,
no dashboard) that the collector shuts down with itself; ``"auto"`` or ``"host:port"`` joins a
running cluster (``ray.init(address=...)``), whose nodes need this package installed.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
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

COLLECTORS = ("sync", "async", "ray")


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
        kind: ``"sync"``, ``"async"`` or ``"ray"`` (see the module docstring).
        env_fns: picklable env factories, one per env (with ``"ray"``: one per Ray actor).
        planner: the acting policy (its networks are the learner's own).
        ray_address: with ``"ray"``: ``None`` starts a local Ray, else ``ray.init(address=...)``
            (``"auto"``, ``"host:port"``).
        **kwargs: passed to the TorchRL collector (``frames_per_batch``, devices, ...).
    """

    def __init__(
        self,
        kind: str,
        env_fns: list[Callable[[], EnvBase]],
        planner: nn.Module,
        *,
        ray_address: str | None = None,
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
        elif kind == "ray":
            self.collector = _ray_collector(env_fns, policy, ray_address, **kwargs)
            self.collector.update_policy_weights_()  # joins the actors' weight group now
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
        """After an update round: tag the weights with ``version``; workers (async, ray) receive
        them."""
        self.tag.version.fill_(version)
        if self.kind != "sync":  # ray: every actor, idle between batches
            self.collector.update_policy_weights_()

    @staticmethod
    def staleness(batch: TensorDictBase, version: int) -> float:
        """Mean updates between the weights that planned ``batch`` and ``version``."""
        return float(version - batch.get("policy_version").double().mean())

    def shutdown(self) -> None:
        self.collector.shutdown()
        if self._scheme is not None:
            self._scheme.shutdown()


class RayWorkerCollector(Collector):
    """The ``Collector`` each Ray actor runs; a one-line ``repr``, which Ray prefixes to the
    actor's log lines (``Collector``'s spans many lines and floods the driver's output)."""

    def __repr__(self) -> str:
        return f"RayWorker{self.worker_idx}"


def _ray_collector(
    env_fns: list[Callable[[], EnvBase]],
    policy: nn.Module,
    address: str | None,
    *,
    frames_per_batch: int,
    total_frames: int = -1,
    **kwargs,
):
    """A synchronous ``RayCollector``: one actor per env, batches stacked ``[n_actors, T]``."""
    try:
        import ray  # noqa: F401  (RayCollector imports it lazily and fails late)
        from torchrl.collectors.distributed import RayCollector
    except ImportError as err:
        raise ImportError(
            f"online.collector=ray needs Ray ({err}): pip install -e '.[ray]'"
        ) from err
    workers = len(env_fns)
    if frames_per_batch % workers:
        raise ValueError(
            f"online.collector=ray: frames_per_batch ({frames_per_batch}) must be a multiple "
            f"of the number of Ray actors (online.num_envs={workers})"
        )
    devices = {k: kwargs.pop(k) for k in _DEVICE_KEYS if k in kwargs}
    gpu = torch.device(devices.get("policy_device") or "cpu").type == "cuda"
    address = address or os.environ.get("RAY_ADDRESS")  # ray.init's own fallback
    if address is None:  # a local Ray, as small as it goes; ignored if Ray is already running
        init = dict(num_cpus=workers, include_dashboard=False, object_store_memory=256 * 2**20)
        # The actors import what the driver imports (env factories defined in a script or a
        # test module), as multiprocessing's spawned workers do: the driver's sys.path.
        path = os.pathsep.join(p for p in sys.path if p)
        init["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
    else:
        init = dict(address=address)
    # ray.init replaces the SIGTERM handler by its own (sys.exit) and Ray's core worker its
    # C-level one; keep the trainer's, which checkpoints before it stops.
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        return RayCollector(
            [partial(_make_envs, [fn]) for fn in env_fns],
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames if total_frames > 0 else sys.maxsize,
            sync=True,  # one [n_actors, T] batch per round, each actor's stream in its own row
            collector_class=RayWorkerCollector,
            collector_kwargs=kwargs,
            ray_init_config=init,
            remote_configs={"num_cpus": 1, "num_gpus": 1 / workers if gpu else 0},
            **devices,
        )
    finally:
        if threading.current_thread() is threading.main_thread():
            for sig, handler in handlers.items():
                if handler is not None:  # None: set outside Python, nothing to restore
                    signal.signal(sig, handler)


_DEVICE_KEYS = ("device", "policy_device", "env_device", "storing_device")
