"""MODIP's training procedure (paper Sec. 4, App. C-D): offline pretraining, then online
fine-tuning with the DP-guided planner as the collecting policy.

The update maths is the agent's (:class:`~torchrl_modip.training.update.MODIPUpdate`, reached
as ``MODIPAgent.update_model`` / ``update_bc`` / ``update``); this module is the loop, its
cadences, checkpoints and logs. Stages, in order, each resumable from a checkpoint taken inside it:

1. ``model``: world model + critic on offline slices with :class:`MODIPLoss` (Eq. (3)), EMA
   targets by ``SoftUpdate``. Skipped by the ``offline.pretrain=false`` ablation.
2. ``bc``: the chunk policy behaviour-cloned on offline chunks (Eq. (4)), conditioned on the
   latent ``z = h(s)`` of the encoder *pretrained in stage 1*, detached. Why this order: the
   DP's input is the encoder's output, so it is cloned on the encoder it will be used with at
   the start of fine-tuning; cloning it first (or jointly) would condition it on latents that
   later move under it. The two stages also time separately, as the paper's Table 4 reports.
3. ``bc_eval``: the cloned DP is frozen (the BC baseline and Eq. (5)'s regulariser) and
   evaluated alone, with the planner evaluated at the same point (env step 0).
4. ``online``: a TorchRL ``Collector`` (over a ``SerialEnv`` for several envs) runs the
   planner; each batch enters the online part of the :class:`OfflineOnlineBuffer`, then
   ``updates_per_step`` x batch-size updates follow on ``beta(t)``-mixed minibatches: the
   model loss, and the DP distillation of the planner's chunks with the frozen-BC regulariser
   weighted by ``lambda(t)`` (Eq. (5), App. C); both schedules count online updates.
   Evaluation every ``eval.every`` env steps (policy alone and planner, deterministic, on their
   own env instance); checkpoints every ``online.checkpoint_every`` env steps.
5. ``done``: final evaluation, ``results.json``, ``learning_curve.png``.

A resumed run restores every network, target, optimizer, the online buffer, the counters and
the RNG states, and rewrites the CSV logs to what the checkpoint had seen, so the run reaches
the same final step with no step logged twice. An interrupted env episode is not resumed (a
MuJoCo simulator state is not checkpointed): collection restarts with a fresh episode.

Faults end in one line, never a traceback after lost work: SIGTERM/SIGINT stop the run with a
checkpoint (:class:`RunStopped`, exit code 128 + signal) after the current offline update, or
online after the current batch's updates and bookkeeping (a stop mid-batch would leave that
batch's log line and evaluation undone);
an unusable ``last.pt`` is replaced by ``previous.pt`` on resume; an unwritable run directory
is refused before any work, a failed checkpoint write stops the run with the previous
checkpoint intact, as does a full disk at any other write (logs, results); updates with a
non-finite loss or gradient are skipped, counted (a warning line, ``results.json``), and
``optim.max_nonfinite`` of them in a row stop the run without overwriting the last checkpoint.
One process at a time runs a run directory (a lock, refused by name), and a resume refuses
a dataset whose fingerprint differs from the one its checkpoint was trained on.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tqdm import tqdm

from torchrl_modip.runtime import RunStopped
from torchrl_modip.training.checkpoint import CHECKPOINT_VERSION, copy_file, rng_state
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.config import TrainConfig
from torchrl_modip.training.evaluation import RunEvaluator
from torchrl_modip.training.factories import Factories
from torchrl_modip.training.guards import RunGuard
from torchrl_modip.training.outputs import (
    CHECKPOINT,
    PRETRAINED_CHECKPOINT,
    check_writable,
    close_logger,
    lock_run_dir,
    log_scalars,
    mean_metrics,
    resolve_run_dir,
    run_results,
    save_run_checkpoint,
    start_logger,
    stop_on_full_disk,
    warn_skipped,
    write_final_outputs,
    write_results,
)
from torchrl_modip.training.setup import (
    make_collector,
    make_parts,
    open_checkpoint,
    seed_everything,
    start_state,
)
from torchrl_modip.training.timing import Timer, due
from torchrl_modip.training.update import REG_TARGET_KEY

STAGES = ("model", "bc", "bc_eval", "online", "done")


class MODIPTrainer:
    """Runs (or resumes) one MODIP training run described by a :class:`TrainConfig`.

    Args:
        cfg: the typed configuration.
        dataset: the offline TED dataset; default: loaded from ``cfg.task``.
        run_dir: where outputs go; default: :func:`~torchrl_modip.training.outputs.resolve_run_dir`.
        factories: the ``make_*`` functions the parts are built with; default: those of
            :mod:`~torchrl_modip.training.factories`; replace one to swap that part.

    ``cfg.resume=True`` continues the run directory's last checkpoint with ``cfg`` as given:
    pass the checkpoint's saved config (``load_checkpoint(path)["config"]``) with only the
    changes that are safe (budgets, evaluation and logging cadence), as
    ``torchrl_modip.train.resume_config`` builds it. A finished run given a larger
    ``online.total_steps`` goes back to its online stage.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        *,
        dataset: TensorDictBase | None = None,
        run_dir: str | Path | None = None,
        factories: Factories | None = None,
    ):
        self.cfg = cfg
        self.run_dir = Path(run_dir) if run_dir is not None else resolve_run_dir(cfg)
        check_writable(self.run_dir)  # before any work, not at the first checkpoint
        self._lock = lock_run_dir(self.run_dir)  # held until train() returns or raises
        ckpt = open_checkpoint(cfg, self.run_dir)
        self.device = torch.device(cfg.device)
        seed_everything(cfg.seed)
        parts = make_parts(cfg, factories or Factories(), dataset)
        self.agent, self.buffer, self.eval_env, self.eval_envs, self.eval_planner = parts[:5]
        self.dataset_fingerprint = parts.dataset_fingerprint
        self.state = start_state(cfg, ckpt, parts, self.run_dir / CHECKPOINT)
        self.logger = start_logger(cfg, self.run_dir, ckpt)
        self.timer = Timer(self.state.timings)
        self.evaluator = RunEvaluator(
            cfg, self.agent, self.eval_planner, self.eval_envs, self.timer
        )
        self._guard = RunGuard(self.run_dir / CHECKPOINT, cfg.optim.max_nonfinite)

    # ------------------------------------------------------------------ public
    def train(self) -> dict:
        """Run the remaining stages; returns the content of ``results.json``."""
        start = time.perf_counter()
        stages = {
            "model": self._pretrain_model,
            "bc": self._pretrain_bc,
            "bc_eval": self._eval_bc,
            "online": self._online,
        }
        try:
            with self._guard, stop_on_full_disk(self.run_dir / CHECKPOINT):
                while self.state.stage != "done":
                    skipped = self.state.skipped_updates
                    stages[self.state.stage]()
                    warn_skipped(self.state.stage, self.state.skipped_updates - skipped)
                    self.timer.add("total_s", time.perf_counter() - start)
                    start = time.perf_counter()
                    self.state.stage = STAGES[STAGES.index(self.state.stage) + 1]
                    self.state.stage_step = 0
                    self.save()
                    if self.state.stage == "bc":  # the model stage's end, for init_from
                        copy_file(self.run_dir / CHECKPOINT, self.run_dir / PRETRAINED_CHECKPOINT)
                    self._stop_if_signalled(saved=True)
            return write_final_outputs(self.cfg, self.state, self.run_dir)
        except RunStopped as stop:
            print(stop, file=sys.stderr)
            raise
        finally:
            self._lock.release()
            close_logger(self.logger)

    def save(self) -> Path:
        """Atomically write the run's full state to ``<run_dir>/checkpoints/last.pt``, the
        checkpoint before it kept as ``previous.pt``; a failed write stops the run."""
        state = {
            "version": CHECKPOINT_VERSION,
            "config": self.cfg.to_dict(),
            "obs_dim": self.agent.obs_dim,
            "action_dim": self.agent.action_dim,
            "agent": self.agent.agent_state(),
            **self.agent.updater.state_dict(),  # model_loss (+ EMA targets), both optimizers
            "state": dataclasses.asdict(self.state),
            "buffer": self.buffer.state_dict(),  # online part; the offline part is reloaded
            "rng": rng_state(),
            "dataset_fingerprint": self.dataset_fingerprint,  # resume refuses other data
            "logger": None if self.logger is None else self.logger.state_dict(),
        }
        return save_run_checkpoint(state, self.run_dir)

    def _stop_if_signalled(self, *, saved: bool = False) -> None:
        """At a step boundary: after SIGTERM/SIGINT, checkpoint (unless just ``saved``) and stop."""
        self._guard.stop_if_signalled(self.state.where(), None if saved else self.save)

    def _record(self, logs: dict[str, list], metrics: dict) -> None:
        """Keep an update's metrics for the next log line and count a skipped update."""
        self._guard.count_skipped(metrics, self.state)
        for key, value in metrics.items():
            logs[key].append(value)

    # ------------------------------------------------------------------ stages
    def _pretrain_model(self) -> None:
        self._offline_loop("model", self.cfg.offline.model_steps, self.agent.update_model)

    def _pretrain_bc(self) -> None:
        self._offline_loop("bc", self.cfg.offline.bc_steps, self.agent.update_bc)

    def _offline_loop(self, stage: str, steps: int, update) -> None:
        state, cfg = self.state, self.cfg
        bar = tqdm(
            total=steps,
            initial=state.stage_step,
            desc=f"pretrain {stage}",
            disable=not cfg.progress,
        )
        logs: dict[str, list] = defaultdict(list)
        with bar:
            while state.stage_step < steps:
                with self.timer(f"{stage}_pretrain_s"):
                    metrics = update(self.buffer.sample(0).to(self.device))
                self._record(logs, metrics)
                state.stage_step += 1
                bar.update()
                before, end = state.stage_step - 1, state.stage_step == steps
                if end or due(before, state.stage_step, cfg.offline.log_every):
                    means = mean_metrics(logs)
                    log_scalars(self.logger, f"pretrain_{stage}", means, state.stage_step)
                    bar.set_postfix(loss=f"{sum(means.values()):.3f}")
                    logs.clear()
                if not end:
                    if due(before, state.stage_step, cfg.offline.checkpoint_every):
                        self.save()
                    self._stop_if_signalled()

    def _eval_bc(self) -> None:
        """Freeze the cloned DP as the BC policy and evaluate it (and the planner) at step 0."""
        self.agent.freeze_bc()
        bc = self.evaluator("policy", bc=True)
        self.state.bc_eval = bc.summary()
        log_scalars(self.logger, "eval", {"bc_metric": bc.metric, "bc_return": bc.return_mean}, 0)
        entry = {"env_steps": 0, "policy": self.state.bc_eval}
        if "planner" in self.cfg.eval.modes:
            planner = self.evaluator("planner")
            entry["planner"] = planner.summary()
            log_scalars(self.logger, "eval", {"planner_metric": planner.metric}, 0)
        self.state.history.append(entry)

    def _online(self) -> None:
        """Collect a batch with the planner, store it, update, then log / evaluate / checkpoint
        where their cadence falls inside the batch (TD-MPC2's online loop, with
        ``online.frames_per_batch`` env steps between update rounds)."""
        cfg, state = self.cfg, self.state
        if state.env_steps >= cfg.online.total_steps:
            return
        self._prepare_reg_targets()
        collector, planner = make_collector(cfg, self.agent, state.env_steps)
        untime_planner = self.timer.time_calls(planner, "planning_s")  # in-process (sync) only
        collector.sync(state.updates)
        batches = iter(collector)
        logs: dict[str, list] = defaultdict(list)
        bar = tqdm(
            total=cfg.online.total_steps,
            initial=state.env_steps,
            desc="online",
            unit="step",
            disable=not cfg.progress,
        )
        try:
            while state.env_steps < cfg.online.total_steps:
                start = time.perf_counter()
                batch = next(batches)
                self.timer.add("collection_s", time.perf_counter() - start, batch.numel())
                before = state.env_steps
                self._store(batch, logs)
                n_updates = self._updates_due(batch.numel())
                with self.timer("finetune_s", n_updates):
                    for _ in range(n_updates):
                        self._record(logs, self._online_update())
                collector.sync(state.updates)
                bar.update(state.env_steps - before)

                end = state.env_steps >= cfg.online.total_steps
                if end or due(before, state.env_steps, cfg.online.log_every):
                    log_scalars(self.logger, "train", self._train_metrics(logs), state.env_steps)
                    logs.clear()
                if end or due(before, state.env_steps, cfg.eval.every):
                    self._eval_online()
                if not end:
                    if due(before, state.env_steps, cfg.online.checkpoint_every):
                        self.save()
                    self._stop_if_signalled()
        finally:
            bar.close()
            collector.shutdown()
            untime_planner()

    def _online_update(self) -> dict:
        """Sample the ``beta(t)``-mixed batch of online update ``t`` and run the agent's update."""
        t = self.state.updates
        batch = self.buffer.sample(t).to(self.device)
        metrics = self.agent.update(batch, t)
        metrics["beta"] = self.buffer.beta(t)
        self.state.updates += 1
        return metrics

    def _prepare_reg_targets(self) -> None:
        """``online.reg_targets=stored``: Eq. (5)'s ``a_reg`` for every offline step, drawn once
        from the frozen BC policy (again after a resume: the offline part is rebuilt)."""
        if self.agent.updater.needs_offline_reg_targets(self.buffer):
            with self.timer("reg_targets_s"):
                self.buffer.add_offline_entry(REG_TARGET_KEY, self.agent.updater.reg_targets)

    def _store(self, batch: TensorDictBase, logs: dict[str, list]) -> None:
        """Add a collector batch to the online buffer and count its steps, episodes, errors."""
        batch = batch.cpu()
        if REG_TARGET_KEY in self.buffer.step_keys:
            with self.timer("reg_targets_s"):
                batch.set(REG_TARGET_KEY, self.agent.updater.reg_targets(batch))
        self.buffer.extend(batch)
        self.state.env_steps += batch.numel()
        self.state.env_errors += int(batch.get(("next", "env_error")).sum())
        logs["staleness_updates"].append(OnlineCollector.staleness(batch, self.state.updates))
        done = batch.get(("next", "done")).squeeze(-1)
        returns = batch.get(("next", "episode_reward"))[done]
        logs["collect_return"].extend(returns.flatten().tolist())
        logs["episodes_done"].append(float(done.sum()))

    def _updates_due(self, frames: int) -> int:
        """``updates_per_step`` updates per env step; fractions carry to the next batch."""
        self.state.update_credit += self.cfg.online.updates_per_step * frames
        n_updates = int(self.state.update_credit)
        self.state.update_credit -= n_updates
        return n_updates

    def _train_metrics(self, logs: dict[str, list]) -> dict[str, float]:
        """Means of the updates' metrics since the last log line, the run's counters, and the
        loop's rates from the timer's window."""
        metrics = mean_metrics(logs)
        metrics.update(skipped_updates=self.state.skipped_updates, env_errors=self.state.env_errors)
        return metrics | self.timer.rates()

    def _eval_online(self) -> None:
        summaries, metrics = self.evaluator.every_mode()
        self.state.history.append({"env_steps": self.state.env_steps, **summaries})
        log_scalars(self.logger, "eval", metrics, self.state.env_steps)
        write_results(self.run_dir, run_results(self.cfg, self.state, self.run_dir))


def train(cfg: TrainConfig, **kwargs) -> dict:
    """Build a :class:`MODIPTrainer` and run it; returns the results dict."""
    return MODIPTrainer(cfg, **kwargs).train()
