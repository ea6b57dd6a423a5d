"""Env steps per second with N envs planned for in one batched planner call.

The trainer's ``online.num_envs = N`` steps N hopper envs in one process (``SerialEnv``) and the
DP-guided planner plans for all of them at once (``[N, obs]`` in, one set of matmuls over
``N x num_samples`` rows). This script runs a TorchRL ``Collector`` exactly as the trainer
builds it, for N = 1, 2, 4, 8, at the ``quick`` or ``paper`` planner budget (networks at the
preset's sizes, untrained: planning cost does not depend on the weights), and reports env steps
per second (wall) and the planner's thread CPU time per env step, with its ratio to N = 1.

    python benchmarks/multi_env.py [--budget quick|paper] [--steps 40] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv

from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training import TrainConfig
from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.setup import make_collect_env

BUDGETS = {  # configs/preset/quick.yaml and config.yaml (paper)
    "quick": {
        "model": {"enc_dim": 128, "mlp_dim": 256},
        "policy": {"emb_dim": 128},
        "planner": {"num_samples": 128, "num_prior_samples": 16, "num_elites": 16, "iterations": 3},
    },
    "paper": {},
}


def measure(cfg: TrainConfig, n_envs: int, steps: int) -> tuple[float, float]:
    """(env steps per second, planner CPU ms per env step) over ``steps`` steps of each env."""
    agent = MODIPAgent(cfg, obs_dim=11, action_dim=3).eval()
    agent.freeze_bc()
    planner = agent.planner(cfg.planner)
    primer = planner.make_primer()
    fns = [lambda i=i: make_collect_env(cfg.task, i, primer) for i in range(n_envs)]
    env = fns[0]() if n_envs == 1 else SerialEnv(n_envs, fns)
    cpu = [0.0]

    def timed_forward(module, args, output):  # planner CPU time, hooks as the trainer's timer
        cpu[0] += time.thread_time() - module._cpu_start

    planner.register_forward_pre_hook(
        lambda module, args: setattr(module, "_cpu_start", time.thread_time())
    )
    planner.register_forward_hook(timed_forward)
    collector = Collector(
        env,
        planner,
        frames_per_batch=n_envs * steps,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    it = iter(collector)
    next(it)  # warm-up batch
    cpu[0] = 0.0
    start = time.perf_counter()
    next(it)
    wall = time.perf_counter() - start
    collector.shutdown()
    return n_envs * steps / wall, 1e3 * cpu[0] / (n_envs * steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budget", choices=BUDGETS, default="quick")
    parser.add_argument("--steps", type=int, default=40, help="env steps per env (measured)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--envs", default="1,2,4,8")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    cfg = TrainConfig.from_dict({**BUDGETS[args.budget], "progress": False})
    rows = [(n, *measure(cfg, n, args.steps)) for n in map(int, args.envs.split(","))]
    print(f"budget={args.budget} threads={args.threads} steps/env={args.steps}")
    print("| envs | env steps/s (wall) | planner CPU ms per env step | vs 1 env |")
    print("|---|---|---|---|")
    for n, sps, ms in rows:
        print(f"| {n} | {sps:.1f} | {ms:.1f} | {ms / rows[0][2]:.2f}x |")


if __name__ == "__main__":
    main()
