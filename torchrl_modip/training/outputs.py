"""The run directory: layout, TorchRL logger, ``results.json`` and ``learning_curve.png``.

Layout of one run::

    <run_dir>/
        config.yaml            the resolved typed config of the run
        checkpoints/last.pt    latest checkpoint (atomic), what resume=true continues
        checkpoints/previous.pt  the one before, resume's fallback when last.pt is unusable
        logs/                  TorchRL logger output: <exp_name>/scalars/<name>.csv (CSV),
                               <exp_name>/events.* (TensorBoard), mlflow.db (MLflow),
                               wandb/offline-run-* (W&B offline)

Every path is derived from the run directory the run is in, never stored in a checkpoint: a
copied or moved run writes into its own directory.
        results.json           BC and MODIP evaluations, env steps, wall time per stage
        learning_curve.png     eval metric vs env steps, BC level as a line
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
import yaml
from torchrl.record.loggers import Logger, generate_exp_name, get_logger
from torchrl.record.loggers.mlflow import MLFlowLogger

from torchrl_modip.training.config import ConfigError, TrainConfig

CHECKPOINT = Path("checkpoints") / "last.pt"
PREVIOUS_CHECKPOINT = Path("checkpoints") / "previous.pt"
# The checkpoint at the end of the model stage, kept for init_from (variants share pretraining).
PRETRAINED_CHECKPOINT = Path("checkpoints") / "pretrained_model.pt"


def run_group(cfg: TrainConfig) -> Path:
    """``<runs_root>/<task>-<preset>-<ablation>-s<seed>``: the runs that ``resume`` looks at."""
    return Path(cfg.runs_root) / f"{cfg.task.name}-{cfg.preset}-{cfg.ablation}-s{cfg.seed}"


def resolve_run_dir(cfg: TrainConfig) -> Path:
    """The run directory: ``cfg.run_dir`` if set; on resume the latest run of the group that
    holds a checkpoint; otherwise a new timestamped directory in the group."""
    if cfg.run_dir is not None:
        return Path(cfg.run_dir)
    group = run_group(cfg)
    if cfg.resume:
        runs = sorted(p.parent.parent for p in group.glob(f"*/{CHECKPOINT}"))
        if not runs:
            raise FileNotFoundError(f"resume=true but no checkpoint under {group}/*/{CHECKPOINT}")
        return runs[-1]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = group / stamp
    suffix = 1
    while path.exists():
        path, suffix = group / f"{stamp}-{suffix}", suffix + 1
    return path


def check_writable(run_dir: Path) -> None:
    """Raise a one-line ``ConfigError`` when checkpoints cannot be written in ``run_dir``
    (checked at start, so no work is done that could not be saved)."""
    directory = run_dir / CHECKPOINT.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as err:
        raise ConfigError(
            f"run_dir: cannot write checkpoints in {directory} ({err.strerror or err})"
        ) from err


def write_config(cfg: TrainConfig, run_dir: Path) -> None:
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))


class ResumableMLFlowLogger(MLFlowLogger):
    """TorchRL's ``MLFlowLogger`` that can continue its MLflow run: TorchRL 0.14 starts a new
    run on every construction and keeps no run id in its state, so a resumed run would
    split its curves over two MLflow runs."""

    def __init__(self, exp_name: str, tracking_uri: str, run_id: str | None = None, **kwargs):
        self._run_id = run_id
        super().__init__(exp_name, tracking_uri, **kwargs)

    def _create_experiment(self):
        if self._run_id is None:
            return super()._create_experiment()
        import mlflow

        run = mlflow.start_run(run_id=self._run_id)
        self.id = run.info.experiment_id
        return run

    def _checkpoint_state(self) -> dict[str, Any]:
        return {**super()._checkpoint_state(), "run_id": self.experiment.info.run_id}

    def shutdown(self, timeout: float | None = None) -> None:
        """End the MLflow run (it is process-global: the next logger could not start one)."""
        import mlflow

        super().shutdown(timeout)
        mlflow.end_run()


def make_logger(cfg: TrainConfig, run_dir: Path, state: dict | None = None) -> Logger | None:
    """A TorchRL logger in ``run_dir/logs``; ``state`` (its ``state_dict``) continues a run.

    The directory always comes from ``run_dir``, not from ``state`` (whose ``log_dir`` is the
    absolute path the run had when it was saved). MLflow uses a SQLite store in the run's
    ``logs/`` (MLflow 3.10+ refuses file stores by default).
    """
    if cfg.logger == "none":
        return None
    log_dir = run_dir / "logs"
    if state is None:
        exp_name = generate_exp_name("MODIP", f"{cfg.task.name}-{cfg.preset}-s{cfg.seed}")
    else:
        exp_name, state = state["exp_name"], {**state, "log_dir": str(log_dir)}
    try:
        if cfg.logger == "mlflow":
            log_dir.mkdir(parents=True, exist_ok=True)
            run_id = (state or {}).get("local", {}).get("run_id")
            logger = ResumableMLFlowLogger(
                exp_name,
                f"sqlite:///{(log_dir / 'mlflow.db').resolve()}",
                run_id=run_id,
                artifact_location=(log_dir / "mlartifacts").resolve().as_uri(),
            )
        else:
            kwargs: dict[str, Any] = {}
            if cfg.logger == "wandb":
                kwargs["wandb_kwargs"] = {"project": "torchrl_modip", "config": cfg.to_dict()}
            logger = get_logger(cfg.logger, str(log_dir), exp_name, state_dict=state, **kwargs)
    except ImportError as err:
        raise ConfigError(f"logger: {cfg.logger} needs a package that is missing ({err})") from err
    if state is not None:
        _rewrite_csv(logger, state)
    return logger


def _rewrite_csv(logger: Logger, state: dict) -> None:
    """Resume: make every CSV file hold exactly the rows logged up to the checkpoint.

    Rows written after the last checkpoint by the killed process are dropped, so no step
    appears twice once the resumed run logs them again. (TensorBoard and W&B keep their own
    event streams; for them a re-logged step shows the latest value.)
    """
    if type(logger).__name__ != "CSVLogger":
        return
    scalars = state.get("local", {}).get("scalars", {})
    directory = Path(logger.experiment.log_dir) / "scalars"
    for path in directory.glob("**/*.csv"):
        name = path.relative_to(directory).with_suffix("").as_posix()
        if name not in scalars:
            path.unlink()
    for name, rows in scalars.items():
        path = directory / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("".join(f"{step},{float(value)}\n" for step, value in rows))


def write_json(path: Path, data: dict) -> Path:
    """``data`` as JSON at ``path``, atomically: an interrupted write leaves the previous file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)
    return path


