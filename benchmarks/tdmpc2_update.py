"""One MODIP online update against TD-MPC2's own ``_update`` at matched sizes, on CPU.

TD-MPC2 (https://github.com/nicklashansen/tdmpc2) is not vendored: ``--tdmpc2`` names its
``tdmpc2/`` source folder (the one holding ``tdmpc2.py``, ``common/`` and ``config.yaml``), e.g.

    git clone https://github.com/nicklashansen/tdmpc2 <dir>
    OMP_NUM_THREADS=1 python benchmarks/tdmpc2_update.py --tdmpc2 <dir>/tdmpc2

Both run eager float32 on CPU, 1 thread by default, interleaved round by round in one process
(the order alternates between rounds), timed with thread CPU time (robust to a loaded machine;
wall time is printed beside it). Matched sizes: latent 50, encoder 256, MLPs 512, 2 Q heads,
batch 256, horizon 4, SimNorm groups of 5 (MODIP's; TD-MPC2's default 8 does not divide 50).

- MODIP: the real trainer of ``benchmarks/update.py`` at ``paper`` sizes (its builders are
  reused): ``full`` is ``MODIPTrainer._online_update()`` (replay sample, world model + critic
  step, DP distillation step with the frozen-BC regulariser's samples); ``no sample`` is the same
  two steps on an already drawn batch, which is what TD-MPC2's ``_update`` times.
- TD-MPC2: ``TDMPC2._update(obs, action, reward, terminated)`` on random tensors of the replay's
  shapes, its config built from its own ``config.yaml`` with the overrides below (what its
  ``parse_cfg`` computes, without Hydra), ``compile=False``. ``--episodic`` adds the variant
  with its termination head (hopper terminates; TD-MPC2's default config is not episodic).

TD-MPC2 hard-codes ``cuda:0`` and ``Adam(capturable=True)``, which a CPU build cannot run; the
benchmark patches both at run time without touching its files: while the agent is built, the
``torch`` its two modules see maps ``torch.device(...)`` to the CPU (their only uses of
``cuda:0`` on this path), and the optimizers' param groups get ``capturable=False`` before the
first step (Adam's default CPU path; CUDA's capturable kernels do the same arithmetic).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
from pathlib import Path

import torch
from update import load_dataset, make_trainer, timed  # benchmarks/update.py, this script's folder

from torchrl_modip.runtime import keep_freed_memory

H, B, OBS, ACT = 4, 256, 11, 3  # horizon, batch, hopper's observation and action sizes
OVERRIDES = {  # matched to MODIP's paper sizes (configs/config.yaml); the rest: TD-MPC2's config
    "task": "hopper",
    "obs": "state",
    "compile": False,
    "multitask": False,
    "task_dim": 0,
    "tasks": ["hopper"],
    "obs_shape": {"state": [OBS]},
    "action_dim": ACT,
    "episode_length": 1000,
    "latent_dim": 50,
    "enc_dim": 256,
    "mlp_dim": 512,
    "num_enc_layers": 2,
    "num_q": 2,
    "simnorm_dim": 5,
    "horizon": H,
    "batch_size": B,
}


class _TorchOnCpu:
    """``torch`` as TD-MPC2's modules see it while its agent is built: devices are the CPU."""

    def __getattr__(self, name):
        return getattr(torch, name)

    @staticmethod
    def device(*args, **kwargs) -> torch.device:
        return torch.device("cpu")


@contextlib.contextmanager
def _patched(*patches):
    """Set ``(module, name, value)`` attributes for the block, then restore them."""
    saved = [(module, name, getattr(module, name)) for module, name, _ in patches]
    for module, name, value in patches:
        setattr(module, name, value)
    try:
        yield
    finally:
        for module, name, value in saved:
            setattr(module, name, value)


def _stays_on_cpu(world_model_cls):
    """TD-MPC2's ``WorldModel`` whose ``.to(device)`` only re-links its Q copies (``init``).

    Its ensembles keep a template module on the meta device, which ``nn.Module.to`` refuses to
    move on torch 2.13; the model is built on the CPU already, so nothing has to move."""

    class WorldModel(world_model_cls):
        def to(self, *args, **kwargs):
            self.init()
            return self

    return WorldModel


