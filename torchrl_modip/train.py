"""MODIP end to end: offline pretraining, online fine-tuning, evaluation, on one task.

    python -m torchrl_modip.train                                 # hopper, quick preset
    python -m torchrl_modip.train task=halfcheetah preset=paper device=cuda seed=3
    python -m torchrl_modip.train -m seed=0,1,2 ablation=none,prior_mlp    # a sweep
    python -m torchrl_modip.train resume=true online.total_steps=20000     # continue a run
    python -m torchrl_modip.train --help | --cfg job | --info | --shell-completion ...

(``torchrl-modip-train`` is the same command; ``examples/modip_d4rl.py`` wraps it.)

Configuration: Hydra. The defaults and the group ``task/`` are the structured config of
:mod:`torchrl_modip.training.config` (registered with Hydra's ConfigStore on import); the package
``torchrl_modip.configs`` (the repository's ``configs/``, shipped in the wheel) composes them in
``config.yaml`` with the override groups ``preset/`` and ``ablation/``; any key can be
overridden as ``key=value``. The composed config becomes one typed
:class:`~torchrl_modip.training.TrainConfig`. Every job of a sweep is composed and checked before
the first one trains, so a bad override, an unknown task, an unavailable device or a forbidden
change on resume ends with one ``error:`` line and exit status 2, before any work.

``-m`` / ``--multirun`` hands the sweep to Hydra's launcher: one job per combination, each with
its own run directory under ``runs_root`` (Hydra's own job files go to ``multirun/``). Hydra's
flags (``--help``, ``--cfg job``, ``--info``, tab completion) behave as in any Hydra app.

``resume=true`` continues a run with the configuration saved in its checkpoint. Overrides given
with it are applied when they are safe to change in a running run
(:data:`~torchrl_modip.training.setup.SAFE_ON_RESUME`: budgets, evaluation, cadence, logging);
any other changed key is refused by name.

No network, no data: when the task's *default* dataset is absent and cannot be downloaded, the
run records a local one (:func:`~torchrl_modip.training.ensure_task_dataset`). A dataset named
on the command line (``task.dataset=...``) is never replaced: if it is missing, that is the error.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Sequence

import hydra
import torch
from hydra import initialize_config_module
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_modip.data import DatasetError
from torchrl_modip.runtime import keep_freed_memory
from torchrl_modip.training import (
    ConfigError,
    MODIPTrainer,
    TrainConfig,
    ensure_task_dataset,
)
from torchrl_modip.training.checkpoint import load_checkpoint_or_previous
from torchrl_modip.training.config import key_within
from torchrl_modip.training.outputs import (
    CHECKPOINT,
    PREVIOUS_CHECKPOINT,
    lock_run_dir,
    resolve_run_dir,
)
from torchrl_modip.training.setup import SAFE_ON_RESUME, load_pretrained

CONFIG_MODULE = "torchrl_modip.configs"
# Keys that say which run to continue, and the config key each config-group choice sets.
RUN_SELECTORS = ("resume", "run_dir", "runs_root")
GROUP_KEYS = {"task": "task.name", "preset": "preset", "recipe": "recipe", "ablation": "ablation"}
USER_ERRORS = (ConfigError, DatasetError, FileNotFoundError, ValueError)


def compose(overrides: Sequence[str]) -> dict:
    """Hydra composition of ``torchrl_modip.configs`` with ``overrides``, as a plain dict."""
    with initialize_config_module(CONFIG_MODULE, version_base=None):
        cfg = hydra.compose("config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def override_keys(overrides: Sequence[str]) -> list[str]:
    """The keys (or config groups) ``overrides`` set, as Hydra parses them, each once."""
    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return list(dict.fromkeys(o.key_or_group for o in parsed))


def sweep_jobs(overrides: Sequence[str]) -> list[list[str]]:
    """The override list of every job of a ``-m`` sweep, expanded as Hydra's basic sweeper does."""
    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return [job for batch in BasicSweeper.split_arguments(parsed, None) for job in batch]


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


def _error(err: BaseException) -> int:
    hydra_error = isinstance(err, HydraException | OmegaConfBaseException)
    print(f"error: {one_line(err) if hydra_error else err}", file=sys.stderr)
    return 2


def check_device(device: str) -> None:
    """Refuse a device this torch build cannot use, before a dataset is recorded or a net built."""
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise ConfigError(f"device: {device!r} is not a torch device") from err
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count <= (dev.index or 0):
            build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
            raise ConfigError(
                f"device: {device} is not available (torch {torch.__version__} is {build}, "
                f"{count} GPU(s) visible); use device=cpu"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"device: {device} is not available in this torch; use device=cpu")


def _get(data: dict, dotted: str):
    for key in dotted.split("."):
        data = data[key]
    return data


