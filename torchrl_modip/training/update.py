"""The update maths of one MODIP agent (TD-MPC2's ``tdmpc2.py`` to the trainer's loop): the
world-model + critic step (Eq. (3), EMA targets), the chunk policy's steps (Eq. (4) offline,
Eq. (5) online with the frozen-BC regulariser weighted by ``lambda(t)``, or the ``tdmpc2``
ablation's TD-MPC2 objective), gradient clipping, bfloat16 autocast and the non-finite guard.
:class:`MODIPAgent` holds one and exposes it as ``update`` / ``update_model`` / ``update_bc``;
the trainer only samples, counts and logs.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import nullcontext

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn.utils import clip_grad_norm_
from torchrl.objectives import SoftUpdate

from torchrl_modip.modules import POLICY_COND_KEY
from torchrl_modip.objectives import DiffusionBCLoss, MODIPLoss, TDMPC2PolicyLoss
from torchrl_modip.training.config import ConfigError, TrainConfig
from torchrl_modip.training.schedules import LinearSchedule

# Eq. (5)'s a_reg stored with each step (online.reg_targets=stored); DiffusionBCLoss's reg_chunk
REG_TARGET_KEY = DiffusionBCLoss.default_keys.reg_chunk
_BC_COND_KEY = "bc_" + POLICY_COND_KEY  # the frozen BC policy's condition in an update


def optimized_params(optim: torch.optim.Optimizer) -> list[torch.nn.Parameter]:
    """The parameters ``optim`` steps: those whose gradients an update clips (also for an
    optimizer swapped in through :class:`~torchrl_modip.training.factories.Factories`)."""
    return [p for group in optim.param_groups for p in group["params"]]


class MODIPUpdate:
    """Losses, optimizers and target updater of one agent, and the steps made of them.

    Args:
        cfg: the typed configuration; its ``optim``, ``schedule`` and ``online.policy_target``
            settings are read once here.
        agent: the :class:`~torchrl_modip.training.agent.MODIPAgent` whose networks train.
        model_loss, target_updater: Eq. (3)'s loss and the ``SoftUpdate`` of its targets.
        model_optim, policy_optim: the optimizers of the loss's and the actor's parameters.
        amp_dtype: the autocast dtype of the forwards (``None``: float32).
        sample_offline: offline-only batches on the update's device, for the ``bc_continued``
            control (``online.policy_target=offline``), whose online DP step is Eq. (4).

    With ``online.policy_target=tdmpc2`` (the ``tdmpc2`` ablation) the online policy step is
    TD-MPC2's objective (:class:`~torchrl_modip.objectives.TDMPC2PolicyLoss`) in place of Eq. (5):
    the Gaussian prior, conditioned on the latent alone, maximises Q at the latents of the batch.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        agent,
        model_loss: MODIPLoss,
        target_updater: SoftUpdate,
        model_optim: torch.optim.Optimizer,
        policy_optim: torch.optim.Optimizer,
        *,
        amp_dtype: torch.dtype | None = None,
        sample_offline: Callable[[], TensorDictBase] | None = None,
    ):
        self.agent = agent
        self.model_loss, self.target_updater = model_loss, target_updater
        self.model_optim, self.policy_optim = model_optim, policy_optim
        self.model_params = optimized_params(model_optim)  # what the updates clip
        self.policy_params = optimized_params(policy_optim)
        self.device = torch.device(cfg.device)
        self.amp_dtype = amp_dtype
        self.grad_clip = cfg.optim.grad_clip
        self.policy_step = cfg.optim.policy_step
        self.bc_continued = cfg.online.policy_target == "offline"
        self.tdmpc2_loss = self._tdmpc2_loss(cfg) if cfg.online.policy_target == "tdmpc2" else None
        if self.bc_continued and sample_offline is None:
            raise ValueError("online.policy_target=offline needs sample_offline")
        self.sample_offline = sample_offline
        self.store_reg_targets = cfg.online.reg_targets == "stored"
        s = cfg.schedule
        self.reg_schedule = LinearSchedule(s.lambda0, s.lambda_final, s.lambda_steps)
        self.bc_loss = self._policy_loss()  # Eq. (4), offline stage
        self.distill_loss: DiffusionBCLoss | None = None  # Eq. (5), built once BC is frozen

    # ------------------------------------------------------------------ public
    def update(self, batch: TensorDictBase, step: int) -> dict:
        """One online update at online update ``step`` (``t`` of ``lambda(t)``): the model
        step on ``batch``, then the DP's step (Eq. (5) on the same batch, the ``bc_continued``
        control's Eq. (4) on an offline batch, or the ``tdmpc2`` ablation's objective on the same
        batch), then the DP's EMA."""
        metrics = self.update_model(batch)
        if self.bc_continued:
            metrics.update(self.update_bc(self.sample_offline()))
        elif self.tdmpc2_loss is not None:
            metrics.update(self.update_tdmpc2(batch))
        else:
            distill = self.build_distill_loss(step)
            distill.reg_coef = self.reg_schedule(step)
            metrics.update(self.policy_update(batch, distill))
            metrics["lambda"] = distill.reg_coef
        self.agent.update_ema()
        metrics["online_fraction"] = batch.get("is_online")[:, 0].float().mean()
        return metrics

    def update_model(self, batch: TensorDictBase, *, pretraining: bool = False) -> dict:
        """One Eq. (3) step on ``[B, H]`` slices, gradient clipping, EMA target update;
        ``pretraining``: with Eq. (9)'s targets whatever ``loss.policy_coupled_targets`` says
        (the model stage comes before the policy's BC).

        Metrics stay tensors (no host synchronisation per update); they are read once per log
        line."""
        independent = self.model_loss.independent_targets() if pretraining else nullcontext()
        with self.autocast(), independent:
            out = self.model_loss(batch)
            loss = self.model_loss.total(out)
        grad_norm, finite = self._step(loss, self.model_params, self.model_optim)
        if finite:
            self.target_updater.step()
        metrics = {key: value.detach() for key, value in out.items()}
        metrics["grad_norm_model"] = grad_norm
        metrics["skipped_model"] = float(not finite)
        return metrics

    def update_bc(self, batch: TensorDictBase) -> dict:
        """One Eq. (4) step of the chunk policy (offline pretraining, ``bc_continued``)."""
        return self.policy_update(batch, self.bc_loss)

    def policy_update(self, batch: TensorDictBase, loss_module: DiffusionBCLoss) -> dict:
        """One chunk-policy step on one step of each slice (``optim.policy_step``), conditioned
        on ``h(s)`` (and ``s``, per ``policy.condition``); the frozen BC policy of the regulariser
        reads its own frozen encoder's ``h_BC(s)``, or its targets come stored with the steps."""
        if self.policy_step == "first":
            steps = batch[:, 0]
        else:
            rows = torch.arange(batch.shape[0], device=batch.device)
            steps = batch[rows, torch.randint(batch.shape[1], rows.shape, device=batch.device)]
        obs = steps.get("observation")
        td = TensorDict({"action_chunk": steps.get("action_chunk")}, batch_size=steps.batch_size)
        with torch.no_grad(), self.autocast():
            latent = self.agent.world_model.encode(obs)
            td.set(POLICY_COND_KEY, self.agent.condition(latent, obs))
            if REG_TARGET_KEY in steps.keys():  # online.reg_targets=stored
                td.set(REG_TARGET_KEY, steps.get(REG_TARGET_KEY))
            elif loss_module.reg_policy is not None:
                td.set(_BC_COND_KEY, self.agent.bc_condition(obs))
        return self._policy_step(loss_module, td)

    def update_tdmpc2(self, batch: TensorDictBase) -> dict:
        """One step of TD-MPC2's policy objective at the online encoder's latents of every
        state of each slice, ``h(s_0)..h(s_H)`` (TD-MPC2 trains its policy on ``H + 1`` latents
        of each slice too)."""
        obs = torch.cat([batch.get("observation"), batch.get(("next", "observation"))[:, -1:]], 1)
        with torch.no_grad(), self.autocast():
            latent = self.agent.world_model.encode(obs)
        td = TensorDict({"latent": latent}, batch_size=latent.shape[:2])
        return self._policy_step(self.tdmpc2_loss, td)

    def build_distill_loss(self, step: int) -> DiffusionBCLoss:
        """Eq. (5)'s loss over the frozen BC policy, built at the first online update (or
        resume) with ``lambda(step)``; needs :meth:`MODIPAgent.freeze_bc` first."""
        if self.distill_loss is None:
            self.distill_loss = self._policy_loss(
                reg_actor=self.agent.bc_actor, reg_coef=self.reg_schedule(step)
            )
        return self.distill_loss

    def needs_offline_reg_targets(self, buffer) -> bool:
        """Whether Eq. (5)'s ``a_reg`` is still to be drawn for ``buffer``'s offline steps
        (``online.reg_targets=stored``; none for ``bc_continued`` and ``tdmpc2``, whose policy
        steps have no regulariser). A ``fresh`` resume of a run that stored them is refused."""
        if self.bc_continued or self.tdmpc2_loss is not None:
            return False
        if not self.store_reg_targets:
            if buffer.online_holds(REG_TARGET_KEY):
                raise ConfigError(
                    "online.reg_targets=fresh, but this run stored its online steps with their "
                    "regulariser targets; resume it with online.reg_targets=stored"
                )
            return False
        return REG_TARGET_KEY not in buffer.step_keys

    def reg_targets(self, steps: TensorDictBase) -> torch.Tensor:
        """Eq. (5)'s ``a_reg`` for ``steps`` (``online.reg_targets=stored``), on the CPU."""
        with self.autocast():
            chunks = self.agent.bc_targets(steps.get("observation").to(self.device))
        return chunks.float().cpu()

    def autocast(self):
        """bfloat16 autocast of the update's forwards where ``optim.precision`` resolves to it."""
        return torch.autocast(
            self.device.type, dtype=self.amp_dtype or torch.float32, enabled=bool(self.amp_dtype)
        )

    def state_dict(self) -> dict:
        """The checkpoint's ``model_loss`` (online + EMA target networks) and optimizer entries,
        and with ``online.policy_target=tdmpc2`` its Q scale ``policy_scale``."""
        state = {
            "model_loss": self.model_loss.state_dict(),
            "model_optim": self.model_optim.state_dict(),
            "policy_optim": self.policy_optim.state_dict(),
        }
        if self.tdmpc2_loss is not None:
            state["policy_scale"] = self.tdmpc2_loss.scale.state_dict()
        return state

    def load_state_dict(self, state: dict, *, policy: bool = True) -> None:
        """Load :meth:`state_dict`'s entries; ``policy=False`` keeps the actor's optimizer
        fresh (a model stage of another prior, whose actor is not this one), and so does a
        checkpoint without ``policy_scale`` its Q scale (a run whose policy step was not
        TD-MPC2's)."""
        self.model_loss.load_state_dict(state["model_loss"])
        self.model_optim.load_state_dict(state["model_optim"])
        if policy:
            self.policy_optim.load_state_dict(state["policy_optim"])
            if self.tdmpc2_loss is not None and "policy_scale" in state:
                self.tdmpc2_loss.scale.load_state_dict(state["policy_scale"])

    # ------------------------------------------------------------------ internals
    def _step(self, loss: torch.Tensor, params: list, optim: torch.optim.Optimizer):
        """``(grad_norm, finite)``: backward, clipping, and the optimizer step only when the
        loss and gradient norm are finite (else the parameters and optimizer state stay as
        they were). The check reads one value from the device per update."""
        optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_grad_norm_(params, self.grad_clip)
        finite = bool(torch.isfinite(loss.detach()) & torch.isfinite(grad_norm))
        if finite:
            optim.step()
        return grad_norm, finite

    def _policy_step(self, loss_module, td: TensorDictBase) -> dict:
        """One actor step on the sum of ``loss_module(td)``'s ``loss_*`` entries."""
        with self.autocast():
            out = loss_module(td)
            loss = sum(value for key, value in out.items() if key.startswith("loss_"))
        grad_norm, finite = self._step(loss, self.policy_params, self.policy_optim)
        metrics = {key: value.detach() for key, value in out.items()}
        metrics["grad_norm_policy"] = grad_norm
        metrics["skipped_policy"] = float(not finite)
        return metrics

    def _tdmpc2_loss(self, cfg: TrainConfig) -> TDMPC2PolicyLoss:
        """TD-MPC2's policy objective over the agent's networks, with TD-MPC2's ties: its
        ``rho`` is the world model's rollout weight, its scale's rate the targets' ``tau``."""
        return TDMPC2PolicyLoss(
            self.agent.actor,
            self.agent.critic,
            world_model=self.agent.world_model,
            entropy_coef=cfg.online.entropy_coef,
            rho=cfg.loss.rollout_coef,
            scale_tau=cfg.loss.tau,
        )

    def _policy_loss(self, **kwargs) -> DiffusionBCLoss:
        """Eq. (4) (Eq. (5) with ``reg_actor``) on the conditions :meth:`policy_update` sets."""
        loss = DiffusionBCLoss(self.agent.actor, **kwargs)
        loss.set_keys(cond=POLICY_COND_KEY, reg_cond=_BC_COND_KEY)
        return loss
