"""MODIP's training procedure (paper Sec. 4, App. C-D): offline pretraining, then online
fine-tuning with the DP-guided planner as the collecting policy.

Stages, in order, each resumable from a checkpoint taken inside it:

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
   weighted by ``lambda(t)`` (Eq. (5), App. C). Both schedules count online updates.
   (``online.policy_target=offline``, the ``bc_continued`` control: the DP's step is Eq. (4)
   on an offline-only batch instead.)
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
checkpoint intact; updates with a non-finite loss or gradient are skipped and counted, and
``optim.max_nonfinite`` of them in a row stop the run without overwriting the last checkpoint.
"""

from __future__ import annotations

import dataclasses
import math
import random
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn.utils import clip_grad_norm_
from torchrl.envs import EnvBase, RewardSum, Transform
from tqdm import tqdm

from torchrl_modip.data import check_dataset_matches_env
from torchrl_modip.modules import POLICY_COND_KEY
from torchrl_modip.objectives import DiffusionBCLoss
from torchrl_modip.runtime import RunStopped, StopSignals, resolve_precision
from torchrl_modip.training.checkpoint import (
    CHECKPOINT_VERSION,
    CheckpointError,
    keep_copy,
    load_checkpoint,
    load_checkpoint_or_previous,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.config import ConfigError, TaskConfig, TrainConfig, key_within
from torchrl_modip.training.evaluation import EvalEnvs, EvalResult, evaluate
from torchrl_modip.training.factories import EVAL_SEED_OFFSET as _EVAL_SEED_OFFSET
from torchrl_modip.training.factories import Factories
from torchrl_modip.training.outputs import (
    CHECKPOINT,
    PRETRAINED_CHECKPOINT,
    PREVIOUS_CHECKPOINT,
    check_writable,
    make_logger,
    plot_learning_curve,
    resolve_run_dir,
    write_config,
    write_results,
)
from torchrl_modip.training.schedules import LinearSchedule
from torchrl_modip.training.tasks import load_task_dataset, make_task_env
from torchrl_modip.training.timing import Timer, due

STAGES = ("model", "bc", "bc_eval", "online", "done")
# What a run started from another run's model stage (init_from) may set differently: these act
# only after that stage. Any other difference would contradict the networks it loads.
AFTER_MODEL_STAGE = (
    "offline.bc_steps",
    "offline.log_every",
    "offline.checkpoint_every",
    "policy.ema_decay",
    "policy.kind",  # the model stage never calls the actor: the MLP prior shares MODIP's
    "optim.policy_step",  # the model stage never trains the actor either
    "planner",
    "schedule",
    "online",
    "eval",
    "task.dataset_root",
    "preset",
    "recipe",
    "ablation",
    "logger",
    "progress",
    "runs_root",
    "run_dir",
    "resume",
    "init_from",
)
# Eq. (5)'s a_reg stored with each step (online.reg_targets=stored); DiffusionBCLoss's reg_chunk
REG_TARGET_KEY = DiffusionBCLoss.default_keys.reg_chunk
_BC_COND_KEY = "bc_" + POLICY_COND_KEY  # the frozen BC policy's condition in an update


@dataclass
class TrainState:
    """Counters a checkpoint restores (besides networks, optimizers, buffer and RNG)."""

    stage: str = "model"
    stage_step: int = 0  # updates done in the current offline stage
    env_steps: int = 0  # online env steps collected
    updates: int = 0  # online updates done: t of beta(t) and lambda(t)
    update_credit: float = 0.0  # fractional updates carried to the next batch
    skipped_updates: int = 0  # updates skipped for a non-finite loss or gradient, all stages
    env_errors: int = 0  # collection env steps that raised (env rebuilt, episode truncated)
    bc_eval: dict | None = None
    history: list = field(default_factory=list)  # one dict per evaluation
    timings: dict = field(default_factory=dict)  # wall seconds per stage


def _optimized_params(optim: torch.optim.Optimizer) -> list[torch.nn.Parameter]:
    """The parameters ``optim`` steps: those whose gradients an update clips (also for an
    optimizer swapped in through :class:`Factories`)."""
    return [p for group in optim.param_groups for p in group["params"]]


def _make_collect_env(task: TaskConfig, seed: int, primer: Transform) -> EnvBase:
    """Module-level env factory (picklable for multi-process collectors); ``RewardSum``
    reports the return of each training episode."""
    env = make_task_env(task, seed=seed, primer=primer)
    env.append_transform(RewardSum())
    return env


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
        self.run_dir = Path(run_dir) if run_dir is not None else resolve_run_dir(cfg)
        check_writable(self.run_dir)  # before any work, not at the first checkpoint
        ckpt = None
        if cfg.resume:
            ckpt, note = load_checkpoint_or_previous(
                self.run_dir / CHECKPOINT, self.run_dir / PREVIOUS_CHECKPOINT
            )
            if note:
                print(f"resume: {note}", file=sys.stderr)
        elif cfg.init_from:
            ckpt = load_pretrained(cfg)
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)

        factories = factories or Factories()
        self.eval_env = factories.make_eval_env(cfg)
        offline = load_task_dataset(cfg.task) if dataset is None else dataset
        check_dataset_matches_env(offline, self.eval_env, name=cfg.task.dataset)
        obs_dim = self.eval_env.observation_spec["observation"].shape[-1]
        action_dim = self.eval_env.action_spec.shape[-1]

        self.agent = factories.make_agent(cfg, obs_dim, action_dim)
        self.buffer = factories.make_offline_buffer(cfg, offline)
        self.model_loss, self.target_updater = factories.make_model_loss(cfg, self.agent)
        self.model_optim, self.policy_optim = factories.make_optimizers(
            cfg, self.model_loss, self.agent.actor
        )
        self.model_params = _optimized_params(self.model_optim)  # what the updates clip
        self.policy_params = _optimized_params(self.policy_optim)
        self.amp_dtype, _, update_note = resolve_precision(cfg.optim.precision, False, self.device)
        _, _, planner_note = resolve_precision(
            cfg.planner.precision, cfg.planner.compile, self.device
        )
        if cfg.progress:
            print(f"updates: {update_note.split(', ')[0]}; planner: {planner_note}")
        self.bc_loss = self._policy_loss()  # Eq. (4), offline stage
        self.distill_loss: DiffusionBCLoss | None = None  # Eq. (5), built once BC is frozen
        s = cfg.schedule
        self.reg_schedule = LinearSchedule(s.lambda0, s.lambda_final, s.lambda_steps)
        self.eval_planner = self.agent.planner(cfg.planner, exploration_std=0.0)
        self.eval_env.append_transform(self.eval_planner.make_primer())
        self.eval_envs = EvalEnvs(
            lambda: factories.make_eval_env(cfg).append_transform(self.eval_planner.make_primer()),
            cfg.eval.num_envs,
            first=self.eval_env,
        )

        self.state = TrainState(stage="model" if cfg.offline.pretrain else "bc")
        if ckpt is not None:
            self._load(ckpt)
            if self.state.stage == "done" and self.state.env_steps < cfg.online.total_steps:
                self.state.stage = "online"  # a finished run extended by a larger budget
        if cfg.resume:
            self.logger = make_logger(cfg, self.run_dir, ckpt.get("logger"))
        else:  # a new run, also one that starts from another run's model stage
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_config(cfg, self.run_dir)
            self.logger = make_logger(cfg, self.run_dir)
        self.timer = Timer(self.state.timings)
        self._stop = StopSignals()
        self._nonfinite_streak = 0  # consecutive skipped updates (not checkpointed)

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
            with self._stop:
                while self.state.stage != "done":
                    stages[self.state.stage]()
                    self.timer.add("total_s", time.perf_counter() - start)
                    start = time.perf_counter()
                    self.state.stage = STAGES[STAGES.index(self.state.stage) + 1]
                    self.state.stage_step = 0
                    self.save()
                    if self.state.stage == "bc":  # the model stage's end, for init_from
                        keep_copy(self.run_dir / CHECKPOINT, self.run_dir / PRETRAINED_CHECKPOINT)
                    self._stop_if_signalled(saved=True)
            return self._finish()
        except RunStopped as stop:
            print(stop, file=sys.stderr)
            raise
        finally:
            if self.logger is not None and hasattr(self.logger, "close"):
                self.logger.close()

    def save(self) -> Path:
        """Atomically write the run's full state to ``<run_dir>/checkpoints/last.pt``, the
        checkpoint before it kept as ``previous.pt``; a failed write stops the run."""
        state = {
            "version": CHECKPOINT_VERSION,
            "config": self.cfg.to_dict(),
            "obs_dim": self.agent.obs_dim,
            "action_dim": self.agent.action_dim,
            "agent": self.agent.agent_state(),
            "model_loss": self.model_loss.state_dict(),  # online + EMA target networks
            "model_optim": self.model_optim.state_dict(),
            "policy_optim": self.policy_optim.state_dict(),
            "state": dataclasses.asdict(self.state),
            "buffer": self.buffer.state_dict(),  # online part; the offline part is reloaded
            "rng": rng_state(),
            "logger": None if self.logger is None else self.logger.state_dict(),
        }
        path = self.run_dir / CHECKPOINT
        try:
            return save_checkpoint(state, path, previous=self.run_dir / PREVIOUS_CHECKPOINT)
        except OSError as err:
            raise RunStopped(
                f"error: cannot write checkpoint {path} ({err.strerror or err}); the previous "
                "checkpoint is intact: free space or fix permissions, then resume=true",
                1,
            ) from err

    def _stop_if_signalled(self, *, saved: bool = False) -> None:
        """At a step boundary: after SIGTERM/SIGINT, checkpoint (unless just ``saved``) and stop."""
        if self._stop.signum is None:
            return
        where = f"stage {self.state.stage}, " + (
            f"env step {self.state.env_steps}"
            if self.state.stage == "online"
            else f"update {self.state.stage_step}"
        )
        self._stop.check(where, self.run_dir / CHECKPOINT, None if saved else self.save)

    def _record(self, logs: dict[str, list], metrics: dict) -> None:
        """Keep an update's metrics for the next log line and count a skipped update."""
        self._count_skipped(metrics)
        for key, value in metrics.items():
            logs[key].append(value)

    def _count_skipped(self, metrics: dict) -> None:
        """Count an update whose model or policy step was skipped as non-finite; stop after
        ``optim.max_nonfinite`` in a row, without saving, so the last checkpoint is one from
        before the divergence."""
        if not (metrics.get("skipped_model", 0) or metrics.get("skipped_policy", 0)):
            self._nonfinite_streak = 0
            return
        self.state.skipped_updates += 1
        self._nonfinite_streak += 1
        limit = self.cfg.optim.max_nonfinite
        if self._nonfinite_streak >= limit:
            raise RunStopped(
                f"error: {limit} consecutive updates had a non-finite loss or gradient "
                f"(optim.max_nonfinite={limit}), all skipped; stopped without saving, "
                f"{self.run_dir / CHECKPOINT} is from before the divergence",
                1,
            )

    # ------------------------------------------------------------------ stages
    def _pretrain_model(self) -> None:
        self._offline_loop("model", self.cfg.offline.model_steps, self._model_update)

    def _pretrain_bc(self) -> None:
        self._offline_loop("bc", self.cfg.offline.bc_steps, self._bc_update)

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
                    means = _mean(logs)
                    self._log(f"pretrain_{stage}", means, state.stage_step)
                    bar.set_postfix(loss=f"{sum(means.values()):.3f}")
                    logs.clear()
                if not end:
                    if due(before, state.stage_step, cfg.offline.checkpoint_every):
                        self.save()
                    self._stop_if_signalled()

    def _eval_bc(self) -> None:
        """Freeze the cloned DP as the BC policy and evaluate it (and the planner) at step 0."""
        self.agent.freeze_bc()
        bc = self._evaluate("policy", bc=True)
        self.state.bc_eval = bc.summary()
        self._log("eval", {"bc_metric": bc.metric, "bc_return": bc.return_mean}, 0)
        entry = {"env_steps": 0, "policy": self.state.bc_eval}
        if "planner" in self.cfg.eval.modes:
            planner = self._evaluate("planner")
            entry["planner"] = planner.summary()
            self._log("eval", {"planner_metric": planner.metric}, 0)
        self.state.history.append(entry)

    def _online(self) -> None:
        """Collect a batch with the planner, store it, update, then log / evaluate / checkpoint
        where their cadence falls inside the batch (TD-MPC2's online loop, with
        ``online.frames_per_batch`` env steps between update rounds)."""
        cfg, state = self.cfg, self.state
        self._build_distill_loss()
        if state.env_steps >= cfg.online.total_steps:
            return
        self._prepare_reg_targets()
        collector, planner = self._make_collector()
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
                    self._log("train", self._train_metrics(logs), state.env_steps)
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

    def _prepare_reg_targets(self) -> None:
        """``online.reg_targets=stored``: Eq. (5)'s ``a_reg`` for every offline step, drawn once
        from the frozen BC policy (again after a resume: the offline part is rebuilt)."""
        if self.cfg.online.policy_target == "offline":
            return  # Eq. (4) has no regulariser
        if self.cfg.online.reg_targets == "fresh":
            if self.buffer.online_holds(REG_TARGET_KEY):
                raise ConfigError(
                    "online.reg_targets=fresh, but this run stored its online steps with their "
                    "regulariser targets; resume it with online.reg_targets=stored"
                )
            return
        if REG_TARGET_KEY not in self.buffer.step_keys:
            with self.timer("reg_targets_s"):
                self.buffer.add_offline_entry(REG_TARGET_KEY, self._reg_targets)

    def _reg_targets(self, steps: TensorDictBase) -> torch.Tensor:
        with self._autocast():
            chunks = self.agent.bc_targets(steps.get("observation").to(self.device))
        return chunks.float().cpu()

    def _store(self, batch: TensorDictBase, logs: dict[str, list]) -> None:
        """Add a collector batch to the online buffer and count its steps, episodes, errors."""
        batch = batch.cpu()
        if REG_TARGET_KEY in self.buffer.step_keys:
            with self.timer("reg_targets_s"):
                batch.set(REG_TARGET_KEY, self._reg_targets(batch))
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
        metrics = _mean(logs)
        metrics.update(skipped_updates=self.state.skipped_updates, env_errors=self.state.env_errors)
        window = self.timer.window()
        for key, name in (("env_steps_per_s", "collection_s"), ("updates_per_s", "finetune_s")):
            seconds, count = window.get(name, (0.0, 0))
            if count:
                metrics[f"time/{key}"] = count / max(seconds, 1e-9)
        planning_s, _ = window.get("planning_s", (0.0, 0))
        steps = window.get("collection_s", (0.0, 0))[1]
        if planning_s and steps:  # the planner's time per env step (several envs share a call)
            metrics["time/planning_ms_per_step"] = 1e3 * planning_s / steps
        return metrics

    # ------------------------------------------------------------------ updates
    def _model_update(self, batch: TensorDictBase) -> dict[str, float]:
        """One Eq. (3) step on ``[B, H]`` slices, gradient clipping, EMA target update.

        Metrics stay tensors (no host synchronisation per update); they are read once per log
        line."""
        with self._autocast():
            out = self.model_loss(batch)
            loss = self.model_loss.total(out)
        grad_norm, finite = self._step(loss, self.model_params, self.model_optim)
        if finite:
            self.target_updater.step()
        metrics = {key: value.detach() for key, value in out.items()}
        metrics["grad_norm_model"] = grad_norm
        metrics["skipped_model"] = float(not finite)
        return metrics

    def _policy_update(self, batch: TensorDictBase, loss_module: DiffusionBCLoss) -> dict:
        """One chunk-policy step on one step of each slice (``optim.policy_step``), conditioned
        on ``h(s)`` (and ``s``, per ``policy.condition``); the frozen BC policy of the regulariser
        reads its own frozen encoder's ``h_BC(s)``, or its targets come stored with the steps."""
        if self.cfg.optim.policy_step == "first":
            steps = batch[:, 0]
        else:
            rows = torch.arange(batch.shape[0], device=batch.device)
            steps = batch[rows, torch.randint(batch.shape[1], rows.shape, device=batch.device)]
        obs = steps.get("observation")
        td = TensorDict({"action_chunk": steps.get("action_chunk")}, batch_size=steps.batch_size)
        with torch.no_grad(), self._autocast():
            latent = self.agent.world_model.encode(obs)
            td.set(POLICY_COND_KEY, self.agent.condition(latent, obs))
            if REG_TARGET_KEY in steps.keys():  # online.reg_targets=stored
                td.set(REG_TARGET_KEY, steps.get(REG_TARGET_KEY))
            elif loss_module.reg_policy is not None:
                td.set(_BC_COND_KEY, self.agent.bc_condition(obs))
        with self._autocast():
            out = loss_module(td)
            loss = sum(value for key, value in out.items() if key.startswith("loss_"))
        grad_norm, finite = self._step(loss, self.policy_params, self.policy_optim)
        metrics = {key: value.detach() for key, value in out.items()}
        metrics["grad_norm_policy"] = grad_norm
        metrics["skipped_policy"] = float(not finite)
        return metrics

    def _step(self, loss: torch.Tensor, params: list, optim: torch.optim.Optimizer):
        """``(grad_norm, finite)``: backward, clipping, and the optimizer step only when the
        loss and gradient norm are finite (else the parameters and optimizer state stay as
        they were). The check reads one value from the device per update."""
        optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_grad_norm_(params, self.cfg.optim.grad_clip)
        finite = bool(torch.isfinite(loss.detach()) & torch.isfinite(grad_norm))
        if finite:
            optim.step()
        return grad_norm, finite

    def _bc_update(self, batch: TensorDictBase) -> dict[str, float]:
        return self._policy_update(batch, self.bc_loss)

    def _online_update(self) -> dict[str, float]:
        t = self.state.updates
        batch = self.buffer.sample(t).to(self.device)
        metrics = self._model_update(batch)
        if self.cfg.online.policy_target == "offline":  # the bc_continued control: Eq. (4)
            metrics.update(self._bc_update(self.buffer.sample_offline().to(self.device)))
        else:
            self.distill_loss.reg_coef = self.reg_schedule(t)
            metrics.update(self._policy_update(batch, self.distill_loss))
            metrics["lambda"] = self.distill_loss.reg_coef
        self.agent.update_ema()
        metrics["beta"] = self.buffer.beta(t)
        metrics["online_fraction"] = batch.get("is_online")[:, 0].float().mean()
        self.state.updates += 1
        return metrics

    def _build_distill_loss(self) -> None:
        if self.distill_loss is None:
            self.distill_loss = self._policy_loss(
                reg_actor=self.agent.bc_actor, reg_coef=self.reg_schedule(self.state.updates)
            )

    def _policy_loss(self, **kwargs) -> DiffusionBCLoss:
        """Eq. (4) (Eq. (5) with ``reg_actor``) on the conditions :meth:`_policy_update` sets."""
        loss = DiffusionBCLoss(self.agent.actor, **kwargs)
        loss.set_keys(cond=POLICY_COND_KEY, reg_cond=_BC_COND_KEY)
        return loss

    def _autocast(self):
        """bfloat16 autocast of the update's forwards where ``optim.precision`` resolves to it."""
        return torch.autocast(
            self.device.type, dtype=self.amp_dtype or torch.float32, enabled=bool(self.amp_dtype)
        )

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, mode: str, *, bc: bool = False) -> EvalResult:
        cfg = self.cfg
        policy = self.eval_planner if mode == "planner" else self.agent.policy(bc=bc)
        name = "bc" if bc else mode
        episodes = cfg.eval.episodes or cfg.task.eval_episodes
        self.agent.eval()
        try:
            with self.timer("eval_s"):
                return evaluate(
                    policy,
                    self.eval_envs.get(episodes),
                    episodes,
                    sparse=cfg.task.sparse,
                    max_steps=cfg.task.max_episode_steps,
                    seed=cfg.seed + _EVAL_SEED_OFFSET,
                    progress=cfg.progress,
                    desc=f"eval {name}",
                )
        finally:
            self.agent.train()

    def _eval_online(self) -> None:
        entry = {"env_steps": self.state.env_steps}
        metrics = {}
        for mode in self.cfg.eval.modes:
            result = self._evaluate(mode)
            entry[mode] = result.summary()
            metrics[f"{mode}_metric"] = result.metric
            metrics[f"{mode}_return"] = result.return_mean
            if self.cfg.task.sparse:
                metrics[f"{mode}_success_rate"] = result.success_rate
        self.state.history.append(entry)
        self._log("eval", metrics, self.state.env_steps)
        write_results(self.run_dir, self._results())

    # ------------------------------------------------------------------ plumbing
    def _make_collector(self):
        cfg, state = self.cfg, self.state
        planner = self.agent.planner(cfg.planner)
        primer = planner.make_primer()
        seed = cfg.seed + state.env_steps  # a resumed run does not replay the same episodes
        env_fns = [
            partial(_make_collect_env, cfg.task, seed + i, primer)
            for i in range(cfg.online.num_envs)
        ]
        kwargs = dict(
            frames_per_batch=cfg.online.frames_per_batch,
            total_frames=-1,
            policy_device=self.device,
            env_device="cpu",
            storing_device="cpu",
            # The primer already resets the warm start; no InitTracker needed.
            auto_register_policy_transforms=False,
            ray_address=cfg.online.ray_address,  # read by online.collector=ray only
        )
        return OnlineCollector(cfg.online.collector, env_fns, planner, **kwargs), planner

    def _log(self, prefix: str, metrics: dict[str, float], step: int) -> None:
        if self.logger is None:
            return
        for key, value in metrics.items():
            if math.isfinite(value):
                self.logger.log_scalar(f"{prefix}/{key}", value, step=step)

    def _results(self) -> dict:
        cfg, state = self.cfg, self.state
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
            "run_dir": str(self.run_dir),
        }

    def _finish(self) -> dict:
        results = self._results()
        write_results(self.run_dir, results)
        plot_learning_curve(self.run_dir, self.state.history, self.state.bc_eval, results["metric"])
        return results

    def _load(self, ckpt: dict) -> None:
        agent_state = ckpt["agent"]
        other_actor = (
            TrainConfig.from_checkpoint(ckpt["config"]).policy.kind != self.cfg.policy.kind
        )
        if other_actor:  # init_from a model stage with another prior: its actor is not this one
            agent_state = {k: agent_state[k] for k in ("world_model", "critic")}
        self.agent.load_agent_state(agent_state)
        self.model_loss.load_state_dict(ckpt["model_loss"])
        self.model_optim.load_state_dict(ckpt["model_optim"])
        if not other_actor:
            self.policy_optim.load_state_dict(ckpt["policy_optim"])
        saved = dict(ckpt["state"])
        # Checkpoints from before the loop kept "next ..." counters; episode ids are the buffer's.
        ckpt["buffer"].setdefault("next_episode", saved.get("next_episode", 0))
        known = {f.name for f in dataclasses.fields(TrainState)}
        self.state = TrainState(**{k: v for k, v in saved.items() if k in known})
        self.buffer.load_state_dict(ckpt["buffer"])
        set_rng_state(ckpt["rng"])


