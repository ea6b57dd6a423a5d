"""What a :class:`~torchrl_modip.training.trainer.MODIPTrainer` is wired from: the checkpoint
it starts from (``resume``, with the keys a resume may change, or ``init_from`` another run's
model stage, checked here), the seeded parts built by
:class:`~torchrl_modip.training.factories.Factories` with the agent's update attached, and the
online collector."""

from __future__ import annotations

import random
import sys
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, RewardSum, Transform

from torchrl_modip.data import OfflineOnlineBuffer, check_dataset_matches_env, dataset_fingerprint
from torchrl_modip.planners import DPGuidedMPPIPlanner
from torchrl_modip.runtime import resolve_precision
from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.checkpoint import (
    CheckpointError,
    check_same_dataset,
    load_checkpoint,
    load_checkpoint_or_previous,
    set_rng_state,
)
from torchrl_modip.training.collection import OnlineCollector
from torchrl_modip.training.config import ConfigError, TaskConfig, TrainConfig, key_within
from torchrl_modip.training.evaluation import EvalEnvs
from torchrl_modip.training.factories import Factories
from torchrl_modip.training.outputs import (
    CHECKPOINT,
    PRETRAINED_CHECKPOINT,
    PREVIOUS_CHECKPOINT,
    break_hard_links,
)
from torchrl_modip.training.state import TrainState
from torchrl_modip.training.tasks import load_task_dataset, make_task_env
from torchrl_modip.training.update import MODIPUpdate

# Keys a resumed run may change: how long it runs, how it is evaluated, logged and checkpointed,
# and where its dataset is found. Everything else (sizes, losses, data, seed, device) is the run.
SAFE_ON_RESUME = (
    "online.total_steps",
    "eval",
    "offline.log_every",
    "offline.checkpoint_every",
    "online.log_every",
    "online.checkpoint_every",
    "logger",
    "progress",
    "task.dataset_root",
    "online.ray_address",
)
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


def open_checkpoint(cfg: TrainConfig, run_dir: Path) -> dict | None:
    """The checkpoint a run starts from: ``run_dir``'s ``last.pt`` (or ``previous.pt``) with
    ``cfg.resume``, the checked ``cfg.init_from``, else ``None`` (a fresh run)."""
    if cfg.resume:
        break_hard_links(run_dir)  # a copied run writes into its own files
        ckpt, note = load_checkpoint_or_previous(
            run_dir / CHECKPOINT, run_dir / PREVIOUS_CHECKPOINT
        )
        if note:
            print(f"resume: {note}", file=sys.stderr)
        return ckpt
    return load_pretrained(cfg) if cfg.init_from else None


