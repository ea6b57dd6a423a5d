"""Evaluate a saved MODIP agent.

    python -m torchrl_modip.evaluate checkpoint=<path> [episodes=N] [mode=planner|policy|bc]
        [seed=0] [device=cpu] [max_steps=<task's>] [ema=true] [draws=1] [num_envs=<run's>]
        [planner.<setting>=<value> ...]

``mode=planner`` (default) acts with the DP-guided planner, ``policy`` with the fine-tuned
diffusion policy alone, ``bc`` with the frozen behaviour-cloned policy; all repeatable (the same
arguments give the same numbers; the DP acts with a sample, it has no mode), on the checkpoint's
task (its env settings from the saved config). ``num_envs=N`` runs N episodes at a time, one
policy call per step on their stack (default: the run's ``eval.num_envs``, all episodes at once
up to ``training.evaluation.MAX_EVAL_ENVS``); ``num_envs=1`` runs them one after another with
torch seeded per episode, as every evaluation did before batched evaluation. With
``policy.ema_decay > 0`` the DP acts (alone and as the planner's prior) with its EMA, as in the
run; ``ema=false`` acts with its trained weights instead. ``draws=n`` (modes ``policy`` and
``bc``, a diffusion policy) executes the mean of ``n`` sampled chunks at each step instead of
one sample: the DP's counterpart of a Gaussian policy's deterministic ``tanh(μ)``, for comparing
the two priors on one footing.
``planner.<setting>=<value>`` replaces one of the saved planner settings (``PlannerConfig``),
e.g. ``planner.num_prior_samples=128 planner.terminal=none`` to see how the planner ranks its
prior's candidates alone. Prints one JSON line: the mean return (dense tasks) or success rate
(sparse tasks), the per-episode values, the number of envs and the planner settings replaced.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence

from torchrl_modip.cli import boolean, parse_with_planner, positive_int, run_main
from torchrl_modip.modules import get_chunk_policy
from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training import evaluate, load_agent, make_task_env
from torchrl_modip.training.evaluation import EvalEnvs

USAGE = (
    "usage: python -m torchrl_modip.evaluate checkpoint=<path> [episodes=N] "
    "[mode=planner|policy|bc] [seed=0] [device=cpu] [max_steps=N] [ema=true|false] [draws=1] "
    "[num_envs=N]"
)
_MODES = ("planner", "policy", "bc")


def _mode(value: str) -> str:
    if value not in _MODES:
        raise ValueError(f"expected one of {', '.join(_MODES)}, got {value!r}")
    return value


_ARGS: dict[str, Callable[[str], object]] = {
    "checkpoint": str,
    "episodes": positive_int,
    "mode": _mode,
    "seed": int,
    "device": str,
    "max_steps": positive_int,
    "ema": boolean,
    "draws": positive_int,
    "num_envs": positive_int,
}


def parse_args(argv: Sequence[str]) -> dict[str, object]:
    """``key=value`` arguments -> keyword arguments; ValueError names the bad one."""
    return parse_with_planner(argv, _ARGS, ("checkpoint",))


def run(
    checkpoint: str,
    *,
    episodes: int | None = None,
    mode: str = "planner",
    seed: int = 0,
    device: str = "cpu",
    max_steps: int | None = None,
    ema: bool = True,
    draws: int = 1,
    num_envs: int | None = None,
    planner: Mapping[str, object] | None = None,
) -> dict:
    """Evaluate the agent of ``checkpoint``, with the saved planner settings that ``planner``
    names replaced (``{"planner.terminal": "none"}``); returns the JSON-ready summary, with
    those settings as the planner was built with them."""
    agent, cfg = load_agent(checkpoint, device, ema=ema)
    cfg = cfg.replace(**(planner or {}))  # a ConfigError names a bad setting or value
    if mode == "planner":
        policy = agent.planner(cfg.planner, exploration_std=0.0)
    else:
        policy = agent.policy(bc=mode == "bc")
    if draws > 1:
        chunk_policy = get_chunk_policy(policy)
        if mode == "planner" or not hasattr(chunk_policy, "deterministic_draws"):
            raise ValueError(
                f"draws={draws} applies to a diffusion policy read alone (mode=policy or bc); "
                f"this is mode={mode} with a {type(chunk_policy).__name__}"
            )
        chunk_policy.deterministic_draws = draws
    primer = agent.planner(cfg.planner).make_primer()
    envs = EvalEnvs(
        lambda: make_task_env(cfg.task, seed=seed, device="cpu", primer=primer),
        num_envs or cfg.eval.num_envs,
    )
    episodes = episodes or cfg.eval.episodes or cfg.task.eval_episodes
    result = evaluate(
        policy,
        envs.get(episodes),
        episodes,
        sparse=cfg.task.sparse,
        max_steps=max_steps or cfg.task.max_episode_steps,
        seed=seed,
        progress=True,
        desc=f"eval {mode}",
    )
    summary = {"checkpoint": str(checkpoint), "task": cfg.task.name, "mode": mode}
    summary["num_envs"] = len(envs.envs)
    envs.close()
    if draws > 1:
        summary["draws"] = draws
    if agent.ema_decay > 0:
        summary["ema"] = agent.actor_ema is not None
    replaced = {key: getattr(cfg.planner, key.split(".", 1)[1]) for key in planner or {}}
    return {**summary, "planner": replaced, **result.summary()}


def _run(kwargs: dict) -> dict:
    keep_freed_memory()  # the planner's buffers are not page-faulted on every plan
    return run(**kwargs)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main("evaluate", argv, usage=USAGE, doc=__doc__, parse=parse_args, run=_run)


if __name__ == "__main__":
    sys.exit(main())
