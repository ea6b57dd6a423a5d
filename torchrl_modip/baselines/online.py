"""The online loop of the baselines (RLPD, DSRL, PA-RL) and the pieces the behaviour trainer
shares with it: one ``Collector`` on the task's env, the offline data in one TorchRL replay
buffer and every online transition in another, a learner called once per env step past its
warm-up, MODIP's evaluation, ``log.csv``, ``last.pt`` and ``results.json``.

What a learner is (:class:`Learner`): the object that owns the networks, with ``method`` (the
results' name), ``config`` (a dataclass, recorded in ``results.json``), ``warmup`` and
``random_warmup`` (the first ``warmup`` env steps take no update and, when ``random_warmup``,
uniform random actions from the env's action spec), ``updates_per_step`` (what ``updates``
counts per env step), ``policy`` (the collector's) and ``eval_policy``, ``loss_names`` (its
columns in ``log.csv``), ``prepare_env(env)`` (DSRL puts its noise-to-action transform there),
``learn(offline, online)`` (one env step's worth of updates; returns the detached losses),
``results()`` (extra ``results.json`` entries) and ``state_dict()``; its class has
``from_state_dict(state)``.

The run (:func:`train_online`): every ``eval_every`` env steps, at step 0 and at the last step,
``eval_episodes`` deterministic episodes reset with seeds ``seed + 10000 + i``. ``run_dir``
receives ``log.csv`` (one row per evaluation), ``last.pt`` (atomic: learner, online buffer,
counters, history, RNG) and ``results.json``: ``{"task", "seed", "method", "metric", "final",
"history": [{"env_steps", "policy"}, ...], ...}``. ``resume=true`` continues ``last.pt`` (a
fresh start when there is none) with the checkpoint's task, data and settings, up to
``total_steps``, and cuts ``log.csv`` back to the checkpoint's rows, so no env step is taken or
logged twice; the interrupted env episode is marked truncated and a new one is reset with seed
``seed + env_steps``. SIGTERM/SIGINT stop the run after the current batch's updates with
``last.pt`` written (one line, exit code 128 + the signal: ``runtime.RunStopped``), so
``resume=true`` loses nothing.
"""

from __future__ import annotations

import csv
import random
import sys
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from tqdm import tqdm

from torchrl_modip.baselines.sac import TRANSITION_KEYS, make_replay_buffer
from torchrl_modip.cli import boolean, parse_key_values, run_main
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

FRAMES_PER_BATCH = 10  # env steps per collector batch, then as many learner calls
EVAL_SEED_OFFSET = 10_000  # evaluation episodes never share reset seeds with training ones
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
)
# The key=value arguments every baseline entry point takes (``TASK_KEYS`` go into the task).
COMMON_USAGE = (
    "task=<task> run_dir=<dir> [dataset=...] [dataset_kind=minari|d4rl_hdf5|robomimic_hdf5] "
    "[dataset_root=...] [total_steps=1000000] [seed=0] [eval_every=10000] [eval_episodes=N] "
    "[max_episode_steps=N] [resume=false] [progress=true] [threads=1]"
)
TASK_KEYS = ("dataset", "dataset_kind", "dataset_root", "eval_episodes", "max_episode_steps")
COMMON_ARGS: dict[str, Callable[[str], object]] = {
    "task": str,
    "run_dir": str,
    "dataset": str,
    "dataset_kind": str,
    "dataset_root": str,
    "total_steps": int,
    "seed": int,
    "eval_every": int,
    "eval_episodes": int,
    "max_episode_steps": int,
    "resume": boolean,
    "progress": boolean,
    "threads": int,
}


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and Python's ``random``."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


class Interval:
    """Losses and training-episode returns accumulated between two log rows."""

    def __init__(self):
        self.losses: TensorDictBase | None = None
        self.updates = 0
        self.returns: list[float] = []
        self.episode_return = 0.0

    def add_update(self, losses: TensorDictBase) -> None:
        self.losses = losses if self.losses is None else self.losses + losses
        self.updates += 1

    def add_steps(self, batch: TensorDictBase) -> None:
        rewards = batch["next", "reward"].reshape(-1).tolist()
        for reward, done in zip(rewards, batch["next", "done"].reshape(-1).tolist()):
            self.episode_return += reward
            if done:
                self.returns.append(self.episode_return)
                self.episode_return = 0.0

    def row(self) -> dict:
        """The losses and training-return part of a log row; starts the next interval."""
        means = {} if self.losses is None else (self.losses / self.updates).to_dict()
        row = {k: float(v) for k, v in means.items()}
        row["train_return_mean"] = float(np.mean(self.returns)) if self.returns else ""
        self.losses, self.updates, self.returns = None, 0, []
        return row