def seed_everything(seed: int) -> None:
    """Seed torch, NumPy and Python's ``random``, before any part is built."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


class Parts(NamedTuple):
    """The parts one run trains and evaluates with."""

    agent: MODIPAgent  # with its MODIPUpdate attached (agent.updater)
    buffer: OfflineOnlineBuffer
    eval_env: EnvBase
    eval_envs: EvalEnvs
    eval_planner: DPGuidedMPPIPlanner
    dataset_fingerprint: str  # of the offline data, stored with each checkpoint


def make_parts(
    cfg: TrainConfig, factories: Factories, dataset: TensorDictBase | None = None
) -> Parts:
    """Build every part through ``factories``: the eval env (checked against the offline
    ``dataset``, default: loaded from ``cfg.task``), the agent with its update, the replay,
    and the deterministic evaluation planner on ``cfg.eval.num_envs`` envs."""
    eval_env = factories.make_eval_env(cfg)
    offline = load_task_dataset(cfg.task) if dataset is None else dataset
    check_dataset_matches_env(offline, eval_env, name=cfg.task.dataset)
    fingerprint = dataset_fingerprint(offline)
    obs_dim = eval_env.observation_spec["observation"].shape[-1]
    action_dim = eval_env.action_spec.shape[-1]
    agent = factories.make_agent(cfg, obs_dim, action_dim)
    buffer = factories.make_offline_buffer(cfg, offline)
    agent.updater = make_update(cfg, agent, buffer, factories)
    eval_planner = agent.planner(cfg.planner, exploration_std=0.0)
    eval_env.append_transform(eval_planner.make_primer())
    eval_envs = EvalEnvs(
        lambda: factories.make_eval_env(cfg).append_transform(eval_planner.make_primer()),
        cfg.eval.num_envs,
        first=eval_env,
    )
    return Parts(agent, buffer, eval_env, eval_envs, eval_planner, fingerprint)


def make_update(
    cfg: TrainConfig, agent: MODIPAgent, buffer: OfflineOnlineBuffer, factories: Factories
) -> MODIPUpdate:
    """The agent's losses, optimizers and target updater (from ``factories``) in one
    :class:`MODIPUpdate`, its forwards autocast as ``optim.precision`` resolves."""
    device = torch.device(cfg.device)
    model_loss, target_updater = factories.make_model_loss(cfg, agent)
    model_optim, policy_optim = factories.make_optimizers(cfg, model_loss, agent.actor)
    amp_dtype, _, update_note = resolve_precision(cfg.optim.precision, False, device)
    _, _, planner_note = resolve_precision(cfg.planner.precision, cfg.planner.compile, device)
    if cfg.progress:
        print(f"updates: {update_note.split(', ')[0]}; planner: {planner_note}")
    return MODIPUpdate(
        cfg,
        agent,
        model_loss,
        target_updater,
        model_optim,
        policy_optim,
        amp_dtype=amp_dtype,
        sample_offline=lambda: buffer.sample_offline().to(device),
    )


def load_training_state(agent: MODIPAgent, ckpt: dict, cfg: TrainConfig) -> None:
    """Load a trainer checkpoint's networks, loss targets and optimizers into ``agent`` and its
    update; from a model stage of another prior (``init_from``) the actor and its optimizer
    keep their initialisation."""
    agent_state = ckpt["agent"]
    other_actor = TrainConfig.from_checkpoint(ckpt["config"]).policy.kind != cfg.policy.kind
    if other_actor:
        agent_state = {k: agent_state[k] for k in ("world_model", "critic")}
    agent.load_agent_state(agent_state)
    agent.updater.load_state_dict(ckpt, policy=not other_actor)


def start_state(cfg: TrainConfig, ckpt: dict | None, parts: Parts, checkpoint: Path) -> TrainState:
    """The counters a run starts from: fresh, or ``ckpt``'s, its networks, optimizers, online
    buffer and RNG states loaded into ``parts``. A resume refuses other data than ``checkpoint``
    was trained on; a finished run given a larger ``online.total_steps`` goes back online."""
    if cfg.resume:
        check_same_dataset(ckpt, parts.dataset_fingerprint, cfg.task.dataset, checkpoint)
    if ckpt is None:
        return TrainState(stage="model" if cfg.offline.pretrain else "bc")
    load_training_state(parts.agent, ckpt, cfg)
    saved = dict(ckpt["state"])
    # Checkpoints from before the loop kept "next ..." counters; episode ids are the buffer's.
    ckpt["buffer"].setdefault("next_episode", saved.get("next_episode", 0))
    state = TrainState.from_checkpoint(saved)
    parts.buffer.load_state_dict(ckpt["buffer"])
    set_rng_state(ckpt["rng"])
    if state.stage == "done" and state.env_steps < cfg.online.total_steps:
        state.stage = "online"  # a finished run extended by a larger budget
    return state


def make_collect_env(task: TaskConfig, seed: int, primer: Transform) -> EnvBase:
    """Module-level env factory (picklable for multi-process collectors); ``RewardSum``
    reports the return of each training episode."""
    env = make_task_env(task, seed=seed, primer=primer)
    env.append_transform(RewardSum())
    return env


def make_collector(
    cfg: TrainConfig, agent: MODIPAgent, env_steps: int
) -> tuple[OnlineCollector, DPGuidedMPPIPlanner]:
    """The online collector over ``online.num_envs`` envs and the exploring planner it runs;
    seeded by ``env_steps`` so that a resumed run does not replay the same episodes."""
    planner = agent.planner(cfg.planner)
    primer = planner.make_primer()
    seed = cfg.seed + env_steps
    env_fns = [
        partial(make_collect_env, cfg.task, seed + i, primer) for i in range(cfg.online.num_envs)
    ]
    kwargs = dict(
        frames_per_batch=cfg.online.frames_per_batch,
        total_frames=-1,
        policy_device=torch.device(cfg.device),
        env_device="cpu",
        storing_device="cpu",
        # The primer already resets the warm start; no InitTracker needed.
        auto_register_policy_transforms=False,
        ray_address=cfg.online.ray_address,  # read by online.collector=ray only
    )
    return OnlineCollector(cfg.online.collector, env_fns, planner, **kwargs), planner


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
