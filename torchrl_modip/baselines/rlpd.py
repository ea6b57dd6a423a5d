"""RLPD (Ball et al., 2023): SAC learned online from scratch, the offline data in its replay.

    python -m torchrl_modip.baselines.rlpd task=<task> run_dir=<dir> [dataset=<id or path>]
        [dataset_kind=minari|d4rl_hdf5|robomimic_hdf5] [dataset_root=<minari root>]
        [total_steps=1000000] [utd=5] [seed=0] [eval_every=10000] [eval_episodes=<task's>]
        [max_episode_steps=<task's>] [warmup=5000] [hidden=[256,256]] [batch_size=256]
        [num_qvalue_nets=10] [num_min_q=2] [backup_entropy=<not sparse>] [resume=false]
        [progress=true] [threads=1]

Why: this is what a user would pick instead of MODIP for offline-to-online fine-tuning, so the
comparison runs it on the same data, the same env-step budget and the same evaluation. RLPD's
recipe, as in the authors' code (``ikostrikov/rlpd``: ``configs/rlpd_config.py``,
``SACLearner``, ``train_finetuning.py``):

- **Symmetric sampling**: every minibatch is exactly half offline, half online transitions,
  drawn uniformly (with replacement) from two TorchRL replay buffers (:func:`sample_symmetric`).
- **LayerNorm critics** (``Linear -> LayerNorm -> ReLU``) and an **ensemble** of 10 Q nets;
  the TD target takes the min over a random subset of 2 target nets (REDQ's M), drawn anew for
  every critic step; the actor maximises the ensemble's *mean* Q.
- **High update-to-data**: per env step, ``utd`` critic steps on ``utd`` separate minibatches
  (each followed by the target update), then one actor and one temperature step on the last
  minibatch. The paper uses UTD 20 (a GPU budget); the default here is 5, affordable on CPU.
- **No offline pretraining**: networks start at random; the offline data is only in the buffer.
  The first ``warmup`` env steps (RLPD's ``start_training``, 5000 in its README) take uniform
  random actions and no updates.
- **Entropy auto-tuning** toward RLPD's target ``-action_dim / 2``; the entropy term is in the
  TD target (``backup_entropy``) on dense tasks, and left out on sparse ones (robosuite, kitchen:
  reward = success flag or subtask count), as RLPD's README runs Antmaze and Adroit-binary.
  Nothing else changes for sparse tasks.

TorchRL's ``SACLoss`` takes ``num_qvalue_nets`` but reduces with the min over *all* nets, in the
target and in the actor loss, and always backs up the entropy. :class:`RLPDLoss` is ``SACLoss``
with those two reductions replaced (subset min in the target, ensemble mean for the actor); the
networks, vmapped ensemble, delayed target parameters, temperature and TD(0) estimator are
``SACLoss``'s own.

Evaluation is MODIP's (``training.evaluation.evaluate``, deterministic ``tanh(loc)``): every
``eval_every`` env steps, at step 0 and at the last step, ``eval_episodes`` episodes reset with
seeds ``seed + 10000 + i``. ``run_dir`` receives ``log.csv`` (one row per evaluation,
``LOG_FIELDS``), ``last.pt`` (atomic: agent, optimizers, online buffer, counters, history, RNG)
and ``results.json``: ``{"task", "seed", "method": "rlpd", "metric", "final", "history":
[{"env_steps", "policy"}, ...], ...}``. ``resume=true`` continues ``last.pt`` (a fresh start
when there is none) with the checkpoint's task, data and settings, up to ``total_steps``, and
cuts ``log.csv`` back to the checkpoint's rows, so no env step is taken or logged twice; the
interrupted env episode is marked truncated and a new one is reset with seed ``seed + env_steps``.
SIGTERM/SIGINT stop the run after the current batch's updates with ``last.pt`` written (one
line, exit code 128 + the signal: ``runtime.RunStopped``), so ``resume=true`` loses nothing.
"""

from __future__ import annotations

import csv
import sys
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.distributions.utils import rsample_and_log_prob
from torchrl.objectives import SACLoss, SoftUpdate
from tqdm import tqdm