def make_tdmpc2(source: str, episodic: bool):
    """TD-MPC2's agent from its source folder, on CPU, eager float32, matched sizes."""
    if source not in sys.path:
        sys.path.append(source)  # it imports ``common`` and ``tdmpc2`` as top-level modules
    import common.scale
    import tdmpc2
    from common.parser import cfg_to_dataclass
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(Path(source) / "config.yaml")
    cfg.merge_with(OVERRIDES)
    cfg.episodic = episodic
    cfg.bin_size = (cfg.vmax - cfg.vmin) / (cfg.num_bins - 1)  # as parse_cfg
    cfg = cfg_to_dataclass(cfg)
    patches = [
        (tdmpc2, "torch", _TorchOnCpu()),
        (common.scale, "torch", _TorchOnCpu()),
        (tdmpc2, "WorldModel", _stays_on_cpu(tdmpc2.WorldModel)),
    ]
    with _patched(*patches), contextlib.redirect_stdout(None):
        agent = tdmpc2.TDMPC2(cfg)
    for optim in (agent.optim, agent.pi_optim):
        for group in optim.param_groups:
            group["capturable"] = False
    assert agent.device.type == "cpu" and agent.scale.value.device.type == "cpu"
    return agent


def tdmpc2_inputs(episodic: bool) -> tuple[torch.Tensor, ...]:
    """Random tensors of the shapes TD-MPC2's ``Buffer._prepare_batch`` hands ``_update``."""
    obs = torch.randn(H + 1, B, OBS)
    action = torch.rand(H, B, ACT) * 2 - 1
    reward = torch.randn(H, B, 1)
    terminated = (torch.rand(H, B, 1) < 0.01).float() if episodic else torch.zeros(H, B, 1)
    return obs, action, reward, terminated


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tdmpc2", required=True, help="TD-MPC2's tdmpc2/ source folder")
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=3, help="untimed rounds first")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--episodic", action="store_true", help="also TD-MPC2 episodic")
    parser.add_argument("--root", default="/tmp/modip_update_bench")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    keep_freed_memory()

    dataset = load_dataset(args.root)
    trainer = make_trainer("paper", dataset, f"{args.root}/run_vs_tdmpc2", "now")
    stored = make_trainer("paper", dataset, f"{args.root}/run_vs_tdmpc2_stored", "stored")
    agents = {"TD-MPC2 `_update`": make_tdmpc2(args.tdmpc2, episodic=False)}
    if args.episodic:
        agents["TD-MPC2 `_update`, episodic"] = make_tdmpc2(args.tdmpc2, episodic=True)

    def modip_parts():
        batch = trainer.buffer.sample(trainer.state.updates)

        def no_sample():
            trainer._model_update(batch)
            trainer._policy_update(batch, trainer.distill_loss)

        return {
            "MODIP full online update": trainer._online_update,
            "MODIP no sample": no_sample,
            "MODIP full online update, `online.reg_targets=stored`": stored._online_update,
        }

    results: dict[str, list[tuple[float, float]]] = {}
    for r in range(args.warmup + args.rounds):
        calls = modip_parts()
        for name, agent in agents.items():
            inputs = tdmpc2_inputs(episodic=agent.cfg.episodic)
            calls[name] = lambda agent=agent, inputs=inputs: agent._update(*inputs)
        order = list(calls) if r % 2 == 0 else list(calls)[::-1]
        for name in order:
            value = timed(calls[name])
            if r >= args.warmup:
                results.setdefault(name, []).append(value)

    for agent in agents.values():  # the timed updates trained: finite losses, moved weights
        info = agent._update(*tdmpc2_inputs(episodic=agent.cfg.episodic))
        assert all(torch.isfinite(value).all() for value in info.values()), info
        assert agent.optim.state and agent.pi_optim.state

    ref = statistics.median(v[1] for v in results["TD-MPC2 `_update`"])
    print(
        f"threads={args.threads} rounds={args.rounds} after {args.warmup} warm-up "
        f"(median ms), torch {torch.__version__}"
    )
    print("| update | thread CPU ms | wall ms | vs TD-MPC2 (CPU) |")
    print("|---|---|---|---|")
    for name in calls:  # MODIP first
        values = results[name]
        cpu = 1e3 * statistics.median(v[1] for v in values)
        wall = 1e3 * statistics.median(v[0] for v in values)
        print(f"| {name} | {cpu:.1f} | {wall:.1f} | {cpu / ref / 1e3:.2f}× |")


if __name__ == "__main__":
    main()
