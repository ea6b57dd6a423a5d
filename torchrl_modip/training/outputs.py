"""The run directory: layout, checkpoint writes, TorchRL logger, ``results.json`` and
``learning_curve.png``.

Layout of one run::

    <run_dir>/
        config.yaml            the resolved typed config of the run
        checkpoints/last.pt    latest checkpoint (atomic), what resume=true continues
        checkpoints/previous.pt  the one before, resume's fallback when last.pt is unusable
        logs/                  TorchRL logger output: <exp_name>/scalars/<name>.csv (CSV),
                               <exp_name>/events.* (TensorBoard), mlflow.db (MLflow),
                               wandb/offline-run-* (W&B offline)

        results.json           BC and MODIP evaluations, env steps, wall time per stage
        learning_curve.png     eval metric vs env steps, BC level as a line
        .lock                  flock'ed by the process running the run (holds its pid)

Every path is derived from the run directory the run is in, never stored in a checkpoint: a
copied or moved run writes into its own directory. One process at a time runs a directory
(:func:`lock_run_dir`); a copy that shares files with its original through hard links
(``cp -al``) gets its own copies of them before it writes (:func:`break_hard_links`).
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
import yaml
from torchrl.record.loggers import Logger, generate_exp_name, get_logger
from torchrl.record.loggers.mlflow import MLFlowLogger

from torchrl_modip.runtime import RunStopped
from torchrl_modip.training.checkpoint import save_checkpoint
from torchrl_modip.training.config import ConfigError, TrainConfig

CHECKPOINT = Path("checkpoints") / "last.pt"
PREVIOUS_CHECKPOINT = Path("checkpoints") / "previous.pt"
# The checkpoint at the end of the model stage, kept for init_from (variants share pretraining).
PRETRAINED_CHECKPOINT = Path("checkpoints") / "pretrained_model.pt"
LOCK = Path(".lock")
# A write that fails for want of room: the run stops with one line, its last checkpoint intact.
NO_ROOM = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_PROBE_BYTES = 64 * 1024  # written at start: a full filesystem is refused before any work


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
        with tempfile.TemporaryFile(dir=directory) as probe:
            probe.write(bytes(_PROBE_BYTES))
            probe.flush()
            os.fsync(probe.fileno())
    except OSError as err:
        raise ConfigError(
            f"run_dir: cannot write checkpoints in {directory} ({err.strerror or err})"
        ) from err


class RunLock:
    """An exclusive ``flock`` on ``<run_dir>/.lock``, held while a process runs the directory.
    The kernel drops it when the process ends, however it ends (SIGKILL included), so there is
    never a stale lock to clean up."""

    def __init__(self, fd: int | None):
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the last descriptor drops the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def lock_run_dir(run_dir: Path) -> RunLock:
    """Take ``run_dir``'s lock, or raise a one-line ``ConfigError`` naming the process that
    holds it: two processes resuming one run would both append the same steps to its logs and
    overwrite each other's checkpoints."""
    path = run_dir / LOCK
    if path.is_file() and path.stat().st_nlink > 1:
        path.unlink()  # a hard-linked copy's lock file is its original's: take a file of our own
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise ConfigError(
            f"run_dir: {run_dir} is in use by another process (pid {holder}, holding {path}); "
            "wait for that run to end or stop it, then resume=true"
        ) from None
    except OSError:  # a filesystem without flock (some network mounts): run unlocked
        return RunLock(fd)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return RunLock(fd)


def break_hard_links(run_dir: Path) -> int:
    """Give every file of ``run_dir`` that shares its data with another path (``st_nlink > 1``,
    as after ``cp -al``) a copy of its own, before the run writes into any of them in place (the
    CSV logs append, MLflow's SQLite file and the learning-curve PNG are rewritten in place):
    else the copy's writes would land in the original's files. Returns how many were copied."""
    copied = 0
    for path in sorted(run_dir.rglob("*")):
        if path.is_symlink() or not path.is_file() or path.stat().st_nlink < 2:
            continue
        tmp = path.with_name(f".{path.name}.copy-{os.getpid()}")
        shutil.copy2(path, tmp)
        os.replace(tmp, path)
        copied += 1
    if copied:
        print(
            f"resume: {copied} file(s) of {run_dir} were hard links shared with another "
            "directory (a cp -al copy); each now has its own copy",
            file=sys.stderr,
        )
    return copied


