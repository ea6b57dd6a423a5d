"""The networks of one MODIP agent, built from the typed config, and the policies made of them.

Kept apart from the trainer so that a checkpoint can be turned back into an acting policy
(:func:`load_policy`, used by ``python -m torchrl_modip.evaluate`` and by
``python -m torchrl_modip.collect policy=<checkpoint>``) without building envs, data or losses.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded

from torchrl_modip.envs import task_info
from torchrl_modip.modules import (
    POLICY_COND_KEY,
    Critic,
    LatentWorldModel,
    PolicyCondition,
    get_chunk_policy,
    make_diffusion_actor,
    make_gaussian_actor,
    make_policy_condition,
)
from torchrl_modip.planners import DPGuidedMPPIPlanner
from torchrl_modip.runtime import resolve_precision
from torchrl_modip.training.checkpoint import load_checkpoint
from torchrl_modip.training.config import PlannerConfig, TrainConfig


class MODIPAgent(nn.Module):
    """World model, critic, actor and (after pretraining) the frozen BC policy.

    The actor reads ``"policy_cond"``, built by :attr:`condition` from ``z = h(s)`` (Eq. (4)),
    and with ``policy.condition=latent+observation`` from ``s`` too; an acting policy is always
    ``encoder -> condition -> actor`` (:meth:`policy`).

    The BC policy is frozen *whole* (:meth:`freeze_bc`): a copy of the actor and a copy of the
    encoder taken at the same moment. The online encoder keeps training, and the cloned DP has
    only ever seen the latents of the encoder it was cloned on; conditioning it on the moving
    encoder would change the BC baseline and Eq. (5)'s regulariser targets as fine-tuning goes.

    With ``policy.ema_decay > 0`` the DP that acts (the planner's prior and the policy alone)
    is :attr:`acting_actor`, an EMA of the trained actor reset to it when BC is frozen, as
    Diffusion Policy acts with its EMA (measured on hopper-medium: docs/history.md, "3.3 An
    EMA of the DP").
    """

    def __init__(self, cfg: TrainConfig, obs_dim: int, action_dim: int):
        super().__init__()
        m, p = cfg.model, cfg.policy
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.gamma = cfg.loss.gamma  # the planner discounts as the critic was trained (Eq. (6))
        info = task_info(cfg.task.name)
        self.world_model = LatentWorldModel(
            obs_dim,
            action_dim,
            latent_dim=m.latent_dim,
            sparse_reward=cfg.task.sparse,
            reward_max=info.reward_max,
            enc_dim=m.enc_dim,
            mlp_dim=m.mlp_dim,
            simnorm_dim=m.simnorm_dim,
            termination=info.fails_by_termination if m.termination is None else m.termination,
        )
        self.critic = Critic(
            m.latent_dim, action_dim, mlp_dim=m.mlp_dim, behaviour_value=m.behaviour_value
        )
        self.condition = PolicyCondition(p.condition)
        cond_dim = self.condition.dim(m.latent_dim, obs_dim)
        if p.kind == "diffusion":
            self.actor = make_diffusion_actor(
                cond_dim,
                action_dim,
                chunk=p.chunk,
                denoising_steps=p.denoising_steps,
                in_key=POLICY_COND_KEY,
                hidden=p.hidden,
                blocks=p.blocks,
                dropout=p.dropout,
                emb_dim=p.emb_dim,
            )
        else:
            self.actor = make_gaussian_actor(
                cond_dim,
                action_dim,
                chunk=p.chunk,
                in_key=POLICY_COND_KEY,
                mlp_dim=p.mlp_dim,
                nll_beta=p.nll_beta,
            )
        self.ema_decay = p.ema_decay
        # Built now, not at freeze_bc: planners built before then hold it as their prior.
        self.actor_ema = self._frozen_copy(self.actor) if p.ema_decay > 0 else None
        self.bc_actor: nn.Module | None = None
        self.bc_encoder: nn.Module | None = None
        # Losses, optimizers and target updater (MODIPUpdate), attached by the trainer's set-up;
        # none on an agent loaded to act. A plain attribute: not part of the agent's modules.
        self.updater = None

    # ------------------------------------------------------------------ updates
    def update(self, batch, step: int) -> dict:
        """One online update (model + critic step with EMA targets, then the DP's distillation
        weighted by ``lambda(step)``); returns its metrics (tensors, read at log time)."""
        return self._updater().update(batch, step)

    def update_model(self, batch) -> dict:
        """One offline world-model + critic step (Eq. (3)) with the EMA target update, on
        Eq. (9)'s targets (a coupled target's policy is not cloned yet)."""
        return self._updater().update_model(batch, pretraining=True)

    def update_bc(self, batch) -> dict:
        """One offline behaviour-cloning step of the chunk policy (Eq. (4))."""
        return self._updater().update_bc(batch)

    def _updater(self):
        if self.updater is None:
            raise RuntimeError(
                "this agent has no losses or optimizers: build it with "
                "training.setup.make_update (as MODIPTrainer does) to train it"
            )
        return self.updater

    @property
    def acting_actor(self) -> nn.Module:
        """The DP that acts: the EMA of :attr:`actor` when ``policy.ema_decay > 0``."""
        return self.actor if self.actor_ema is None else self.actor_ema

    @torch.no_grad()
    def update_ema(self) -> None:
        """After a policy step: ``ema <- decay * ema + (1 - decay) * actor`` for the weights;
        buffers (the condition's running statistics) are copied, as Diffusion Policy's EMA does
        for batch norms. A no-op without an EMA."""
        if self.actor_ema is not None:
            ema, params = list(self.actor_ema.parameters()), list(self.actor.parameters())
            torch._foreach_lerp_(ema, params, 1.0 - self.ema_decay)
            for ema_buffer, buffer in zip(self.actor_ema.buffers(), self.actor.buffers()):
                ema_buffer.copy_(buffer)

    @staticmethod
    def _frozen_copy(module: nn.Module) -> nn.Module:
        return copy.deepcopy(module).requires_grad_(False).eval()

    def freeze_bc(self) -> None:
        """Freeze copies of the actor and the encoder as the BC policy (the baseline and the
        Eq. (5) regulariser), both in eval mode with no gradient; the EMA restarts from BC."""
        self.bc_actor = self._frozen_copy(self.actor)
        self.bc_encoder = self._frozen_copy(self.world_model.encoder)
        if self.actor_ema is not None:
            self.actor_ema.load_state_dict(self.actor.state_dict())

    def bc_condition(self, observation: torch.Tensor) -> torch.Tensor:
        """The frozen BC policy's condition, from its own frozen encoder's ``h_BC(s)``."""
        return self.condition(self._frozen("bc_encoder")(observation), observation)

    @torch.no_grad()
    def bc_targets(self, observation: torch.Tensor) -> torch.Tensor:
        """One chunk ``[..., H_pi, A]`` per observation from the frozen BC policy through its
        frozen encoder: Eq. (5)'s ``a_reg``, drawn ahead of the updates that use it."""
        cond = self.bc_condition(observation)
        return get_chunk_policy(self._frozen("bc_actor")).sample_chunks(cond, 1)[..., 0, :, :]

    def policy(self, bc: bool = False) -> TensorDictModuleBase:
        """``observation -> latent -> policy_cond -> action``: the acting actor alone
        (evaluation mode ``policy``), or with ``bc=True`` the frozen BC actor through its own
        frozen encoder."""
        condition = make_policy_condition(self.condition.mode)
        if bc:
            encoder = TensorDictModule(self._frozen("bc_encoder"), ["observation"], ["latent"])
            return TensorDictSequential(encoder, condition, self._frozen("bc_actor"))
        return TensorDictSequential(self.world_model, condition, self.acting_actor)

    def train(self, mode: bool = True) -> MODIPAgent:
        """Like ``nn.Module.train``, but the frozen BC policy and the EMA stay in eval mode."""
        super().train(mode)
        for frozen in (self.actor_ema, self.bc_actor, self.bc_encoder):
            if frozen is not None:
                frozen.eval()
        return self

    def _frozen(self, name: str) -> nn.Module:
        module = getattr(self, name)
        if module is None:
            raise RuntimeError("no BC policy yet: call freeze_bc() after pretraining")
        return module

    def planner(
        self,
        planner_cfg: PlannerConfig,
        *,
        exploration_std: float | None = None,
        prior: object | None = None,
    ) -> DPGuidedMPPIPlanner:
        """The DP-guided MPPI planner over this agent's networks (a TorchRL policy), with every
        ``PlannerConfig`` setting passed by name; ``exploration_std`` replaces the config's,
        ``prior`` the proposals (default: :attr:`acting_actor`)."""
        device = next(self.world_model.parameters()).device
        amp_dtype, compile, _ = resolve_precision(
            planner_cfg.precision, planner_cfg.compile, device
        )
        settings = planner_cfg.planner_kwargs()
        if exploration_std is not None:
            settings["exploration_std"] = exploration_std
        spec = Bounded(-1.0, 1.0, shape=(self.action_dim,), device=device)
        return DPGuidedMPPIPlanner(
            self.world_model,
            self.critic,
            spec,
            prior=self.acting_actor if prior is None else prior,
            prior_condition=self.condition,
            gamma=self.gamma,
            amp_dtype=amp_dtype,
            compile=compile,
            **settings,
        ).to(device)

    def agent_state(self) -> dict:
        """State dicts of every network (target networks live in the losses' state)."""
        state = {
            "world_model": self.world_model.state_dict(),
            "critic": self.critic.state_dict(),
            "actor": self.actor.state_dict(),
        }
        if self.actor_ema is not None:
            state["actor_ema"] = self.actor_ema.state_dict()
        if self.bc_actor is not None:
            state["bc_actor"] = self.bc_actor.state_dict()
            state["bc_encoder"] = self.bc_encoder.state_dict()
        return state

    def load_agent_state(self, state: dict) -> None:
        """Load :meth:`agent_state`; without ``"actor"`` (a model stage of another prior) the
        actor keeps its initialisation."""
        self.world_model.load_state_dict(state["world_model"])
        self.critic.load_state_dict(state["critic"])
        if "actor" not in state:
            return
        self.actor.load_state_dict(state["actor"])
        if "bc_actor" in state:
            if "bc_encoder" not in state:
                raise ValueError(
                    "checkpoint has a BC actor but no frozen BC encoder (written before the BC "
                    "policy was frozen whole); retrain, or evaluate it in planner/policy mode"
                )
            self.freeze_bc()
            self.bc_actor.load_state_dict(state["bc_actor"])
            self.bc_encoder.load_state_dict(state["bc_encoder"])
        if self.actor_ema is not None:  # after freeze_bc, which resets it; none saved: the actor
            self.actor_ema.load_state_dict(state.get("actor_ema", state["actor"]))


def load_agent(
    path: str | Path, device: str | torch.device = "cpu", *, ema: bool = True
) -> tuple[MODIPAgent, TrainConfig]:
    """Rebuild the agent of a checkpoint written by the trainer, in eval mode on ``device``;
    ``ema=False`` drops the DP's EMA (``policy.ema_decay > 0``) so the trained weights act."""
    ckpt = load_checkpoint(path, map_location=device)
    if "agent" not in ckpt or "config" not in ckpt:
        raise ValueError(f"{path}: not a MODIP training checkpoint (no 'agent'/'config' entry)")
    cfg = TrainConfig.from_checkpoint(ckpt["config"])
    agent = MODIPAgent(cfg, ckpt["obs_dim"], ckpt["action_dim"])
    agent.load_agent_state(ckpt["agent"])
    if not ema:
        agent.actor_ema = None
    return agent.to(device).eval(), cfg


def load_policy(
    path: str | Path,
    device: str | torch.device = "cpu",
    *,
    mode: str = "planner",
    ema: bool = True,
) -> TensorDictModuleBase:
    """A TorchRL policy (reads ``"observation"``, writes ``"action"``) from a checkpoint.

    ``mode="planner"`` (default) is MODIP's acting policy, the DP-guided planner, without
    exploration noise; ``"policy"`` the fine-tuned actor alone; ``"bc"`` the frozen BC one.
    ``ema=False``: the trained DP acts where the run acted with its EMA (:func:`load_agent`).
    """
    agent, cfg = load_agent(path, device, ema=ema)
    if mode == "planner":
        return agent.planner(cfg.planner, exploration_std=0.0)
    if mode in ("policy", "bc"):
        return agent.policy(bc=mode == "bc")
    raise ValueError(f"mode must be planner, policy or bc, got {mode!r}")