def read_log(path: Path, env_steps: int) -> list[dict]:
    """The rows of ``log.csv`` up to ``env_steps`` (none when there is no file)."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [row for row in csv.DictReader(f) if int(row["env_steps"]) <= env_steps]


def write_log(path: Path, rows: list[dict], fields: Sequence[str], *, append=False) -> None:
    """Write ``rows`` (a header first unless appending to an existing file)."""
    new = not (append and path.is_file())
    with open(path, "w" if new else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields))
        if new:
            writer.writeheader()
        writer.writerows(rows)


def mark_interrupted(replay: TensorDictBase) -> TensorDictBase:
    """A checkpoint's replay with its last episode ended (truncated) where it was cut."""
    if not replay["next", "done"][-1].item():
        replay["next", "truncated"][-1] = True
        replay["next", "done"][-1] = True
    return replay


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


def make_offline_buffer(offline: TensorDictBase, batch_size: int | None) -> TensorDictReplayBuffer:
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


class Learner(Protocol):
    """What :func:`train_online` drives (module docstring)."""

    method: str
    config: typing.Any
    warmup: int
    random_warmup: bool
    updates_per_step: int
    loss_names: tuple[str, ...]
    policy: typing.Any
    eval_policy: typing.Any

    def prepare_env(self, env: EnvBase) -> EnvBase: ...

    def learn(
        self, offline: TensorDictReplayBuffer, online: TensorDictReplayBuffer
    ) -> TensorDictBase: ...

    def results(self) -> dict: ...

    def state_dict(self) -> dict: ...


@dataclass
class Counters:
    """What a checkpoint restores besides the learner, buffer, history and RNG."""

    env_steps: int = 0
    updates: int = 0
    wall_time_s: float = 0.0
    eval_s: float = 0.0


def check_steps(**counts: int) -> None:
    """ValueError unless each count is a positive multiple of ``FRAMES_PER_BATCH``."""
    for name, value in counts.items():
        if value < 1 or value % FRAMES_PER_BATCH:
            raise ValueError(f"{name} must be a positive multiple of {FRAMES_PER_BATCH}")


