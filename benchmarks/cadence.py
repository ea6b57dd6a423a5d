"""What a finer update cadence costs: the online loop's own work per env step.

``online.frames_per_batch`` env steps are collected between two update rounds (TD-MPC2 updates
after every step: 1; the default: 10, once 250 in the quick preset and 1000 in the paper one).
A smaller batch means more collector iterations, buffer writes and weight syncs per env step. This
script runs the trainer's :class:`~torchrl_modip.training.collection.OnlineCollector` on hopper with
a uniform random policy (so neither planning nor updates are in the figure) and stores each batch in
an :class:`~torchrl_modip.data.OfflineOnlineBuffer` as the trainer does, in interleaved rounds, and
reports the median thread CPU time per env step of collection + storage + sync. Compare it with
the planner's time per env step (``benchmarks/multi_env.py``: tens of ms) and an update's
(``benchmarks/update.py``).

    python benchmarks/cadence.py [--steps 500] [--rounds 5] [--batches 1,10,50,250]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict.nn import TensorDictModule

from torchrl_modip.data import OfflineOnlineBuffer
from torchrl_modip.envs import make_env
from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training.collection import OnlineCollector


def _random_actions(observation: torch.Tensor) -> torch.Tensor:
    return torch.rand(*observation.shape[:-1], 3) * 2 - 1


def _offline_data(steps: int = 2000):
    """Offline part of the buffer: random hopper episodes (its content does not matter here)."""
    env = make_env("hopper", seed=0)
    data = env.rollout(steps, break_when_any_done=False)
    done = data.get(("next", "done")).long().squeeze(-1)
    data.set("episode", done.cumsum(0) - done)  # a done step still belongs to its episode
    return data


def measure(frames_per_batch: int, steps: int, offline) -> float:
    """Thread CPU ms per env step of ``steps`` steps: collect, store, sync."""
    policy = TensorDictModule(_random_actions, ["observation"], ["action"])
    collector = OnlineCollector(
        "sync",
        [lambda: make_env("hopper", seed=1)],
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        auto_register_policy_transforms=False,
    )
    buffer = OfflineOnlineBuffer(
        offline, online_capacity=10_000, slice_len=4, batch_size=128, chunk_len=4
    )
    batches = iter(collector)
    start, done = time.thread_time(), 0
    while done < steps:
        batch = next(batches)
        buffer.extend(batch)
        collector.sync(done)
        done += batch.numel()
    cpu = time.thread_time() - start
    collector.shutdown()
    return 1e3 * cpu / done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=500, help="env steps per measurement")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batches", default="1,10,50,250")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    sizes = [int(b) for b in args.batches.split(",")]
    offline = _offline_data()
    times: dict[int, list[float]] = {size: [] for size in sizes}
    for _ in range(args.rounds):  # interleaved: machine noise hits every size alike
        for size in sizes:
            times[size].append(measure(size, args.steps, offline))
    base = statistics.median(times[sizes[-1]])
    print(f"threads={args.threads} steps={args.steps} rounds={args.rounds} (median thread CPU)")
    print(f"| frames_per_batch | loop ms per env step | vs {sizes[-1]} |")
    print("|---|---|---|")
    for size in sizes:
        ms = statistics.median(times[size])
        print(f"| {size} | {ms:.2f} | {ms / base:.2f}x |")


if __name__ == "__main__":
    main()
