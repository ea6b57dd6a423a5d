"""MODIP end to end: offline pretraining, online fine-tuning, evaluation, on one task.

    python examples/modip_d4rl.py                                  # hopper, quick preset
    python examples/modip_d4rl.py task=halfcheetah preset=paper device=cuda seed=3
    python examples/modip_d4rl.py preset=smoke ablation=terminal_q planner.num_samples=256
    python examples/modip_d4rl.py resume=true                      # continue the latest run

Configuration: Hydra, ``configs/config.yaml`` with the groups ``task/`` (nine tasks),
``preset/`` (smoke, quick, paper) and ``ablation/`` (none, policy_only, terminal_q, prior_mlp,
no_offline_pretrain, policy_coupled_targets); any key can be overridden as ``key=value``. The
composed config becomes one typed :class:`~torchrl_modip.training.TrainConfig`; a bad override
or an unknown task ends with one ``error:`` line and exit status 2.

No network, no data: when the task's dataset is absent and cannot be downloaded, the script says
so in one line and records a local Minari dataset with ``torchrl_modip.collect``
(``task.collect_policy`` - ``random`` by default, or a checkpoint of a trained agent - for
``task.collect_episodes`` episodes) as ``local/<task>/<policy><episodes>-v0``, reused by later
runs. Random-policy data is a weak fallback; real D4RL/Minari data gives the paper's setting.
"""

from __future__ import annotations

import dataclasses
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_modip.collect import collect
from torchrl_modip.data import DatasetError
from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training import (
    ConfigError,
    MODIPTrainer,
    TrainConfig,
    dataset_is_absent,
    load_task_dataset,
)

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def compose_config(overrides: Sequence[str], config_dir: Path = CONFIG_DIR) -> TrainConfig:
    """Hydra composition of ``configs/`` with ``overrides``, turned into the typed config."""
    with initialize_config_dir(str(config_dir), version_base=None):
        cfg = compose("config", overrides=list(overrides))
    return TrainConfig.from_dict(OmegaConf.to_container(cfg, resolve=True))


def one_line(err: BaseException) -> str:
    """Hydra's multi-line messages folded into one line (options listed, search path dropped)."""
    lines = [line.strip() for line in str(err).splitlines()]
    head, options = [], []
    for line in lines:
        if line.startswith("Config search path"):
            break
        if line.startswith("Available options"):
            options.append("")
        elif options and line:
            options.append(line)
        elif line:
            head.append(line)
    text = " ".join(head).removeprefix("In 'config': ")
    if options:
        text += f" (available: {', '.join(o for o in options if o)})"
    return text or type(err).__name__


def local_dataset_id(cfg: TrainConfig) -> str:
    """Minari id of the dataset recorded when the task's own is unavailable."""
    tag = "random" if cfg.task.collect_policy == "random" else "agent"
    return f"local/{cfg.task.name}/{tag}{cfg.task.collect_episodes}-v0"


def _hub_reachable(host: str = "huggingface.co") -> bool:
    """Whether Minari's remote (Hugging Face) resolves: skips a download that would only retry."""
    try:
        socket.getaddrinfo(host, 443)
    except OSError:
        return False
    return True


def ensure_dataset(cfg: TrainConfig):
    """``(cfg, dataset)``: the task's dataset, or a locally recorded one (see module doc)."""
    task = cfg.task
    try:
        return cfg, load_task_dataset(dataclasses.replace(task, download=False))
    except DatasetError as err:
        if not (task.make_if_missing and dataset_is_absent(err)):
            raise
    if task.download and task.dataset_kind == "minari" and _hub_reachable():
        try:
            return cfg, load_task_dataset(task)
        except DatasetError as err:
            if not dataset_is_absent(err):
                raise
    local = cfg.replace(
        **{
            "task.dataset": local_dataset_id(cfg),
            "task.dataset_kind": "minari",
            "task.download": False,
        }
    )
    try:
        data = load_task_dataset(local.task)
        print(f"{task.dataset} is not available; using local dataset {local.task.dataset}.")
        return local, data
    except DatasetError as err:
        if not dataset_is_absent(err):
            raise
    print(
        f"{task.dataset} is not available locally and cannot be downloaded: recording "
        f"{task.collect_episodes} episodes with policy={task.collect_policy} as "
        f"{local.task.dataset} (torchrl_modip.collect)."
    )
    collect(
        task.name,
        local.task.dataset,
        task.collect_episodes,
        policy=task.collect_policy,
        seed=cfg.seed,
        root=task.dataset_root,
    )
    return local, load_task_dataset(local.task)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(arg in ("-h", "--help", "help") for arg in argv):
        print(__doc__)
        return 0
    keep_freed_memory()  # the planner's buffers are not page-faulted on every plan
    try:
        cfg = compose_config(argv)
        if cfg.resume:
            trainer = MODIPTrainer(cfg)
        else:
            cfg, dataset = ensure_dataset(cfg)
            trainer = MODIPTrainer(cfg, dataset=dataset)
    except (HydraException, OmegaConfBaseException) as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    except (ConfigError, DatasetError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"run directory: {trainer.run_dir}")
    results = trainer.train()
    metric = results["metric"]

    def fmt(entry: dict | None) -> str:
        return "n/a" if entry is None else f"{entry['metric']:.3f}"

    print(
        f"{results['task']} ({metric}): BC {fmt(results['bc'])} | MODIP planner "
        f"{fmt(results['modip'])} | policy only {fmt(results['policy_only'])} | "
        f"{results['env_steps']} env steps, {results['wall_time_s']:.0f} s"
    )
    print(f"results: {trainer.run_dir / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