def train_online(
    task: TaskConfig,
    run_dir: str | Path,
    *,
    build: Callable[[int, int, TaskConfig], Learner],
    restore: Callable[[dict], Learner],
    total_steps: int = 1_000_000,
    seed: int = 0,
    eval_every: int = 10_000,
    resume: bool = False,
    progress: bool = True,
) -> dict | None:
    """Run the learner ``build(obs_dim, action_dim, task)`` makes (``restore(state)`` on resume)
    on ``task`` up to ``total_steps`` env steps (module docstring).

    Returns the content of ``results.json`` (``None`` when a resumed run had nothing left to do).
    Raises ValueError for bad settings or an existing ``last.pt`` without ``resume``, and
    ``DatasetError`` when the offline data is absent, invalid or does not match the env.
    """
    check_steps(total_steps=total_steps, eval_every=eval_every)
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
    offline_data = load_task_dataset(task)
    check_dataset_matches_env(offline_data, eval_env, name=task.dataset)
    if state is not None:
        learner = restore(state["agent"])
        counters, history = Counters(**state["counters"]), state["history"]
    else:
        seed_everything(seed)
        obs_dim = eval_env.observation_spec["observation"].shape[-1]
        learner = build(obs_dim, eval_env.action_spec.shape[-1], task)
        counters, history = Counters(), []
        run_dir.mkdir(parents=True, exist_ok=True)
    fields = (*LOG_FIELDS, *learner.loss_names)
    write_log(log, read_log(log, counters.env_steps), fields)
    eval_env = learner.prepare_env(eval_env)
    if counters.env_steps >= total_steps:
        eval_env.close()
        return None
    # batched evaluation: more envs, each prepared as the first, when an evaluation needs them
    eval_envs = EvalEnvs(lambda: learner.prepare_env(make_task_env(task)), first=eval_env)
    # no default batch size: each learner samples the sizes it needs
    offline = make_offline_buffer(offline_data, None)
    online = make_replay_buffer(total_steps, None)
    if state is not None and state["replay"] is not None:
        online.extend(mark_interrupted(state["replay"]))
    env = learner.prepare_env(make_task_env(task, seed=seed + counters.env_steps))
    if state is not None:
        set_rng_state(state["rng"])
    remaining_warmup = learner.warmup - counters.env_steps
    collector = Collector(
        env,
        learner.policy,
        frames_per_batch=FRAMES_PER_BATCH,
        total_frames=total_steps - counters.env_steps,
        init_random_frames=remaining_warmup
        if learner.random_warmup and remaining_warmup > 0
        else None,
        auto_register_policy_transforms=False,  # the policies here need no env transform
    )
    interval = Interval()
    start, last_row = time.perf_counter(), (counters.env_steps, counters.wall_time_s)

    def save() -> None:
        checkpoint = {
            "task": asdict(task),
            "seed": seed,
            "agent": learner.state_dict(),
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
            learner.eval_policy,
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
        write_log(log, [row], fields, append=True)
        history.append({"env_steps": counters.env_steps, "policy": result.metric})
        save()  # before results.json: a finished result is saved
        results = {
            "task": task.name,
            "dataset": task.dataset,
            "seed": seed,
            "method": learner.method,
            "metric": "success_rate" if task.sparse else "return",
            "final": result.summary(),
            "history": history,
            **asdict(counters),
            "config": asdict(learner.config),
            **learner.results(),
        }
        write_results(run_dir, results)
        bar.set_postfix(eval=f"{result.metric:.3g}")
        return results

    def learn(steps: int) -> None:  # one learner call per env step past the warm-up
        for _ in range(min(steps, counters.env_steps - learner.warmup)):
            interval.add_update(learner.learn(offline, online))
            counters.updates += learner.updates_per_step

    bar = tqdm(
        total=total_steps, initial=counters.env_steps, disable=not progress, desc=learner.method
    )
    return run_collection(
        collector,
        online,
        counters=counters,
        interval=interval,
        learn=learn,
        eval_and_save=eval_and_save,
        save_mid_interval=save_mid_interval,
        eval_first=not history,
        eval_every=eval_every,
        total_steps=total_steps,
        last=last,
        bar=bar,
        eval_env=eval_envs,
    )


def run_collection(
    collector: Collector,
    buffer: TensorDictReplayBuffer,
    *,
    counters,
    interval: Interval,
    learn: Callable[[int], None],
    eval_and_save: Callable[[], object],
    save_mid_interval: Callable[[], None],
    eval_first: bool,
    eval_every: int,
    total_steps: int,
    last: Path,
    bar: tqdm,
    eval_env: EnvBase | EvalEnvs,
):
    """The collection loop of :func:`train_online` and of the behaviour trainer: each batch's
    transitions into ``buffer``, ``learn(new steps)``, ``eval_and_save()`` every ``eval_every``
    env steps and at ``total_steps`` (and first, with ``eval_first``); after SIGTERM/SIGINT it
    stops at the batch boundary with ``last`` written (``save_mid_interval`` between
    evaluations). ``counters`` has ``env_steps``. Returns the last ``eval_and_save()`` result
    (None without one); closes ``bar``, ``collector`` and ``eval_env``."""
    result = None
    try:
        with StopSignals() as stop:
            if eval_first:
                result = eval_and_save()
            for batch in collector:
                batch = batch.reshape(-1).select(*TRANSITION_KEYS)
                buffer.extend(batch)
                interval.add_steps(batch)
                counters.env_steps += batch.numel()
                bar.update(batch.numel())
                learn(batch.numel())
                evaluated = counters.env_steps % eval_every == 0
                if evaluated or counters.env_steps >= total_steps:
                    result = eval_and_save()
                if counters.env_steps < total_steps:
                    where = f"env step {counters.env_steps}"
                    stop.check(where, last, None if evaluated else save_mid_interval)
    except RunStopped as stopped:
        print(stopped, file=sys.stderr)
        raise
    finally:
        bar.close()
        collector.shutdown()
        eval_env.close()
    return result


def parse_baseline_args(
    argv: Sequence[str],
    config_args: dict[str, Callable[[str], object]],
    make_config: Callable[[dict], object],
) -> dict[str, object]:
    """``key=value`` arguments -> keyword arguments of a baseline's train function: ``task``
    (a ``TaskConfig``), ``config`` (``make_config`` of the ``config_args`` given), the rest of
    :data:`COMMON_ARGS` as they are (``threads`` too); ValueError names the bad one."""
    kwargs = parse_key_values(argv, {**COMMON_ARGS, **config_args}, ("task", "run_dir"))
    task = default_task(kwargs.pop("task"), **{k: kwargs.pop(k, None) for k in TASK_KEYS})
    config = make_config({k: kwargs.pop(k) for k in config_args if k in kwargs})
    return {"task": task, "config": config, **kwargs}


def baseline_main(
    prog: str,
    argv: Sequence[str] | None,
    *,
    usage: str,
    doc: str,
    config_args: dict[str, Callable[[str], object]],
    make_config: Callable[[dict], object],
    train: Callable[..., dict | None],
) -> int:
    """A baseline's CLI: exit 0 when done (``<prog>: final <metric> <value>``), 2 with one
    ``<prog>: error: ...`` line on a usage or data error."""

    def summary(results: dict) -> str:
        return f"final {results['metric']} {results['final']['metric']:.3f}"

    return run_main(
        prog,
        argv,
        usage=usage,
        doc=doc,
        parse=lambda args: parse_baseline_args(args, config_args, make_config),
        run=lambda kwargs: run_training(train, kwargs, summary),
        errors=(ValueError, FileNotFoundError, DatasetError),
    )


def run_training(train: Callable, kwargs: dict, summary: Callable[[object], str]) -> str:
    """``train(**kwargs)`` on ``kwargs.pop("threads", 1)`` threads; its one-line outcome
    (``summary`` of its result, or that a resumed run had nothing left to do)."""
    torch.set_num_threads(kwargs.pop("threads", 1))
    result = train(**kwargs)
    if result is None:
        return f"{kwargs['run_dir']} has reached total_steps already"
    return summary(result)