from torchrl_modip.baselines.sac import (
    TRANSITION_KEYS,
    action_spec,
    make_actor,
    make_qvalue,
    make_replay_buffer,
)
from torchrl_modip.behaviour import (
    EVAL_SEED_OFFSET,
    FRAMES_PER_BATCH,
    _Interval,
    _read_log,
    _seed_everything,
)
from torchrl_modip.cli import boolean, list_of, parse_key_values, run_main
from torchrl_modip.data import DatasetError
from torchrl_modip.data.loaders import check_dataset_matches_env
from torchrl_modip.envs import DatasetKind
from torchrl_modip.runtime import RunStopped, StopSignals
from torchrl_modip.training.checkpoint import (
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_modip.training.config import TaskConfig
from torchrl_modip.training.evaluation import EvalEnvs, evaluate
from torchrl_modip.training.outputs import write_results
from torchrl_modip.training.tasks import load_task_dataset, make_task_env

USAGE = (
    "usage: python -m torchrl_modip.baselines.rlpd task=<task> run_dir=<dir> [dataset=...] "
    "[dataset_kind=minari|d4rl_hdf5|robomimic_hdf5] [dataset_root=...] [total_steps=1000000] "
    "[utd=5] [seed=0] [eval_every=10000] [eval_episodes=N] [max_episode_steps=N] [warmup=5000] "
    "[hidden=[256,256]] [batch_size=256] [num_qvalue_nets=10] [num_min_q=2] "
    "[backup_entropy=true|false] [resume=false] [progress=true] [threads=1]"
)
DATASET_KINDS = typing.get_args(DatasetKind)
LOG_FIELDS = (
    "env_steps",
    "updates",
    "wall_time_s",
    "steps_per_s",
    "eval_metric",
    "eval_return_mean",
    "eval_return_min",
    "eval_return_max",
    "train_return_mean",
    "loss_actor",
    "loss_qvalue",
    "loss_alpha",
    "alpha",
    "entropy",
)


@dataclass(frozen=True)
class RLPDConfig:
    """RLPD's settings (``configs/rlpd_config.py`` over SAC's defaults), but ``utd`` (see the
    module docstring). ``backup_entropy=None`` means: on dense tasks, off on sparse ones."""

    hidden: tuple[int, ...] = (256, 256)
    layer_norm: bool = True
    num_qvalue_nets: int = 10
    num_min_q: int = 2
    utd: int = 5
    batch_size: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    alpha_init: float = 1.0
    backup_entropy: bool | None = None
    warmup: int = 5000

    def check(self) -> None:
        """ValueError naming a setting RLPD cannot run with."""
        if self.batch_size < 2 or self.batch_size % 2:
            raise ValueError(
                f"batch_size must be even (half offline, half online), got {self.batch_size}"
            )
        if not 1 <= self.num_min_q <= self.num_qvalue_nets:
            raise ValueError(
                f"num_min_q must be in [1, num_qvalue_nets={self.num_qvalue_nets}], "
                f"got {self.num_min_q}"
            )
        if self.utd < 1 or self.warmup < 0:
            raise ValueError(f"utd must be >= 1 and warmup >= 0, got {self.utd}, {self.warmup}")


class RLPDLoss(SACLoss):
    """``SACLoss`` with RLPD's reductions: the TD target is the min over ``num_min_q`` target
    nets drawn at random at each call (entropy term only if ``backup_entropy``), and the actor
    maximises the mean over the whole ensemble. Everything else is ``SACLoss``'s."""

    def __init__(self, *args, num_min_q: int = 2, backup_entropy: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.num_min_q, self.backup_entropy = num_min_q, backup_entropy

    def _compute_target_v2(self, tensordict: TensorDictBase) -> torch.Tensor:
        with torch.no_grad():
            next_td = tensordict.get("next").copy()
            with (
                set_exploration_type(ExplorationType.RANDOM),
                self.actor_network_params.to_module(
                    self.actor_network, preserve_module_state=False
                ),
            ):
                action, log_prob = rsample_and_log_prob(self.actor_network.get_dist(next_td))
            next_td.set(self.tensor_keys.action, action)
            subset = torch.randperm(self.num_qvalue_nets)[: self.num_min_q]
            q = self._vmap_qnetworkN0(next_td, self.target_qvalue_network_params[subset])
            value = q.get(self.tensor_keys.state_action_value).min(0)[0]
            if self.backup_entropy:
                value = value - self._alpha * log_prob.reshape(value.shape)
            tensordict = tensordict.clone(False)
            tensordict.set(("next", self.value_estimator.tensor_keys.value), value)
            return self.value_estimator.value_estimate(tensordict).squeeze(-1)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(self.actor_network, preserve_module_state=False),
        ):
            action, log_prob = rsample_and_log_prob(self.actor_network.get_dist(tensordict))
        td_q = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        td_q.set(self.tensor_keys.action, action)
        q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
        mean_q = q.get(self.tensor_keys.state_action_value).mean(0).squeeze(-1)
        return (self._alpha * log_prob - mean_q).mean(), {"log_prob": log_prob.detach()}


class RLPDAgent:
    """Actor (``baselines.make_actor``), LayerNorm critic ensemble, :class:`RLPDLoss`,
    ``SoftUpdate`` and three Adam optimizers. ``actor`` is the acting policy (a ``Collector``
    can take it as is)."""

    def __init__(self, obs_dim: int, action_dim: int, config: RLPDConfig, *, sparse: bool):
        config.check()
        self.obs_dim, self.action_dim, self.config, self.sparse = (
            obs_dim,
            action_dim,
            config,
            sparse,
        )
        self.actor = make_actor(obs_dim, action_dim, hidden=tuple(config.hidden))
        qvalue = make_qvalue(
            obs_dim, action_dim, hidden=tuple(config.hidden), layer_norm=config.layer_norm
        )
        backup = not sparse if config.backup_entropy is None else config.backup_entropy
        self.loss = RLPDLoss(
            self.actor,
            qvalue,
            num_qvalue_nets=config.num_qvalue_nets,
            num_min_q=config.num_min_q,
            backup_entropy=backup,
            loss_function="l2",
            alpha_init=config.alpha_init,
            target_entropy=-action_dim / 2,
            action_spec=action_spec(action_dim),
            delay_qvalue=True,
        )
        self.loss.make_value_estimator(gamma=config.gamma)
        self.target_update = SoftUpdate(self.loss, tau=config.tau)
        params = {
            "actor": self.loss.actor_network_params.values(True, True),
            "qvalue": self.loss.qvalue_network_params.values(True, True),
            "alpha": [self.loss.log_alpha],
        }
        self.optimizers = {
            k: torch.optim.Adam(list(v), lr=config.lr, fused=True) for k, v in params.items()
        }

    def _step(self, loss: torch.Tensor, *names: str) -> None:
        loss.backward()
        for name in names:
            self.optimizers[name].step()
            self.optimizers[name].zero_grad(set_to_none=True)

    def update(self, batches: TensorDictBase) -> TensorDictBase:
        """One env step's worth of learning on ``batches`` ``[utd, B]``: a critic step and a
        target update per minibatch, then actor and temperature on the last one. Returns the
        detached terms (critic loss averaged over the ``utd`` steps), ``alpha``, ``entropy``."""
        critic_losses = []
        for batch in batches.unbind(0):
            loss_q, _ = self.loss.qvalue_v2_loss(batch)
            self._step(loss_q, "qvalue")
            self.target_update.step()
            critic_losses.append(loss_q.detach())
        loss_actor, meta = self.loss.actor_loss(batches[-1])
        loss_alpha = self.loss.alpha_loss(meta["log_prob"]).mean()
        self._step(loss_actor + loss_alpha, "actor", "alpha")
        return TensorDict(
            loss_actor=loss_actor.detach(),
            loss_qvalue=torch.stack(critic_losses).mean(),
            loss_alpha=loss_alpha.detach(),
            alpha=self.loss._alpha,
            entropy=-meta["log_prob"].mean(),
        )

    def state_dict(self) -> dict:
        """Sizes, config, loss (networks, targets, log-alpha) and optimizer states."""
        return {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "sparse": self.sparse,
            "config": asdict(self.config),
            "loss": self.loss.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
        }

    @classmethod
    def from_state_dict(cls, state: dict) -> RLPDAgent:
        config = RLPDConfig(**{**state["config"], "hidden": tuple(state["config"]["hidden"])})
        agent = cls(state["obs_dim"], state["action_dim"], config, sparse=state["sparse"])
        agent.loss.load_state_dict(state["loss"])
        for key, optimizer_state in state["optimizers"].items():
            agent.optimizers[key].load_state_dict(optimizer_state)
        return agent


def make_offline_buffer(offline: TensorDictBase, batch_size: int) -> TensorDictReplayBuffer:
    """The offline transitions (TED keys only) in a uniform TorchRL replay buffer."""
    data = offline.select(*TRANSITION_KEYS)
    buffer = make_replay_buffer(len(data), batch_size)
    buffer.extend(data)
    return buffer


def sample_symmetric(
    offline: TensorDictReplayBuffer, online: TensorDictReplayBuffer, utd: int, batch_size: int
) -> TensorDictBase:
    """``[utd, batch_size]`` minibatches, each ``batch_size / 2`` offline then as many online."""
    half = batch_size // 2
    parts = [buffer.sample(utd * half).reshape(utd, half) for buffer in (offline, online)]
    return torch.cat([part.select(*TRANSITION_KEYS) for part in parts], dim=1)


@dataclass
class Counters:
    """What a checkpoint restores besides networks, optimizers, buffer, history and RNG."""

    env_steps: int = 0
    updates: int = 0  # critic steps
    wall_time_s: float = 0.0
    eval_s: float = 0.0


def default_task(task: str, **overrides) -> TaskConfig:
    """The task's ``TaskConfig`` (its default dataset, loader, episode length and evaluation
    episodes) with the ``overrides`` that are not None; never downloads, never records a
    fallback dataset."""
    if overrides.get("dataset_kind") not in (None, *DATASET_KINDS):
        raise ValueError(
            f"dataset_kind must be one of {DATASET_KINDS}, got {overrides['dataset_kind']!r}"
        )
    given = {k: v for k, v in overrides.items() if v is not None}
    return TaskConfig(name=task, download=False, make_if_missing=False, **given)


def _write_log(path: Path, rows: list[dict], *, append: bool = False) -> None:
    new = not (append and path.is_file())
    with open(path, "w" if new else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_FIELDS)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def _results(task: TaskConfig, seed: int, agent, counters, history, final) -> dict:
    return {
        "task": task.name,
        "dataset": task.dataset,
        "seed": seed,
        "method": "rlpd",
        "metric": "success_rate" if task.sparse else "return",
        "final": final,
        "history": history,
        "env_steps": counters.env_steps,
        "updates": counters.updates,
        "wall_time_s": counters.wall_time_s,
        "eval_s": counters.eval_s,
        "config": asdict(agent.config),
    }


def train_rlpd(
    task: TaskConfig,
    run_dir: str | Path,
    *,
    total_steps: int = 1_000_000,
    seed: int = 0,
    eval_every: int = 10_000,
    config: RLPDConfig = RLPDConfig(),
    resume: bool = False,
    progress: bool = True,
) -> dict | None:
    """Run RLPD on ``task`` up to ``total_steps`` env steps (see the module docstring).

    Returns the content of ``results.json`` (``None`` when a resumed run had nothing left to do).
    Raises ValueError for bad settings or an existing ``last.pt`` without ``resume``, and
    ``DatasetError`` when the offline data is absent, invalid or does not match the env.
    """
    for name, value in (("total_steps", total_steps), ("eval_every", eval_every)):
        if value < 1 or value % FRAMES_PER_BATCH:
            raise ValueError(f"{name} must be a positive multiple of {FRAMES_PER_BATCH}")
    config.check()
    run_dir = Path(run_dir)
    last, log = run_dir / "last.pt", run_dir / "log.csv"
    state = None
    if last.is_file():
        if not resume:
            raise ValueError(f"{last} exists: pass resume=true to continue it, or another run_dir")
        state = load_checkpoint(last)
        if state["task"]["name"] != task.name:
            raise ValueError(f"{last} is a run of task {state['task']['name']}, not {task.name}")
        task, seed = TaskConfig.from_dict(state["task"]), state["seed"]
    eval_env = make_task_env(task, seed=seed + EVAL_SEED_OFFSET)
    eval_envs = EvalEnvs(lambda: make_task_env(task), first=eval_env)  # batched evaluation
    offline_data = load_task_dataset(task)
    check_dataset_matches_env(offline_data, eval_env, name=task.dataset)
    if state is not None:
        agent = RLPDAgent.from_state_dict(state["agent"])
        counters, history = Counters(**state["counters"]), state["history"]
        _write_log(log, _read_log(log, counters.env_steps))
    else:
        _seed_everything(seed)
        obs_dim = eval_env.observation_spec["observation"].shape[-1]
        agent = RLPDAgent(obs_dim, eval_env.action_spec.shape[-1], config, sparse=task.sparse)
        counters, history = Counters(), []
        run_dir.mkdir(parents=True, exist_ok=True)
        _write_log(log, [])
    if counters.env_steps >= total_steps:
        eval_env.close()
        return None
    cfg = agent.config
    half = cfg.utd * cfg.batch_size // 2
    offline = make_offline_buffer(offline_data, half)
    online = make_replay_buffer(total_steps, half)
    if state is not None and state["replay"] is not None:
        replay = state["replay"]
        if not replay["next", "done"][-1].item():  # the interrupted episode ends here
            replay["next", "truncated"][-1] = True
            replay["next", "done"][-1] = True
        online.extend(replay)
    env = make_task_env(task, seed=seed + counters.env_steps)
    if state is not None:
        set_rng_state(state["rng"])
    remaining_warmup = cfg.warmup - counters.env_steps
    collector = Collector(
        env,
        agent.actor,
        frames_per_batch=FRAMES_PER_BATCH,
        total_frames=total_steps - counters.env_steps,
        init_random_frames=remaining_warmup if remaining_warmup > 0 else None,
        auto_register_policy_transforms=False,  # an MLP policy needs no env transform
    )
    interval = _Interval()
    start, last_row = time.perf_counter(), (counters.env_steps, counters.wall_time_s)

    def save() -> None:
        checkpoint = {
            "task": asdict(task),
            "seed": seed,
            "agent": agent.state_dict(),
            "counters": asdict(counters),
            "history": history,
            "rng": rng_state(),
            # A clone: a slice of the storage would pickle its whole preallocated capacity.
            "replay": online[: len(online)].select(*TRANSITION_KEYS).clone()
            if len(online)
            else None,
        }
        save_checkpoint(checkpoint, last)

    def save_mid_interval() -> None:  # after a signal: the next log row spans the resume
        counters.wall_time_s = last_row[1] + time.perf_counter() - start
        save()

    def eval_and_save() -> dict:
        nonlocal start, last_row
        eval_start = time.perf_counter()
        result = evaluate(
            agent.actor,
            eval_envs.get(task.eval_episodes),
            task.eval_episodes,
            sparse=task.sparse,
            max_steps=task.max_episode_steps,
            seed=seed + EVAL_SEED_OFFSET,
        )
        counters.eval_s += time.perf_counter() - eval_start
        counters.wall_time_s = last_row[1] + time.perf_counter() - start
        elapsed = counters.wall_time_s - last_row[1]
        steps_per_s = (counters.env_steps - last_row[0]) / elapsed if elapsed > 0 else 0.0
        start, last_row = time.perf_counter(), (counters.env_steps, counters.wall_time_s)
        row = {
            "env_steps": counters.env_steps,
            "updates": counters.updates,
            "wall_time_s": round(counters.wall_time_s, 1),
            "steps_per_s": round(steps_per_s, 2),
            "eval_metric": result.metric,
            "eval_return_mean": result.return_mean,
            "eval_return_min": min(result.returns),
            "eval_return_max": max(result.returns),
            **interval.row(),
        }
        _write_log(log, [row], append=True)
        history.append({"env_steps": counters.env_steps, "policy": result.metric})
        save()  # before results.json: a finished result is saved
        results = _results(task, seed, agent, counters, history, result.summary())
        write_results(run_dir, results)
        bar.set_postfix(eval=f"{result.metric:.3g}")
        return results

    bar = tqdm(total=total_steps, initial=counters.env_steps, disable=not progress, desc="rlpd")
    results = None
    try:
        with StopSignals() as stop:
            if not history:
                results = eval_and_save()
            for batch in collector:
                batch = batch.reshape(-1).select(*TRANSITION_KEYS)
                online.extend(batch)
                interval.add_steps(batch)
                counters.env_steps += batch.numel()
                bar.update(batch.numel())
                # One round per env step past the warm-up (env step i >= warmup, as RLPD).
                for _ in range(min(batch.numel(), counters.env_steps - cfg.warmup)):
                    batches = sample_symmetric(offline, online, cfg.utd, cfg.batch_size)
                    interval.add_update(agent.update(batches))
                    counters.updates += cfg.utd
                evaluated = counters.env_steps % eval_every == 0
                if evaluated or counters.env_steps >= total_steps:
                    results = eval_and_save()
                if counters.env_steps < total_steps:
                    where = f"env step {counters.env_steps}"
                    stop.check(where, last, None if evaluated else save_mid_interval)
    except RunStopped as stopped:
        print(stopped, file=sys.stderr)
        raise
    finally:
        bar.close()
        collector.shutdown()
        eval_envs.close()
    return results


_ARGS: dict[str, Callable[[str], object]] = {
    "task": str,
    "run_dir": str,
    "dataset": str,
    "dataset_kind": str,
    "dataset_root": str,
    "total_steps": int,
    "utd": int,
    "seed": int,
    "eval_every": int,
    "eval_episodes": int,
    "max_episode_steps": int,
    "warmup": int,
    "hidden": list_of(int),
    "batch_size": int,
    "num_qvalue_nets": int,
    "num_min_q": int,
    "backup_entropy": boolean,
    "resume": boolean,
    "progress": boolean,
    "threads": int,
}
_TASK_KEYS = ("dataset", "dataset_kind", "dataset_root", "eval_episodes", "max_episode_steps")
_CONFIG_KEYS = (
    "utd",
    "warmup",
    "hidden",
    "batch_size",
    "num_qvalue_nets",
    "num_min_q",
    "backup_entropy",
)


def parse_args(argv: Sequence[str]) -> dict[str, object]:
    """``key=value`` arguments -> ``train_rlpd`` keyword arguments (plus ``threads``);
    ValueError names the bad one."""
    kwargs = parse_key_values(argv, _ARGS, ("task", "run_dir"))
    task = default_task(kwargs.pop("task"), **{k: kwargs.pop(k, None) for k in _TASK_KEYS})
    config = {k: kwargs.pop(k) for k in _CONFIG_KEYS if k in kwargs}
    if "hidden" in config:
        config["hidden"] = tuple(config["hidden"])
    kwargs["config"] = RLPDConfig(**config)
    return {"task": task, **kwargs}


def _run(kwargs: dict) -> str:
    torch.set_num_threads(kwargs.pop("threads", 1))
    results = train_rlpd(**kwargs)
    if results is None:
        return f"{kwargs['run_dir']} has reached total_steps already"
    return f"final {results['metric']} {results['final']['metric']:.3f}"


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 when done, 2 with one ``rlpd: error: ...`` line on a usage or data error."""
    return run_main(
        "rlpd",
        argv,
        usage=USAGE,
        doc=__doc__,
        parse=parse_args,
        run=_run,
        errors=(ValueError, FileNotFoundError, DatasetError),
    )


if __name__ == "__main__":
    sys.exit(main())
