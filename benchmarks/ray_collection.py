"""Collection through Ray (``online.collector=ray``) against the in-process collector.

Builds the trainer's :class:`~torchrl_modip.training.collection.OnlineCollector` for hopper at the
``quick`` or ``paper`` planner budget (untrained networks at the preset's sizes: planning cost
does not depend on the weights) and, after a warm-up batch, times ``--rounds`` rounds of one
batch plus one weight sync (``sync(version)``, as the trainer does after each update round):

- ``sync, 1 env`` and ``sync, N envs`` (one process, N envs planned for in one batched call);
- ``ray, N actors`` (a local Ray started by the collector, one actor per env, weights sent to
  every actor each round).

Reports env steps per second (wall, batch and sync together), the weight sync's wall ms per
round, and, for Ray, the seconds from building the collector to its first sync (starting Ray,
the actors and the torch.distributed group the weights travel on).

    python benchmarks/ray_collection.py [--budget quick|paper] [--envs 2] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import torch
from multi_env import BUDGETS  # benchmarks/, the script's directory

from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training import TrainConfig
from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.setup import make_collect_env


def measure(cfg: TrainConfig, kind: str, n_envs: int, steps: int, rounds: int) -> dict:
    agent = MODIPAgent(cfg, obs_dim=11, action_dim=3).eval()
    agent.freeze_bc()
    planner = agent.planner(cfg.planner)
    primer = planner.make_primer()
    env_fns = [partial(make_collect_env, cfg.task, i, primer) for i in range(n_envs)]
    start = time.perf_counter()
    collector = OnlineCollector(
        kind,
        env_fns,
        planner,
        frames_per_batch=n_envs * steps,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    collector.sync(0)
    startup = time.perf_counter() - start
    walls, syncs = [], []
    try:
        batches = iter(collector)
        next(batches)  # warm-up
        for i in range(rounds):
            start = time.perf_counter()
            next(batches)
            mid = time.perf_counter()
            collector.sync(i + 1)
            walls.append(time.perf_counter() - start)
            syncs.append(time.perf_counter() - mid)
    finally:
        collector.shutdown()
    wall = statistics.median(walls)
    return dict(
        steps_per_s=n_envs * steps / wall, sync_ms=1e3 * statistics.median(syncs), startup=startup
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budget", choices=BUDGETS, default="quick")
    parser.add_argument("--envs", type=int, default=2, help="N: envs (sync) and actors (ray)")
    parser.add_argument("--steps", type=int, default=40, help="env steps per env per batch")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    cfg = TrainConfig.from_dict({**BUDGETS[args.budget], "progress": False})
    n = args.envs
    variants = [("sync", 1), ("sync", n), ("ray", n)]
    rows = [(kind, k, measure(cfg, kind, k, args.steps, args.rounds)) for kind, k in variants]
    print(f"budget={args.budget} threads={args.threads} steps/env/batch={args.steps}")
    print("| collector | env steps/s (wall) | weight sync ms per round | start-up s |")
    print("|---|---|---|---|")
    for kind, k, r in rows:
        what = f"{kind}, {k} {'actors' if kind == 'ray' else 'env' + 's' * (k > 1)}"
        print(f"| {what} | {r['steps_per_s']:.1f} | {r['sync_ms']:.1f} | {r['startup']:.1f} |")


if __name__ == "__main__":
    main()
