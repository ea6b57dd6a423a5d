"""Wall time of one evaluation step, sequential (``eval.num_envs=1``) vs batched (all episodes).

One evaluation step is what the trainer does at each ``eval.every``: ``--episodes`` episodes of
the DP alone (mode ``policy``) and as many of the DP-guided planner (mode ``planner``), on the
task's env with the planner's primer. The agent is built at the ``quick`` preset's sizes,
untrained (the cost of a policy call does not depend on the weights; episode lengths do, so
``--max-steps`` bounds them: an untrained hopper falls within tens of steps, an untrained Lift
arm never lifts and runs to the cap). Both variants run in the same process, interleaved round
by round so that they share the machine's load; the table gives the median over rounds of each
mode's wall time and the process's CPU time (what it computed, robust to waiting for a core on
a shared machine), of which the policy calls' (the rest is the envs' steps and resets and the
loop's own work), and batched / sequential of both.

    python benchmarks/evaluation.py [--tasks hopper,lift] [--episodes 10] [--max-steps 100]
        [--rounds 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
from collections.abc import Callable

import torch

from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.train import compose
from torchrl_modip.training import TrainConfig, make_task_env
from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.evaluation import EvalEnvs, evaluate

MODES = ("policy", "planner")
VARIANTS = ("sequential", "batched")


class _Timed:
    """A policy that adds the CPU time of its calls to ``seconds``."""

    def __init__(self, policy: Callable):
        self.policy, self.seconds = policy, 0.0

    def __call__(self, tensordict):
        start = time.process_time()
        out = self.policy(tensordict)
        self.seconds += time.process_time() - start
        return out


def _setup(task: str) -> tuple[TrainConfig, dict[str, Callable], EvalEnvs]:
    cfg = TrainConfig.from_dict(compose([f"task={task}", "preset=quick", "progress=false"]))
    probe = make_task_env(cfg.task)
    obs_dim = probe.observation_spec["observation"].shape[-1]
    agent = MODIPAgent(cfg, obs_dim, probe.action_spec.shape[-1]).eval()
    agent.freeze_bc()
    probe.close()
    planner = agent.planner(cfg.planner, exploration_std=0.0)
    policies = {"policy": agent.policy(), "planner": planner}
    envs = EvalEnvs(lambda: make_task_env(cfg.task, primer=planner.make_primer()))
    return cfg, policies, envs


def measure(task: str, episodes: int, max_steps: int, rounds: int) -> dict:
    """Per (variant, mode): (wall, CPU, policy CPU) seconds of each round."""
    cfg, policies, envs = _setup(task)
    variants = dict(zip(VARIANTS, (envs.get(episodes)[:1], envs.get(episodes))))
    times = {(v, m): [] for v in variants for m in MODES}
    steps = min(max_steps, cfg.task.max_episode_steps)
    for (_, env_list), mode in itertools.product(variants.items(), MODES):  # warm-up
        evaluate(policies[mode], env_list, len(env_list), sparse=cfg.task.sparse, max_steps=2)
    for _ in range(rounds):
        for variant, env_list in variants.items():
            for mode in MODES:
                policy = _Timed(policies[mode])
                start, cpu = time.perf_counter(), time.process_time()
                evaluate(policy, env_list, episodes, sparse=cfg.task.sparse, max_steps=steps)
                wall, cpu = time.perf_counter() - start, time.process_time() - cpu
                times[variant, mode].append((wall, cpu, policy.seconds))
    envs.close()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="hopper,lift")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=100, help="cap on episode length")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    print(
        f"threads={args.threads} episodes={args.episodes} per mode, max_steps={args.max_steps}, "
        f"rounds={args.rounds} (medians), quick preset sizes, untrained"
    )
    print(
        "| task | mode | sequential: wall s, CPU s (policy) | batched: wall s, CPU s (policy) "
        "| batched / sequential: wall, CPU |"
    )
    print("|---|---|---|---|---|")
    for task in args.tasks.split(","):
        times = measure(task, args.episodes, args.max_steps, args.rounds)
        med = {key: [statistics.median(c) for c in zip(*rows)] for key, rows in times.items()}
        med.update(
            {(v, "both"): [sum(c) for c in zip(*(med[v, m] for m in MODES))] for v in VARIANTS}
        )
        for mode in (*MODES, "both"):
            cells = " | ".join("{:.1f}, {:.1f} ({:.1f})".format(*med[v, mode]) for v in VARIANTS)
            (wall, cpu, _), (wall_b, cpu_b, _) = (med[v, mode] for v in VARIANTS)
            name = "both: one evaluation step" if mode == "both" else mode
            print(f"| {task} | {name} | {cells} | {wall_b / wall:.2f}x, {cpu_b / cpu:.2f}x |")


if __name__ == "__main__":
    main()
