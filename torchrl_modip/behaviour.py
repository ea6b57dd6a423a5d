"""Train a SAC behaviour policy, keeping a snapshot each time it first reaches a return level.

    python -m torchrl_modip.behaviour task=<dense task> run_dir=<dir> [total_steps=1000000]
        [seed=0] [thresholds=[1000,1500,...]] [eval_every=10000] [eval_episodes=10]
        [warmup=10000] [hidden=[256,256]] [batch_size=256] [resume=false] [threads=1]

Why: D4RL's MuJoCo datasets are defined by one online agent seen at several moments: ``medium``
is a policy at about a third of the expert's return, ``medium-replay`` that agent's replay buffer
up to the medium snapshot, ``expert`` the fully trained policy. Without network the project makes
them itself: this trains SAC (``torchrl_modip.baselines.SACAgent``: a TorchRL ``Collector`` on
``envs.make_env(task)``, uniform random actions for the first ``warmup`` steps, then one update
per env step on ``batch_size`` transitions drawn uniformly from every step so far), and
``python -m torchrl_modip.collect policy=sac:<run_dir>/return_<t>.pt`` records a dataset with a
snapshot.

Every ``eval_every`` env steps (and at the last step) the deterministic policy (``tanh(loc)``)
plays ``eval_episodes`` episodes with reset seeds ``seed + 10000 + i``, always the same ones, and
``run_dir`` receives:

- ``log.csv``: one row per evaluation (``LOG_FIELDS``): env steps, updates, wall time, env steps
  per second since the previous row, evaluation return mean/min/max, the mean return of the
  training episodes that ended since the previous row, and the mean SAC losses, alpha and
  entropy over the updates since the previous row.
- ``return_<t>.pt`` for each threshold ``t`` the first time the evaluation's mean return is at
  least ``t``: the agent (no optimizers, no buffer), the evaluation, and ``replay_count``, the
  number of transitions collected until then. The buffer holds every step in order (its
  capacity is ``total_steps``), so that agent's replay buffer up to this snapshot, D4RL's
  medium-replay, is ``replay[:replay_count]`` of any later ``last.pt``
  (``training.recording.replay_transitions``): the buffer is stored once, not per threshold.
- ``last.pt``, written after the threshold files: the agent with its optimizers, the replay
  buffer (``"replay"``, in write order), counters, the thresholds crossed and the RNG states.

All files are written atomically (``training.checkpoint.save_checkpoint``). ``resume=true``
continues from ``last.pt`` (a fresh start when there is none) with the checkpoint's task, seed
and SAC settings, up to ``total_steps`` (which may be larger than before), and cuts ``log.csv``
back to the checkpoint's rows, so no env step is taken or logged twice. An interrupted env
episode is not resumed (a MuJoCo state is not checkpointed): its last stored transition is marked
truncated and collection starts a new episode, reset with seed ``seed + env_steps``.
SIGTERM/SIGINT stop the run after the current batch's updates with ``last.pt`` written (one
line, exit code 128 + the signal: ``runtime.RunStopped``), so ``resume=true`` loses nothing.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from torchrl.collectors import Collector
from tqdm import tqdm

from torchrl_modip.baselines import TRANSITION_KEYS, SACAgent, SACConfig, make_replay_buffer
from torchrl_modip.baselines.online import (
    EVAL_SEED_OFFSET,
    FRAMES_PER_BATCH,
    Interval,
    check_steps,
    mark_interrupted,
    read_log,
    run_collection,
    run_training,
    seed_everything,
    write_log,
)
from torchrl_modip.cli import boolean, list_of, parse_key_values, run_main
from torchrl_modip.envs import make_env, task_info
from torchrl_modip.training.checkpoint import (
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_modip.training.evaluation import EvalEnvs, EvalResult, evaluate

USAGE = (
    "usage: python -m torchrl_modip.behaviour task=<dense task> run_dir=<dir> "
    "[total_steps=1000000] [seed=0] [thresholds=[1000,1500]] [eval_every=10000] "
    "[eval_episodes=10] [warmup=10000] [hidden=[256,256]] [batch_size=256] [resume=false] "
    "[threads=1]"
)
LOG_FIELDS = (
    "env_steps",
    "updates",
    "wall_time_s",
    "steps_per_s",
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


@dataclass
class Counters:
    """What a checkpoint restores besides networks, optimizers, buffer and RNG."""

    env_steps: int = 0
    updates: int = 0
    wall_time_s: float = 0.0
    crossed: list[float] = field(default_factory=list)


def threshold_path(run_dir: str | Path, threshold: float) -> Path:
    """Where the snapshot for ``threshold`` goes: ``return_1500.pt``, ``return_-1e+09.pt``."""
    return Path(run_dir) / f"return_{threshold:g}.pt"


def train_behaviour(
    task: str,
    run_dir: str | Path,
    *,
    total_steps: int = 1_000_000,
    seed: int = 0,
    thresholds: Sequence[float] = (),
    eval_every: int = 10_000,
    eval_episodes: int = 10,
    warmup: int = 10_000,
    sac: SACConfig | None = None,
    resume: bool = False,
    progress: bool = True,
) -> EvalResult | None:
    """Train SAC on ``task`` up to ``total_steps`` env steps (see the module docstring), with
    ``sac`` (default ``SACConfig()``; a resumed run keeps its checkpoint's).

    Returns the last evaluation (``None`` when a resumed run had nothing left to do). Raises
    ValueError for a sparse or unknown task, step counts that are not multiples of
    ``FRAMES_PER_BATCH``, or an existing ``last.pt`` without ``resume=True``.
    """
    info = task_info(task)
    if info.sparse:
        raise ValueError(f"task {task} is sparse; behaviour policies are trained on dense tasks")
    check_steps(total_steps=total_steps, eval_every=eval_every)
    run_dir = Path(run_dir)
    last, log = run_dir / "last.pt", run_dir / "log.csv"
    run_dir.mkdir(parents=True, exist_ok=True)
    state = None
    if last.is_file():
        if not resume:
            raise ValueError(f"{last} exists: pass resume=true to continue it, or another run_dir")
        state = load_checkpoint(last)
        if state["task"] != task:
            raise ValueError(f"{last} is a run of task {state['task']}, not {task}")
        seed, agent = state["seed"], SACAgent.from_state_dict(state["agent"])
        counters = Counters(**state["counters"])
        write_log(log, read_log(log, counters.env_steps), LOG_FIELDS)
    else:
        seed_everything(seed)
        probe = make_env(task)
        obs_dim = probe.observation_spec["observation"].shape[-1]
        agent = SACAgent(obs_dim, probe.action_spec.shape[-1], sac or SACConfig())
        probe.close()
        counters = Counters()
    if counters.env_steps >= total_steps:
        return None

    buffer = make_replay_buffer(total_steps, agent.config.batch_size)
    if state is not None and len(state["replay"]):
        buffer.extend(mark_interrupted(state["replay"]))
    env = make_env(task, seed=seed + counters.env_steps)
    eval_env = EvalEnvs(lambda: make_env(task))  # batched evaluation
    if state is not None:
        set_rng_state(state["rng"])
    remaining_warmup = warmup - counters.env_steps
    collector = Collector(
        env,
        agent.actor,
        frames_per_batch=FRAMES_PER_BATCH,
        total_frames=total_steps - counters.env_steps,
        init_random_frames=remaining_warmup if remaining_warmup > 0 else None,
        auto_register_policy_transforms=False,  # an MLP policy needs no env transform
    )
    interval, result = Interval(), None
    start = time.perf_counter()
    last_row = (counters.env_steps, counters.wall_time_s)

    def save_mid_interval() -> None:  # after a signal: the next log row spans the resume
        counters.wall_time_s = last_row[1] + time.perf_counter() - start
        _save(run_dir, task, seed, agent, counters, (), result, buffer)

    def eval_and_save() -> EvalResult:
        nonlocal start, last_row, result
        result = evaluate(
            agent.actor,
            eval_env.get(eval_episodes),
            eval_episodes,
            sparse=False,
            max_steps=info.max_episode_steps,
            seed=seed + EVAL_SEED_OFFSET,
        )
        counters.wall_time_s = last_row[1] + time.perf_counter() - start
        start, steps_per_s = time.perf_counter(), 0.0
        if counters.wall_time_s > last_row[1]:
            steps_per_s = (counters.env_steps - last_row[0]) / (counters.wall_time_s - last_row[1])
        last_row = (counters.env_steps, counters.wall_time_s)
        row = {
            "env_steps": counters.env_steps,
            "updates": counters.updates,
            "wall_time_s": round(counters.wall_time_s, 1),
            "steps_per_s": round(steps_per_s, 2),
            "eval_return_mean": result.return_mean,
            "eval_return_min": min(result.returns),
            "eval_return_max": max(result.returns),
            **interval.row(),
        }
        write_log(log, [row], LOG_FIELDS, append=True)
        _save(run_dir, task, seed, agent, counters, thresholds, result, buffer)
        bar.set_postfix(eval=f"{result.return_mean:.0f}")
        return result

    def learn(steps: int) -> None:  # UTD 1 past the warm-up
        if counters.env_steps >= warmup:
            for _ in range(steps):
                interval.add_update(agent.update(buffer.sample()))
                counters.updates += 1

    bar = tqdm(total=total_steps, initial=counters.env_steps, disable=not progress, desc=task)
    run_collection(
        collector,
        buffer,
        counters=counters,
        interval=interval,
        learn=learn,
        eval_and_save=eval_and_save,
        save_mid_interval=save_mid_interval,
        eval_first=False,
        eval_every=eval_every,
        total_steps=total_steps,
        last=run_dir / "last.pt",
        bar=bar,
        eval_env=eval_env,
    )
    return result


def _save(run_dir, task, seed, agent, counters, thresholds, result, buffer) -> None:
    """Threshold snapshots first, then ``last.pt``: a crash in between re-crosses on resume.
    ``result`` is the last evaluation (``None`` when a resumed run stops before its first)."""
    summary = None if result is None else result.summary()
    for threshold in thresholds:
        if threshold not in counters.crossed and result.return_mean >= threshold:
            snapshot = {
                "task": task,
                "seed": seed,
                "agent": agent.state_dict(optimizers=False),
                "counters": asdict(counters),
                "replay_count": len(buffer),
                "eval": summary,
            }
            save_checkpoint(snapshot, threshold_path(run_dir, threshold))
            counters.crossed.append(threshold)
    state = {
        "task": task,
        "seed": seed,
        "agent": agent.state_dict(),
        "counters": asdict(counters),
        "rng": rng_state(),
        # A clone: a slice of the storage would pickle its whole preallocated capacity.
        "replay": buffer[: len(buffer)].select(*TRANSITION_KEYS).clone(),
        "eval": summary,
    }
    save_checkpoint(state, run_dir / "last.pt")


_ARGS: dict[str, Callable[[str], object]] = {
    "task": str,
    "run_dir": str,
    "total_steps": int,
    "seed": int,
    "thresholds": list_of(float),
    "eval_every": int,
    "eval_episodes": int,
    "warmup": int,
    "hidden": list_of(int),
    "batch_size": int,
    "resume": boolean,
    "threads": int,
}


def parse_args(argv: Sequence[str]) -> dict[str, object]:
    """``key=value`` arguments -> ``train_behaviour`` keyword arguments (``hidden`` and
    ``batch_size`` go into ``sac``); ValueError names the bad one."""
    kwargs = parse_key_values(argv, _ARGS, ("task", "run_dir"))
    sac = {k: kwargs.pop(k) for k in ("hidden", "batch_size") if k in kwargs}
    if "hidden" in sac:
        sac["hidden"] = tuple(sac["hidden"])
    kwargs["sac"] = SACConfig(**sac)
    return kwargs


def _run(kwargs: dict) -> str:
    return run_training(
        train_behaviour, kwargs, lambda result: f"last evaluation return {result.return_mean:.1f}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: exit 0 when done, 2 with one ``behaviour: error: ...`` line on a usage error."""
    return run_main("behaviour", argv, usage=USAGE, doc=__doc__, parse=parse_args, run=_run)


if __name__ == "__main__":
    sys.exit(main())
