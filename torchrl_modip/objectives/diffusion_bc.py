"""Behaviour-cloning loss of MODIP's chunk policy: MPC-to-policy distillation (Sec. 4.1, App. C).

The policy is trained with its own supervised objective on action chunks from the replay
(offline demonstrations, then planner-generated online steps): the DP denoising loss, Eq. (4)
(Eq. (2) with the latent as condition), or the Gaussian actor's negative log-likelihood. During
fine-tuning a frozen copy of the pretrained BC policy regularises it, Eq. (5).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from torchrl_modip.modules import get_chunk_policy
from torchrl_modip.objectives.keys import read_key


class DiffusionBCLoss(LossModule):
    """``L_pi = L_DP(a_data) + lambda(t) L_DP(a_reg)`` (Eqs. (4)–(5)).

    Args:
        actor: the trained chunk policy, or the ProbabilisticActor holding one (any object
            :func:`~torchrl_modip.modules.get_chunk_policy` accepts). Its ``bc_loss(cond, chunk)``
            gives the per-batch loss: denoising MSE for the DP, NLL for the Gaussian actor.

    Keyword Args:
        reg_actor: the frozen pretrained BC policy of Eq. (5) (e.g. a ``copy.deepcopy`` of
            ``actor`` taken after pretraining). It is frozen in place (``requires_grad_(False)``)
            and only sampled, without gradient (chunk policies sample in eval mode, so without
            dropout). It must not share parameters with ``actor``.
        reg_coef: ``lambda(t)``; a plain attribute, so the trainer can anneal it (App. C).

    Keys (``loss.set_keys(...)``, TorchRL's convention):

    * ``cond`` (default ``"latent"``): the trained policy's condition; in MODIP's trainer
      ``"policy_cond"``, built from ``z = h(s)`` of the online encoder (``PolicyCondition``).
      Detached: this loss never trains the encoder.
    * ``reg_cond`` (default ``"bc_latent"``; read only with a ``reg_actor``): the frozen BC
      policy's condition, built from ``z_BC = h_BC(s)`` of the encoder frozen with it. The BC
      policy is frozen whole, so its targets ``a_reg`` do not drift as the online encoder trains.
    * ``reg_chunk`` (default ``"bc_action_chunk"``; optional): ``a_reg`` drawn beforehand. When
      the input holds it, it is used as is and the BC policy is not sampled (``reg_cond`` is
      then not read): the frozen policy's samples for a stored state never change in
      distribution, so they can be drawn once when the step is stored.
    * ``action_chunk`` (default ``"action_chunk"``): target chunks ``[B, H_pi, A]`` (one episode,
      padded at its end by repeating the last action; see ``torchrl_modip.data.add_action_chunks``).

    Input: a TensorDict of batch ``[B]`` with these keys; not modified. A missing key raises a
    ``KeyError`` that names it. Output: ``loss_diffusion`` and, with a ``reg_actor``,
    ``loss_diffusion_reg`` (already multiplied by ``reg_coef``); their sum is Eq. (5).

    Examples:
        >>> import copy
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_modip.modules import make_diffusion_actor
        >>> from torchrl_modip.objectives import DiffusionBCLoss
        >>> actor = make_diffusion_actor(11, 3, chunk=4, hidden=64)
        >>> loss = DiffusionBCLoss(actor, reg_actor=copy.deepcopy(actor), reg_coef=0.5)
        >>> loss.set_keys(cond="observation", reg_cond="observation")
        >>> batch = TensorDict(
        ...     observation=torch.randn(8, 11), action_chunk=torch.zeros(8, 4, 3), batch_size=[8]
        ... )
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['loss_diffusion', 'loss_diffusion_reg']
        >>> (out["loss_diffusion"] + out["loss_diffusion_reg"]).backward()  # Eq. (5)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            cond: condition of the trained policy. Defaults to ``"latent"``.
            reg_cond: condition of the frozen BC policy. Defaults to ``"bc_latent"``.
            reg_chunk: ``a_reg`` drawn beforehand (optional). Defaults to ``"bc_action_chunk"``.
            action_chunk: target action chunks. Defaults to ``"action_chunk"``.
        """

        cond: NestedKey = "latent"
        reg_cond: NestedKey = "bc_latent"
        reg_chunk: NestedKey = "bc_action_chunk"
        action_chunk: NestedKey = "action_chunk"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor: nn.Module
    actor_params: TensorDictParams
    target_actor_params: TensorDictParams

    def __init__(
        self,
        actor: nn.Module,
        *,
        reg_actor: nn.Module | None = None,
        reg_coef: float = 1.0,
    ) -> None:
        super().__init__()
        self.convert_to_functional(actor, "actor")
        # The policy module inside ``actor``, called with ``actor_params`` swapped in; kept out
        # of the module tree like ``actor`` itself (its parameters live in ``actor_params``).
        self.__dict__["chunk_policy"] = get_chunk_policy(actor)
        if reg_actor is not None:
            shared = {id(p) for p in actor.parameters()} & {id(p) for p in reg_actor.parameters()}
            if shared:
                raise ValueError(
                    "DiffusionBCLoss: reg_actor shares parameters with actor; pass a frozen copy "
                    "(e.g. copy.deepcopy(actor)) of the pretrained BC policy."
                )
            reg_actor = get_chunk_policy(reg_actor).requires_grad_(False)
        self.reg_policy = reg_actor
        self.reg_coef = reg_coef
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        reg = [] if self.reg_policy is None else [keys.reg_cond]
        self._in_keys = [keys.cond, *reg, keys.action_chunk]

    @property
    def in_keys(self) -> list[NestedKey]:
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        return ["loss_diffusion"] + ([] if self.reg_policy is None else ["loss_diffusion_reg"])

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        cond = read_key(self, tensordict, "cond").detach()
        chunk = read_key(self, tensordict, "action_chunk")
        out = {}
        with self.actor_params.to_module(self.actor, preserve_module_state=False):
            # L_DP(a_data): the policy's own loss (Eq. (4) for the DP) on the replay's chunks
            out["loss_diffusion"] = self.chunk_policy.bc_loss(cond, chunk)
            if self.reg_policy is not None:
                reg_chunk = tensordict.get(self.tensor_keys.reg_chunk, None)
                if reg_chunk is None:
                    with torch.no_grad():
                        reg_cond = read_key(self, tensordict, "reg_cond")
                        reg_chunk = self.reg_policy.sample_chunks(reg_cond, 1)[:, 0]
                # Eq. (5): + lambda(t) L_DP(a_reg), a_reg sampled from the frozen BC policy
                out["loss_diffusion_reg"] = self.reg_coef * self.chunk_policy.bc_loss(
                    cond, reg_chunk
                )
        return TensorDict(out, batch_size=[])
