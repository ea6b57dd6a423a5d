"""TOLD-style latent world model: encoder h_η, latent dynamics f_θ, reward model R_ξ (Sec. 4.3),
and for tasks that end on a failure an optional termination head (TD-MPC2's)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from torchrl_modip.keys import require_key
from torchrl_modip.nn import SimNorm, mlp, zero_init_

__all__ = ["LatentWorldModel"]


class LatentWorldModel(TensorDictModuleBase):
    """Encoder, dynamics and reward model of MODIP, in TD-MPC2's layout.

    Sizes follow Appendix D: the encoder is obs → 256 → latent (LayerNorm + ELU, SimNorm
    output); dynamics and reward are ``[z, a]`` → 512 → 512 → (latent | 1) with LayerNorm + Mish,
    the dynamics ending in SimNorm. The table's "number of channels 32" concerns pixel encoders
    and is not used (state observations only). The reward head's last layer is zero-initialised
    as in TD-MPC2 (dense: predicts 0; sparse: half of ``reward_max`` at start).

    Sparse rewards (``sparse_reward=True``) lie in ``[0, reward_max]``: a success flag
    (``reward_max = 1``, robosuite) or a count of solved subtasks (kitchen: the number of
    target subtasks). The head's output is a logit of ``r / reward_max``, and :meth:`reward`
    returns ``reward_max * sigmoid(logit)``, on the env's scale, so the planner adds predicted
    rewards to a terminal V trained on the same rewards.

    ``termination=True`` adds TD-MPC2's termination head ``z' -> logit P(terminated)``
    (``latent -> 512 -> 512 -> 1``), for tasks whose episodes end on a failure (Hopper and
    Walker2d fall): the planner stops adding rewards and the terminal value of an imagined
    rollout once it predicts a termination (:meth:`terminates`). Its last layer is
    zero-initialised (TD-MPC2's is not), so an untrained head predicts none rather than a
    termination at a random half of the latents. The paper's model has none.

    As a TensorDict module, ``forward`` reads ``"observation"`` and writes ``"latent"`` (so it
    composes in a ``TensorDictSequential``, e.g. in front of a latent-conditioned actor).
    Planning and the losses call the plain-tensor methods, which avoid TensorDict overhead:
    :meth:`encode`, :meth:`next`, :meth:`reward`, :meth:`reward_logits` and
    :meth:`next_and_reward` (one ``[z, a]`` concatenation for both heads — the cheapest call
    per imagined step). The EMA target encoder lives in the loss (``convert_to_functional``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_modip.modules import LatentWorldModel
        >>> world_model = LatentWorldModel(obs_dim=11, action_dim=3, mlp_dim=64)
        >>> td = world_model(TensorDict(observation=torch.randn(8, 11), batch_size=[8]))
        >>> td["latent"].shape
        torch.Size([8, 50])
        >>> z_next, reward = world_model.next_and_reward(td["latent"], torch.zeros(8, 3))
        >>> z_next.shape, reward.shape
        (torch.Size([8, 50]), torch.Size([8, 1]))
        >>> bool((reward == 0).all())  # zero-initialised reward head
        True
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        latent_dim: int = 50,
        sparse_reward: bool = False,
        enc_dim: int = 256,
        mlp_dim: int = 512,
        simnorm_dim: int = 5,
        reward_max: float = 1.0,
        termination: bool = False,
    ):
        super().__init__()
        if latent_dim % simnorm_dim:
            raise ValueError(f"latent_dim={latent_dim} is not a multiple of {simnorm_dim=}")
        self.obs_dim, self.action_dim, self.latent_dim = obs_dim, action_dim, latent_dim
        if reward_max <= 0:
            raise ValueError(f"reward_max must be positive, got {reward_max}")
        self.sparse_reward, self.reward_max = sparse_reward, float(reward_max)
        self.in_keys, self.out_keys = ["observation"], ["latent"]
        za = latent_dim + action_dim
        self.encoder = mlp(obs_dim, [enc_dim], latent_dim, act=nn.ELU, out_act=SimNorm(simnorm_dim))
        self.dynamics = mlp(za, [mlp_dim, mlp_dim], latent_dim, out_act=SimNorm(simnorm_dim))
        self.reward_head = mlp(za, [mlp_dim, mlp_dim], 1)
        zero_init_(self.reward_head[-1])
        self.termination_head = None
        if termination:
            self.termination_head = mlp(latent_dim, [mlp_dim, mlp_dim], 1)
            zero_init_(self.termination_head[-1])  # logit 0: no termination predicted untrained

    def encode(self, obs: Tensor) -> Tensor:
        """z = h_η(s): ``[..., obs_dim] -> [..., latent_dim]``."""
        return self.encoder(obs)

    def next(self, z: Tensor, a: Tensor) -> Tensor:
        """z' = f_θ(z, a): ``[..., latent_dim]``."""
        return self.dynamics(torch.cat([z, a], dim=-1))

    def reward_logits(self, z: Tensor, a: Tensor) -> Tensor:
        """Raw reward-head output ``[..., 1]`` (sparse tasks: the logit of ``r / reward_max``)."""
        return self.reward_head(torch.cat([z, a], dim=-1))

    def to_reward(self, out: Tensor) -> Tensor:
        """Reward-head output -> reward on the env's scale (the planner's fused path uses it)."""
        return self.reward_max * out.sigmoid() if self.sparse_reward else out

    def reward(self, z: Tensor, a: Tensor) -> Tensor:
        """Predicted reward ``[..., 1]``: regression (dense) or ``reward_max * P`` (sparse)."""
        return self.to_reward(self.reward_logits(z, a))

    def next_and_reward(self, z: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """``(next(z, a), reward(z, a))`` sharing one ``[z, a]`` concatenation (for planners)."""
        za = torch.cat([z, a], dim=-1)
        return self.dynamics(za), self.to_reward(self.reward_head(za))

    def termination_logits(self, z: Tensor) -> Tensor:
        """Logit ``[..., 1]`` that the step which reached latent ``z`` ended the episode."""
        return self.termination_head(z)

    def terminates(self, z: Tensor) -> Tensor:
        """``[...]`` bool: a termination is predicted at ``z`` (P > 0.5, TD-MPC2's rule)."""
        return self.termination_logits(z).squeeze(-1) > 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = require_key(
            tensordict,
            self.in_keys[0],
            "LatentWorldModel reads the observation",
            "Set world_model.in_keys = [<key>].",
        )
        tensordict.set(self.out_keys[0], self.encode(obs))
        return tensordict