def _mean(logs: dict[str, list]) -> dict[str, float]:
    """Means of logged values (floats or 0-d tensors), read from the device once per key."""
    return {
        key: torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in values]).mean().item()
        for key, values in logs.items()
        if values
    }


def load_pretrained(cfg: TrainConfig) -> dict:
    """The checkpoint ``cfg.init_from`` names, checked to be taken at the end of a model stage
    with the settings ``cfg`` has outside :data:`AFTER_MODEL_STAGE`; else one ConfigError."""
    path = Path(cfg.init_from)
    hint = f"point init_from at a run's {PRETRAINED_CHECKPOINT} (written when its model stage ends)"
    try:
        ckpt = load_checkpoint(path)
    except (FileNotFoundError, CheckpointError) as err:
        raise ConfigError(f"init_from: {err}; {hint}") from err
    state = ckpt.get("state", {})
    if (state.get("stage"), state.get("stage_step")) != ("bc", 0):
        where = f"stage {state.get('stage')}, update {state.get('stage_step')}"
        raise ConfigError(f"init_from: {path} is not the end of a model stage ({where}); {hint}")
    saved = _flat(TrainConfig.from_checkpoint(ckpt["config"]).to_dict())
    new = _flat(cfg.to_dict())
    changed = [
        f"{key} ({saved.get(key)!r} -> {new.get(key)!r})"
        for key in sorted(saved.keys() | new.keys())
        if saved.get(key) != new.get(key) and not key_within(key, AFTER_MODEL_STAGE)
    ]
    if changed:
        raise ConfigError(
            f"init_from: {path} was pretrained with other settings: {', '.join(changed)}; "
            f"a run started from it may change only {', '.join(AFTER_MODEL_STAGE)}"
        )
    return ckpt


def _flat(data: dict, prefix: str = "") -> dict:
    """A nested config dict as ``{"a.b": value}``."""
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def train(cfg: TrainConfig, **kwargs) -> dict:
    """Build a :class:`MODIPTrainer` and run it; returns the results dict."""
    return MODIPTrainer(cfg, **kwargs).train()
