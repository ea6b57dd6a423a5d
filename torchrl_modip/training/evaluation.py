"""Deterministic evaluation of a policy on its own env instances.

Dense tasks report the mean episode return; sparse tasks (kitchen, robosuite) the success rate,
an episode counting as a success if any of its steps has ``("next", "success")`` set (the env's
all-subtasks-done flag), falling back to a positive reward where an env has no success key.
Evaluation runs under a forked RNG so that it never shifts the training run's random stream.

Batched evaluation (``eval.num_envs``): the episodes of one evaluation run together on N env
instances, with one policy call per step on the ``[n, obs]`` stack of the envs still running;
the planner and the actors take a batch, so a step costs about one call instead of N. An env
whose episode ends starts the next episode not yet run, reset with that episode's seed, and its
warm-start plan (``planner_mean``, carried by each env's primer) is zeroed by that reset; an env
with no episode left drops out of the stack. One env (``num_envs=1``) runs the episodes one after
another as a single env always did, torch seeded per episode.

:class:`RunEvaluator` is a MODIP training run's use of it: the policy alone, the frozen BC policy
or the planner, on the run's eval envs with the run's seeds and episode count.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import EnvBase
from tqdm import tqdm

from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.config import TrainConfig
from torchrl_modip.training.factories import EVAL_SEED_OFFSET
from torchrl_modip.training.timing import Timer

# Envs stepped together by default: all of an evaluation's episodes, up to this many (a
# robosuite env holds about 105 MB, so 16 hold about 1.7 GB; a MuJoCo env under 1 MB).
MAX_EVAL_ENVS = 16


@dataclass(frozen=True)
class EvalResult:
    """Per-episode returns and successes; ``metric`` is what tables report for the task."""

    returns: tuple[float, ...]
    successes: tuple[bool, ...]
    lengths: tuple[int, ...]
    sparse: bool

    @property
    def return_mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def return_std(self) -> float:
        return float(np.std(self.returns))

    @property
    def success_rate(self) -> float | None:
        """Fraction of successful episodes; ``None`` on dense tasks (no success notion)."""
        return float(np.mean(self.successes)) if self.sparse else None

    @property
    def metric(self) -> float:
        return self.success_rate if self.sparse else self.return_mean

    def summary(self) -> dict:
        """JSON-ready numbers (aggregates and per-episode values)."""
        return {
            "metric": self.metric,
            "metric_name": "success_rate" if self.sparse else "return",
            "return_mean": self.return_mean,
            "return_std": self.return_std,
            "success_rate": self.success_rate,
            "episode_length_mean": float(np.mean(self.lengths)),
            "returns": list(self.returns),
            "lengths": list(self.lengths),
            **({"successes": list(self.successes)} if self.sparse else {}),
        }


def eval_num_envs(num_envs: int | None, episodes: int) -> int:
    """Envs one evaluation of ``episodes`` steps together: ``num_envs`` (``None``: all of them,
    up to :data:`MAX_EVAL_ENVS`), never more than the episodes."""
    if num_envs is not None and num_envs < 1:
        raise ValueError(f"num_envs must be >= 1 (or None for all episodes), got {num_envs}")
    return min(episodes, num_envs or MAX_EVAL_ENVS)


class EvalEnvs:
    """The env instances of batched evaluation: ``first`` and more built by ``make_env()`` when
    an evaluation needs them (:meth:`get`), kept for the next evaluations."""

    def __init__(
        self,
        make_env: Callable[[], EnvBase],
        num_envs: int | None = None,
        *,
        first: EnvBase | None = None,
    ):
        eval_num_envs(num_envs, 1)  # a bad num_envs fails here, before any evaluation
        self.make_env, self.num_envs = make_env, num_envs
        self.envs: list[EnvBase] = [] if first is None else [first]

    def get(self, episodes: int) -> list[EnvBase]:
        """The envs an evaluation of ``episodes`` episodes runs on."""
        n = eval_num_envs(self.num_envs, episodes)
        self.envs += [self.make_env() for _ in range(n - len(self.envs))]
        return self.envs[:n]

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []


@dataclass
class _Episode:
    """One running episode of batched evaluation: its index, env, current state and rewards."""

    index: int
    env: EnvBase
    state: TensorDictBase
    rewards: list[torch.Tensor]
    successes: list[torch.Tensor]


def _compiles_per_shape(policy: Callable) -> bool:
    """Whether ``policy`` holds a planner compiled for fixed batch sizes (``compile=True``): the
    stack then keeps its size (finished envs' rows planned and ignored) instead of shrinking,
    which would compile it again for every size."""
    modules = policy.modules() if isinstance(policy, torch.nn.Module) else ()
    return any(getattr(module, "_compile", False) for module in modules)


@torch.no_grad()
def evaluate(
    policy: Callable,
    env: EnvBase | Sequence[EnvBase],
    episodes: int,
    *,
    sparse: bool,
    max_steps: int,
    seed: int = 0,
    progress: bool = False,
    desc: str = "eval",
) -> EvalResult:
    """Run ``episodes`` deterministic episodes of ``policy`` on ``env`` (batch size ``[]``), or
    on a list of such envs together (:class:`EvalEnvs`, module docstring).

    Episode ``i`` resets its env with seed ``seed + i``. Repeatability: on one env, torch's RNG
    (the planner's Gaussian samples and the DP's noise) is seeded with ``seed + i`` before
    episode ``i``, so each episode is repeatable alone; on N envs it is seeded once with
    ``seed`` at the start, so a call is repeatable with the same ``seed``, ``episodes`` and
    number of envs (the random numbers an episode draws depend on which episodes run beside
    it; a deterministic policy gives the same episodes on any number of envs).
    """
    envs = [env] if isinstance(env, EnvBase) else list(env)[:episodes]
    if not envs:
        raise ValueError("evaluate got an empty list of envs: pass an env or EvalEnvs.get(...)")
    bar = tqdm(total=episodes, desc=desc, disable=not progress, leave=False)
    with torch.random.fork_rng(), set_interaction_type(InteractionType.DETERMINISTIC):
        run = _run_sequential if len(envs) == 1 else _run_batched
        returns, successes, lengths = run(policy, envs, episodes, max_steps, seed, bar)
    bar.close()
    return EvalResult(tuple(returns), tuple(successes), tuple(lengths), sparse)


def _episode_success(reward: torch.Tensor, success: torch.Tensor | None) -> bool:
    return bool((reward > 0).any() if success is None else success.any())


def _run_sequential(policy, envs, episodes, max_steps, seed, bar):
    (env,) = envs
    returns, successes, lengths = [], [], []
    for i in range(episodes):
        torch.manual_seed(seed + i)
        env.set_seed(seed + i)
        rollout = env.rollout(max_steps, policy, break_when_any_done=True, auto_reset=True)
        reward = rollout.get(("next", "reward"))
        returns.append(float(reward.sum()))
        successes.append(_episode_success(reward, rollout.get(("next", "success"), None)))
        lengths.append(int(rollout.numel()))
        bar.update()
        bar.set_postfix(ret=f"{returns[-1]:.1f}")
    return returns, successes, lengths


def _run_batched(policy, envs, episodes, max_steps, seed, bar):
    torch.manual_seed(seed)
    pending = iter(range(episodes))
    returns, successes, lengths = [0.0] * episodes, [False] * episodes, [0] * episodes

    def start(env: EnvBase) -> _Episode | None:
        i = next(pending, None)
        if i is None:
            return None
        env.set_seed(seed + i)
        return _Episode(i, env, env.reset(), [], [])

    running = [start(env) for env in envs]  # envs[:episodes]: every one gets an episode
    # The policy's input is what a reset writes (observation, flags, primers): a stepped
    # state also holds the policy's own outputs, which a fresh reset beside it lacks.
    keys = list(running[0].state.keys(True, True))
    fixed_size = _compiles_per_shape(policy)
    idle: list[TensorDictBase] = []  # rows of finished envs that keep a compiled stack's size
    while running:
        batch = torch.stack([ep.state.select(*keys) for ep in running] + idle)
        batch.update(policy(batch))
        still = []
        rows = batch.unbind(0)
        for row, ep in zip(rows, running):
            state = ep.env.step(row)
            step = state.get("next")
            ep.rewards.append(step.get("reward"))
            success = step.get("success", None)
            if success is not None:
                ep.successes.append(success)
            done = any(step.get(key).any() for key in ep.env.done_keys)
            if not done and len(ep.rewards) < max_steps:
                ep.state = ep.env.step_mdp(state)
                still.append(ep)
                continue
            reward = torch.stack(ep.rewards)
            returns[ep.index] = float(reward.sum())
            successes[ep.index] = _episode_success(
                reward, torch.stack(ep.successes) if ep.successes else None
            )
            lengths[ep.index] = len(ep.rewards)
            bar.update()
            bar.set_postfix(ret=f"{returns[ep.index]:.1f}")
            nxt = start(ep.env)
            if nxt is not None:
                still.append(nxt)
            elif fixed_size:
                idle.append(row.select(*keys))
        running = still
    return returns, successes, lengths


class RunEvaluator:
    """The evaluations of one training run: ``evaluator(mode)`` runs the policy alone
    (``"policy"``; the frozen BC policy with ``bc=True``) or ``planner`` (``"planner"``) on
    ``envs``, deterministic, seeded ``cfg.seed + EVAL_SEED_OFFSET``, timed as ``eval_s``; the
    agent is back in train mode afterwards."""

    def __init__(
        self, cfg: TrainConfig, agent: MODIPAgent, planner: Callable, envs: EvalEnvs, timer: Timer
    ):
        self.cfg, self.agent, self.planner, self.envs, self.timer = cfg, agent, planner, envs, timer

    def __call__(self, mode: str, *, bc: bool = False) -> EvalResult:
        cfg = self.cfg
        policy = self.planner if mode == "planner" else self.agent.policy(bc=bc)
        name = "bc" if bc else mode
        episodes = cfg.eval.episodes or cfg.task.eval_episodes
        self.agent.eval()
        try:
            with self.timer("eval_s"):
                return evaluate(
                    policy,
                    self.envs.get(episodes),
                    episodes,
                    sparse=cfg.task.sparse,
                    max_steps=cfg.task.max_episode_steps,
                    seed=cfg.seed + EVAL_SEED_OFFSET,
                    progress=cfg.progress,
                    desc=f"eval {name}",
                )
        finally:
            self.agent.train()

    def every_mode(self) -> tuple[dict, dict[str, float]]:
        """Each of ``eval.modes`` once: ``({mode: summary}, {scalar name: value})``."""
        summaries, metrics = {}, {}
        for mode in self.cfg.eval.modes:
            result = self(mode)
            summaries[mode] = result.summary()
            metrics[f"{mode}_metric"] = result.metric
            metrics[f"{mode}_return"] = result.return_mean
            if self.cfg.task.sparse:
                metrics[f"{mode}_success_rate"] = result.success_rate
        return summaries, metrics
