"""The ``make_*`` factories the trainer builds its parts with (TorchRL's ``sota-implementations``
``utils.py`` style): each takes the typed config (and the parts it depends on) and returns one
part, so a script can build the parts alone, or swap one in :class:`MODIPTrainer` through
:class:`Factories`::

    def my_optimizers(cfg, model_loss, actor):
        return torch.optim.AdamW(...), torch.optim.AdamW(...)

    MODIPTrainer(cfg, factories=Factories(make_optimizers=my_optimizers)).train()
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives import SoftUpdate

from torchrl_modip.data import OfflineOnlineBuffer
from torchrl_modip.objectives import MODIPLoss
from torchrl_modip.training.agent import MODIPAgent
from torchrl_modip.training.config import TrainConfig
from torchrl_modip.training.tasks import make_task_env

EVAL_SEED_OFFSET = 10_000  # eval envs never share seeds with the collection envs


def make_eval_env(cfg: TrainConfig) -> EnvBase:
    """The evaluation env: the task's env, seeded apart from the collection envs."""
    return make_task_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET, device=cfg.device)


def make_agent(cfg: TrainConfig, obs_dim: int, action_dim: int) -> MODIPAgent:
    """World model, critic and actor, on ``cfg.device``."""
    return MODIPAgent(cfg, obs_dim, action_dim).to(cfg.device)


def make_offline_buffer(cfg: TrainConfig, offline: TensorDictBase) -> OfflineOnlineBuffer:
    """The replay of App. C: the offline data, and online data mixed in at ``beta(t)``."""
    s = cfg.schedule
    return OfflineOnlineBuffer(
        offline,
        online_capacity=cfg.online.online_capacity,
        slice_len=cfg.planner.horizon,
        batch_size=cfg.optim.batch_size,
        beta0=s.beta0,
        beta_final=s.beta_final,
        beta_steps=s.beta_steps,
        chunk_len=cfg.policy.chunk,
        sampler=cfg.optim.sampler,
    )


def make_model_loss(cfg: TrainConfig, agent: MODIPAgent) -> tuple[MODIPLoss, SoftUpdate]:
    """The world-model + critic loss (Eq. (3)) and the EMA updater of its target networks."""
    loss = cfg.loss
    model_loss = MODIPLoss(
        agent.world_model,
        agent.critic,
        gamma=loss.gamma,
        rollout_coef=loss.rollout_coef,
        consistency_coef=loss.consistency_coef,
        reward_coef=loss.reward_coef,
        value_coef=loss.value_coef,
        termination_coef=loss.termination_coef,
        rho=loss.rho,
        rho_means=loss.rho_means,
        indicator_vs=loss.indicator_vs,
        td_steps=loss.td_steps,
        policy_coupled=loss.policy_coupled_targets,
        actor=agent.actor if loss.policy_coupled_targets else None,
    )
    return model_loss, SoftUpdate(model_loss, tau=loss.tau)


def make_optimizers(
    cfg: TrainConfig, model_loss: MODIPLoss, actor: torch.nn.Module
) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
    """Adam for the world model + critic (the loss's trainable parameters) and for the actor.

    ``foreach``: multi-tensor Adam. Not ``fused=True``: the fused kernel does not bump the
    parameters' version counters, by which the planner's fused evaluator sees new weights.
    The update (:class:`MODIPUpdate`) clips the gradients of exactly the parameters these
    optimizers hold.
    """
    model_params = [p for p in model_loss.parameters() if p.requires_grad]
    model_optim = torch.optim.Adam(model_params, lr=cfg.optim.lr, foreach=True)
    policy_optim = torch.optim.Adam(actor.parameters(), lr=cfg.optim.lr, foreach=True)
    return model_optim, policy_optim


@dataclass(frozen=True)
class Factories:
    """The makers :class:`MODIPTrainer` builds its parts with; replace one (same signature) to
    swap that part. A resumed run loads its checkpoint into the parts these build, so a
    replacement must build parts with the same state-dict layout to resume a run."""

    make_eval_env: Callable[[TrainConfig], EnvBase] = make_eval_env
    make_agent: Callable[[TrainConfig, int, int], MODIPAgent] = make_agent
    make_offline_buffer: Callable[[TrainConfig, TensorDictBase], OfflineOnlineBuffer] = (
        make_offline_buffer
    )
    make_model_loss: Callable[[TrainConfig, MODIPAgent], tuple[MODIPLoss, SoftUpdate]] = (
        make_model_loss
    )
    make_optimizers: Callable[..., tuple[torch.optim.Optimizer, torch.optim.Optimizer]] = (
        make_optimizers
    )