def write_results(run_dir: Path, results: dict) -> Path:
    """``results.json``, written atomically like the checkpoints."""
    return write_json(run_dir / "results.json", results)


def run_results(cfg: TrainConfig, state: Any, run_dir: Path) -> dict:
    """The content of ``results.json`` from a run's counters (a ``TrainState``)."""
    last = state.history[-1] if state.history else {}
    return {
        "task": cfg.task.name,
        "dataset": cfg.task.dataset,
        "seed": cfg.seed,
        "preset": cfg.preset,
        "recipe": cfg.recipe,
        "ablation": cfg.ablation,
        "metric": "success_rate" if cfg.task.sparse else "return",
        "bc": state.bc_eval,
        "modip": last.get("planner"),
        "policy": last.get("policy"),
        "env_steps": state.env_steps,
        "updates": state.updates,
        "wall_time_s": state.timings.get("total_s", 0.0),
        "stage_times_s": dict(state.timings),
        "history": [
            {k: (v["metric"] if isinstance(v, dict) else v) for k, v in entry.items()}
            for entry in state.history
        ],
        "run_dir": str(run_dir),
    }


def mean_metrics(logs: dict[str, list]) -> dict[str, float]:
    """Means of logged values (floats or 0-d tensors), read from the device once per key."""
    return {
        key: torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in values]).mean().item()
        for key, values in logs.items()
        if values
    }


def log_scalars(logger: Logger | None, prefix: str, metrics: dict[str, float], step: int) -> None:
    """Log each finite value of ``metrics`` as ``<prefix>/<key>`` at ``step`` (no logger: none)."""
    if logger is None:
        return
    for key, value in metrics.items():
        if math.isfinite(value):
            logger.log_scalar(f"{prefix}/{key}", value, step=step)


def plot_learning_curve(run_dir: Path, history: list[dict], bc: dict | None, metric: str) -> Path:
    """``learning_curve.png``: planner and policy-only eval metric vs env steps, BC as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for mode, label in (("planner", "MODIP (planner)"), ("policy", "MODIP (policy only)")):
        points = [(h["env_steps"], h[mode]["metric"]) for h in history if mode in h]
        if points:
            xs, ys = zip(*points)
            ax.plot(xs, ys, marker="o", label=label)
    if bc is not None:
        ax.axhline(bc["metric"], color="gray", linestyle="--", label="BC (pretrained DP)")
    ax.set_xlabel("online env steps")
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
