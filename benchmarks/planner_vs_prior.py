"""Does the planner act at least as well as the DP that guides it? Paired, at one checkpoint.

    python benchmarks/planner_vs_prior.py checkpoint=<path> [episodes=20] [seed=60000]
        [variants=<name>,...] [num_envs=<all>] [out=<file.json>]

Evaluates the DP alone and the planner under several selection settings (``VARIANTS``) on the
same reset seeds ``seed + i`` (torch seeded the same way per episode), and prints, per variant,
its mean return (or success rate) and the paired difference to the DP alone with its standard
error over episodes. Used at online step 0 (a run's model stage and BC, ``online.total_steps=0``)
to check that selection cannot fall below the prior before any fine-tuning, and at the end of a
run to read the planner against its own fine-tuned DP. ``out`` keeps every per-episode number.
Episodes run together (``num_envs``, default all: one policy call per step), so a result is
repeatable per call, as ``training.evaluate`` says.
The step-0 readings in docs/results.md use reset seeds 60000 + i; recipe=competent's selection
was chosen on them, so a final table of a run with that recipe reads another range.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch

from torchrl_modip.cli import positive_int, run_checkpoint_main
from torchrl_modip.training import evaluate, load_agent, make_task_env
from torchrl_modip.training.evaluation import EvalEnvs

# name -> planner settings replaced (the checkpoint's own settings otherwise)
VARIANTS: dict[str, dict[str, object]] = {
    # the checkpoint's planner (recipe=competent: App. A's elite mean, tau = 0.01 on raw returns)
    "saved": {},
    # one elite executed, drawn by its weight, weights on the state's score spread (TD-MPC2's 0.5)
    "sample_norm": {"planner.readout": "sample", "planner.score_norm": True,
                    "planner.temperature": 0.5},
    # ... acting with the prior's draw where the V heads' disagreement covers the top's margin
    "sample_norm_fallback": {"planner.readout": "sample", "planner.score_norm": True,
                             "planner.temperature": 0.5, "planner.prior_fallback": 1.0},
    # ... and a terminal that subtracts twice the heads' half-range
    "sample_norm_fallback_pess2": {"planner.readout": "sample", "planner.score_norm": True,
                                   "planner.temperature": 0.5, "planner.prior_fallback": 1.0,
                                   "planner.pessimism": 2.0},
    # the checkpoint's planner, and sample_norm, ignoring a termination head
    "saved_no_termination": {"planner.termination": False},
    "sample_norm_no_termination": {"planner.readout": "sample", "planner.score_norm": True,
                                   "planner.temperature": 0.5, "planner.termination": False},
    # sample_norm among 4 DP draws instead of 16: a smaller winner's curse, less choice
    "sample_norm_n4": {"planner.readout": "sample", "planner.score_norm": True,
                       "planner.temperature": 0.5, "planner.num_samples": 4,
                       "planner.num_prior_samples": 4, "planner.num_elites": 4},
    # sample_norm scoring with the predicted rewards only (no terminal V), and with H = 1
    "sample_norm_rewards_only": {"planner.readout": "sample", "planner.score_norm": True,
                                 "planner.temperature": 0.5, "planner.terminal": "none"},
    "sample_norm_h1": {"planner.readout": "sample", "planner.score_norm": True,
                       "planner.temperature": 0.5, "planner.horizon": 1},
    # the terminal V_β (the data's behaviour value; a run with model.behaviour_value=true): with
    # the checkpoint's elite mean, and with sample_norm's selection
    "behaviour": {"planner.terminal": "behaviour_value"},
    "behaviour_sample_norm": {"planner.readout": "sample", "planner.score_norm": True,
                              "planner.temperature": 0.5, "planner.terminal": "behaviour_value"},
    # every proposal an elite with uniform weights, their mean executed: the DP's mean action,
    # with no score at all (what averaging alone does)
    "uniform_mean": {"planner.readout": "mean", "planner.temperature": 1e-9,
                     "planner.num_elites": "num_samples"},
    # every proposal an elite, uniform weights, one executed: the DP alone by construction
    "uniform_draw": {"planner.readout": "sample", "planner.temperature": 1e-9,
                     "planner.num_elites": "num_samples"},
}  # fmt: skip

USAGE = (
    "usage: python benchmarks/planner_vs_prior.py checkpoint=<path> [episodes=20] "
    "[seed=60000] [variants=<name>,...] [num_envs=<all>] [out=<file.json>]"
)


def _variants(value: str) -> list[str]:
    names = [v for v in value.split(",") if v]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        raise ValueError(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    return names


_ARGS = {
    "checkpoint": str,
    "episodes": positive_int,
    "seed": int,
    "variants": _variants,
    "out": str,
    "num_envs": positive_int,
}


def run(
    checkpoint: str,
    *,
    episodes: int = 20,
    seed: int = 60_000,
    variants: list[str] | None = None,
    out: str | None = None,
    num_envs: int | None = None,
    planner: dict | None = None,
) -> dict:
    agent, cfg = load_agent(checkpoint, "cpu")
    cfg = cfg.replace(**(planner or {}))
    envs = {}  # per planner horizon: the primer carries a warm start of H steps

    def env_for(planner_cfg):
        if planner_cfg.horizon not in envs:
            primer = agent.planner(planner_cfg).make_primer()
            make = EvalEnvs(lambda: make_task_env(cfg.task, seed=seed, primer=primer), num_envs)
            envs[planner_cfg.horizon] = make.get(episodes)  # one policy call per step
        return envs[planner_cfg.horizon]

    env = env_for(cfg.planner)
    task = dict(sparse=cfg.task.sparse, max_steps=cfg.task.max_episode_steps, seed=seed)
    results, rows = {}, []
    start = time.perf_counter()
    dp = evaluate(agent.policy(), env, episodes, **task, progress=True, desc="DP alone")
    results["dp"] = dp.summary()
    base = np.asarray(dp.successes if cfg.task.sparse else dp.returns, dtype=float)
    rows.append(("DP alone", base.mean(), float("nan"), float("nan"), float("nan")))
    for name in variants or list(VARIANTS):
        settings = dict(VARIANTS[name])
        if settings.get("planner.num_elites") == "num_samples":
            settings["planner.num_elites"] = cfg.planner.num_samples
        planner_cfg = cfg.replace(**settings).planner
        policy = agent.planner(planner_cfg, exploration_std=0.0)
        res = evaluate(policy, env_for(planner_cfg), episodes, **task, progress=True, desc=name)
        x = np.asarray(res.successes if cfg.task.sparse else res.returns, dtype=float)
        diff = x - base
        rate = float(policy.prior_fallback_count) / max(int(policy.plan_count), 1)
        results[name] = {"settings": settings, "prior_fallback_rate": rate, **res.summary()}
        se = diff.std(ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else float("nan")
        rows.append((name, x.mean(), diff.mean(), se, rate))
    report = {
        "checkpoint": str(checkpoint),
        "task": cfg.task.name,
        "episodes": episodes,
        "seed": seed,
        "num_envs": len(env),
        "planner": planner or {},
        "wall_s": time.perf_counter() - start,
        "results": results,
    }
    metric = "success" if cfg.task.sparse else "return"
    print(f"| {cfg.task.name}, {episodes} episodes | {metric} | vs DP alone (paired) | fallback |")
    print("|---|---|---|---|")
    for name, mean, d, se, rate in rows:
        paired = "—" if np.isnan(d) else f"{d:+.1f} ± {se:.1f}"
        fallback = "—" if np.isnan(rate) else f"{rate:.2f}"
        print(f"| {name} | {mean:.1f} | {paired} | {fallback} |")
    if out:
        with open(out, "w") as f:
            json.dump(report, f, indent=1)
    return report


def main(argv=None) -> int:
    torch.set_num_threads(1)
    return run_checkpoint_main(
        "planner_vs_prior", argv, usage=USAGE, doc=__doc__, types=_ARGS, run=run
    )


if __name__ == "__main__":
    sys.exit(main())