def checkpoint_note(path: Path, kept: str = "is intact") -> str:
    """What is true of the last checkpoint when a run stops: it is there (and ``kept``), or
    none was written yet."""
    if path.is_file():
        return f"the last checkpoint {path} {kept}"
    return f"no checkpoint was written yet ({path} does not exist)"


def save_run_checkpoint(state: dict, run_dir: Path) -> Path:
    """Atomically write ``state`` to ``<run_dir>/checkpoints/last.pt``, the checkpoint before it
    kept as ``previous.pt``; a failed write stops the run (:class:`RunStopped`, code 1)."""
    path = run_dir / CHECKPOINT
    try:
        return save_checkpoint(state, path, previous=run_dir / PREVIOUS_CHECKPOINT)
    except OSError as err:
        raise RunStopped(
            f"error: cannot write checkpoint {path} ({err.strerror or err}); "
            f"{checkpoint_note(path)}: free space or fix permissions, then resume=true",
            1,
        ) from err


@contextmanager
def stop_on_full_disk(checkpoint: Path) -> Iterator[None]:
    """A write that fails for want of room (disk full, quota, file-size limit), anywhere in the
    block (a log line, ``results.json``, the plot), stops the run with one ``error:`` line
    (:class:`RunStopped`, code 1) instead of a traceback from inside a logger."""
    try:
        yield
    except OSError as err:
        if err.errno not in NO_ROOM:
            raise
        what = err.filename or "the run directory"
        raise RunStopped(
            f"error: cannot write {what} ({err.strerror}); {checkpoint_note(checkpoint)}: "
            "free space, then resume=true",
            1,
        ) from err


def warn_skipped(stage: str, skipped: int) -> None:
    """One line when a stage skipped updates (non-finite loss or gradient): a run that skips
    some but not ``optim.max_nonfinite`` in a row still ends, and should not end silently."""
    if skipped:
        print(
            f"warning: stage {stage} skipped {skipped} update(s) with a non-finite loss or "
            "gradient (counted in train/skipped_updates and results.json); check the data for "
            "extreme values",
            file=sys.stderr,
        )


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


def close_logger(logger: Logger | None) -> None:
    """Close ``logger``; a CSV file that cannot take its last bytes (a full disk) is closed
    without them, so a stopped run ends on its own line, not on errors from a destructor."""
    if logger is None:
        return
    if type(logger).__name__ == "CSVLogger":
        files = logger.experiment.files
        for file in files.values():
            try:
                file.close()
            except OSError as err:
                if err.errno not in NO_ROOM:
                    raise
        files.clear()
    if hasattr(logger, "close"):
        logger.close()


def start_logger(cfg: TrainConfig, run_dir: Path, ckpt: dict | None) -> Logger | None:
    """The run's logger: a resumed run continues its checkpoint's; a new run (also one started
    from another run's model stage) first gets its directory and ``config.yaml``."""
    if cfg.resume:
        return make_logger(cfg, run_dir, ckpt.get("logger"))
    run_dir.mkdir(parents=True, exist_ok=True)
    write_config(cfg, run_dir)
    return make_logger(cfg, run_dir)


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
        # Replaced, not rewritten in place: a file shared with another run is left alone.
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text("".join(f"{step},{float(value)}\n" for step, value in rows))
        os.replace(tmp, path)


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
        "skipped_updates": state.skipped_updates,  # non-finite loss or gradient
        "env_errors": state.env_errors,
        "wall_time_s": state.timings.get("total_s", 0.0),
        "stage_times_s": dict(state.timings),
        "history": [
            {k: (v["metric"] if isinstance(v, dict) else v) for k, v in entry.items()}
            for entry in state.history
        ],
        "run_dir": str(run_dir),
    }


def write_final_outputs(cfg: TrainConfig, state: Any, run_dir: Path) -> dict:
    """``results.json`` and ``learning_curve.png`` of a finished run (a full disk stops it with
    one line, its checkpoint intact); returns the results."""
    results = run_results(cfg, state, run_dir)
    with stop_on_full_disk(run_dir / CHECKPOINT):
        write_results(run_dir, results)
        plot_learning_curve(run_dir, state.history, state.bc_eval, results["metric"])
    return results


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