def resume_config(data: dict, overrides: Sequence[str]) -> TrainConfig:
    """The configuration saved in the checkpoint that the composed ``data`` resumes, with the
    given ``overrides`` that are safe to change (:data:`SAFE_ON_RESUME`) applied.

    Why: a resumed run is the saved run; an override that changed its sizes, losses or data
    would be ignored (or break the restored networks) without a word. Only keys the user gave
    are compared, and only the merged config is validated, so ``resume=true`` alone never trips
    over defaults that changed since the run started.
    """
    which = {key: data[key] for key in ("run_dir", "runs_root", "seed", "preset", "ablation")}
    run_dir = resolve_run_dir(
        TrainConfig.from_dict(which | {"task": {"name": data["task"]["name"]}, "resume": True})
    )
    # The trainer's own fallback: an unusable last.pt is replaced by previous.pt, said once here
    # (under the run's lock: a run in progress is refused before its files are touched).
    with lock_run_dir(run_dir) if run_dir.is_dir() else contextlib.nullcontext():
        ckpt, note = load_checkpoint_or_previous(
            run_dir / CHECKPOINT, run_dir / PREVIOUS_CHECKPOINT
        )
    if note:
        print(f"resume: {note}", file=sys.stderr)
    saved = TrainConfig.from_checkpoint(ckpt["config"])
    old = saved.to_dict()  # typed and complete: a key added since the run has its default
    changes, refused = {}, []
    for key in override_keys(overrides):
        key = GROUP_KEYS.get(key, key)
        if key in RUN_SELECTORS or key.startswith("hydra") or _get(data, key) == _get(old, key):
            continue
        if key_within(key, SAFE_ON_RESUME):
            changes[key] = _get(data, key)
        else:
            refused.append(f"{key} ({_get(old, key)} -> {_get(data, key)})")
    if refused:
        raise ConfigError(
            f"resume=true cannot change {', '.join(refused)} of the run in {run_dir}; "
            f"on resume only {', '.join(SAFE_ON_RESUME)} may change"
        )
    return saved.replace(resume=True, run_dir=str(run_dir), runs_root=data["runs_root"], **changes)


def prepare(data: dict, overrides: Sequence[str]) -> TrainConfig:
    """The typed config a job trains with, after every check that needs no work (values,
    device, what a resume may change)."""
    cfg = resume_config(data, overrides) if data["resume"] is True else TrainConfig.from_dict(data)
    check_device(cfg.device)
    if cfg.init_from and not cfg.resume:
        load_pretrained(cfg)  # refused here, before any job of a sweep trains
    return cfg


def run(cfg: TrainConfig, overrides: Sequence[str]) -> int:
    """Train one prepared job; 0, or 2 after one ``error:`` line."""
    try:
        if cfg.resume:
            trainer = MODIPTrainer(cfg)
        else:
            explicit = bool({"task.dataset", "task.dataset_kind"} & set(override_keys(overrides)))
            task, dataset = ensure_task_dataset(cfg.task, seed=cfg.seed, explicit=explicit)
            cfg = dataclasses.replace(cfg, task=task)
            trainer = MODIPTrainer(cfg, dataset=dataset)
    except USER_ERRORS as err:
        return _error(err)
    print(f"run directory: {trainer.run_dir}")
    results = trainer.train()

    def fmt(entry: dict | None) -> str:
        return "n/a" if entry is None else f"{entry['metric']:.3f}"

    print(
        f"{results['task']} ({results['metric']}): BC {fmt(results['bc'])} | MODIP planner "
        f"{fmt(results['modip'])} | policy alone {fmt(results['policy'])} | "
        f"{results['env_steps']} env steps, {results['wall_time_s']:.0f} s"
    )
    print(f"results: {trainer.run_dir / 'results.json'}")
    return 0


@hydra.main(config_path=f"pkg://{CONFIG_MODULE}", config_name="config", version_base=None)
def _hydra_job(dict_cfg: DictConfig) -> None:
    """One job of Hydra's launcher (a sweep's job, or what Hydra's own flags ask for)."""
    overrides = list(HydraConfig.get().overrides.task)
    try:
        cfg = prepare(OmegaConf.to_container(dict_cfg, resolve=True), overrides)
        code = run(cfg, overrides)
    except USER_ERRORS as err:
        code = _error(err)
    if code:
        sys.exit(code)  # SystemExit passes Hydra's launcher: the sweep stops on our one line


def _run_hydra(argv: Sequence[str]) -> int:
    """Hydra's own command line (it reads ``sys.argv``), as an exit status."""
    saved = sys.argv
    sys.argv = [saved[0] if saved else "torchrl-modip-train", *argv]
    try:
        _hydra_job()
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else 1
    finally:
        sys.argv = saved
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    multirun = bool({"-m", "--multirun"} & set(argv))
    overrides = [arg for arg in argv if arg not in ("-m", "--multirun")]
    if any(arg.startswith("-") for arg in overrides):
        return _run_hydra(argv)  # --help, --cfg job, --info, tab completion: Hydra's own
    keep_freed_memory()  # the planner's buffers are not page-faulted on every plan
    try:
        jobs = sweep_jobs(overrides) if multirun else [overrides]
        cfgs = [prepare(compose(job), job) for job in jobs]
    except (HydraException, OmegaConfBaseException, *USER_ERRORS) as err:
        return _error(err)
    return _run_hydra(argv) if multirun else run(cfgs[0], overrides)


if __name__ == "__main__":
    sys.exit(main())
