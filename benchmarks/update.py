"""Cost of one MODIP online update, and where it goes: today's path against the previous one.

One online update (``MODIPTrainer._online_update``: a replay sample, then ``MODIPAgent.update``)
is a world-model + critic step (Eq. (3): forward, backward, clipping, Adam, EMA) followed by a
DP distillation step (Eq. (5): the denoising loss on the replay's chunks and on chunks sampled
from the frozen BC policy). This
script builds a real trainer (hopper env, a random-policy dataset recorded here, the online part
filled with the same data) at the ``quick`` or ``paper`` sizes and times, in interleaved rounds
in one process:

- ``full``: ``_online_update()`` (buffer sample included);
- ``model``: the world-model + critic step alone, ``policy``: the DP step alone, ``reg sample``:
  drawing the regulariser's chunks from the frozen BC policy (part of ``policy``).

Variants: ``now`` (the library as it is: multi-tensor Adam, our Mish), ``before``
(per-tensor Adam and ATen's Mish, the path before this benchmark existed) and ``stored``
(``now`` with ``online.reg_targets=stored``: the regulariser's chunks drawn once per stored
step, so the update does not sample the frozen BC policy). Thread CPU time is
reported beside wall time: on a shared VM a preempted process loses wall time, not CPU time.

    python benchmarks/update.py [--size quick|paper] [--threads 1] [--rounds 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch import nn

from torchrl_modip.collect import collect
from torchrl_modip.data import DatasetError, load_minari
from torchrl_modip.nn import Mish
from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training import MODIPTrainer, TrainConfig
from torchrl_modip.training.update import REG_TARGET_KEY

SIZES = {  # the presets' network and batch sizes (configs/preset/*.yaml, config.yaml)
    "quick": {"model": {"enc_dim": 128, "mlp_dim": 256}, "policy": {"emb_dim": 128}, "bs": 128},
    "paper": {"model": {"enc_dim": 256, "mlp_dim": 512}, "policy": {"emb_dim": 256}, "bs": 256},
}


def load_dataset(root: str):
    """The benchmark's hopper dataset (100 random-policy episodes), recorded on first use."""
    dataset_id = "bench/hopper/random-v0"
    try:
        return load_minari(dataset_id, root=root)
    except DatasetError:  # first run: record it
        collect("hopper", dataset_id, 100, root=root, seed=0)
        return load_minari(dataset_id, root=root)


VARIANTS = ("now", "before", "stored")


def make_trainer(size: str, dataset, run_dir: str, variant: str) -> MODIPTrainer:
    s = SIZES[size]
    cfg = TrainConfig.from_dict(
        {
            "model": s["model"],
            "policy": s["policy"],
            "optim": {"batch_size": s["bs"], "precision": "float32"},
            "planner": {"precision": "float32", "compile": False},
            "online": {"reg_targets": "stored" if variant == "stored" else "fresh"},
            "progress": False,
            "logger": "none",
        }
    )
    trainer = MODIPTrainer(cfg, dataset=dataset, run_dir=run_dir)
    trainer.agent.freeze_bc()
    updater = trainer.agent.updater
    updater.build_distill_loss(0)
    trainer._prepare_reg_targets()
    online = dataset[: 5 * s["bs"]].clone()  # online part: beta(t) of the run
    if variant == "stored":
        online.set(REG_TARGET_KEY, updater.reg_targets(online))
    trainer.buffer.extend(online)
    if variant == "before":
        for module in trainer.agent.modules():
            for name, child in module.named_children():
                if isinstance(child, Mish):
                    setattr(module, name, nn.Mish())
        lr = cfg.optim.lr
        updater.model_optim = torch.optim.Adam(updater.model_params, lr=lr)
        updater.policy_optim = torch.optim.Adam(updater.policy_params, lr=lr)
    return trainer


def timed(fn) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.thread_time()
    fn()
    return time.perf_counter() - wall, time.thread_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", choices=SIZES, default="paper")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--root", default="/tmp/modip_update_bench")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    dataset = load_dataset(args.root)
    trainers = {
        name: make_trainer(args.size, dataset, f"{args.root}/run_{name}", name) for name in VARIANTS
    }
    results: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for _ in range(args.rounds):
        for name, tr in trainers.items():
            batch = tr.buffer.sample(tr.state.updates)
            first = batch[:, 0]
            bc_latent = tr.agent.bc_encoder(first["observation"])
            parts = {
                "full": tr._online_update,
                "model": lambda up=tr.agent.updater, b=batch: up.update_model(b),
                "policy": lambda up=tr.agent.updater, b=batch: up.policy_update(b, up.distill_loss),
                "reg sample": lambda up=tr.agent.updater, z=bc_latent: (
                    up.distill_loss.reg_policy.sample_chunks(z, 1)
                ),
            }
            if name == "stored":
                del parts["reg sample"]
            for part, fn in parts.items():
                results.setdefault((name, part), []).append(timed(fn))

    skip = min(3, args.rounds - 1)  # warm-up rounds
    print(f"size={args.size} threads={args.threads} rounds={args.rounds} (median after warm-up)")
    print("cpu ms (wall ms); the ratios are of cpu times")
    print("| part | now | before | before/now | stored | now/stored |")
    print("|---|---|---|---|---|---|")
    for part in ("full", "model", "policy", "reg sample"):
        cpu, cells = {}, {}
        for name in VARIANTS:
            values = results.get((name, part), [])[skip:]
            if not values:  # a stored-target update samples nothing
                cells[name] = "—"
                continue
            wall = 1e3 * statistics.median(v[0] for v in values)
            cpu[name] = 1e3 * statistics.median(v[1] for v in values)
            cells[name] = f"{cpu[name]:.1f} ({wall:.1f})"
        stored = f"{cpu['now'] / cpu['stored']:.2f}x" if "stored" in cpu else "—"
        print(
            f"| {part} | {cells['now']} | {cells['before']} | {cpu['before'] / cpu['now']:.2f}x | "
            f"{cells['stored']} | {stored} |"
        )


if __name__ == "__main__":
    main()
