"""Policy-independent critic: Q_ω(z,a), two V_ψi(z), two A_ζi(z,a) (Sec. 4.4, Appendix B), and
optionally a behaviour value V_β(z)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from torchrl_modip.keys import require_key
from torchrl_modip.nn import mlp, zero_init_

__all__ = ["Critic"]


class Critic(TensorDictModuleBase):
    """The value heads MODIP trains with Eqs. (10)–(15) and plans with (Eq. (6) terminal V).

    Architecture (Appendix D table): MLPs of width 512 with two hidden layers and no LayerNorm,
    final layers zero-initialised (TD-MPC style, so every head starts at 0). Activations: the
    table lists "ELU, Tanh" without saying where; AFU's public code uses plain MLPs with no tanh
    in the V/Q/A heads (its tanh is the actor's squashing), and values are unbounded, so all
    hidden layers use ELU and no head is squashed. (Appendix C's text says "LayerNorm and Mish";
    we follow the table, which the task's specification also names.)

    The advantage heads return the raw network output; the AFU loss (Eq. (11)–(12)) drives them
    non-positive by itself.

    ``value(z)`` is the planner's terminal value: by default the **min** of the two V heads —
    the same pessimistic quantity the TD target (Eq. (9)) bootstraps from, which keeps the
    planner's terminal consistent with what the critic was trained on and guards against
    model exploitation of an over-estimating head. ``value_reduce="mean"`` is available.

    ``behaviour_value=True`` adds a sixth head, ``behaviour_value(z)`` = V_β: the value of the
    policy that made the data, trained by plain TD(0) regression (``MODIPLoss``), beside the
    AFU heads, whose V learns the best value the data's actions allow. A planner that ranks
    draws of a DP cloned from that data by rewards plus V_β makes one step of policy improvement
    over the DP (``terminal="behaviour_value"``; docs/design.md, "Which value ends a plan").

    TensorDict face: reads ``"latent"``, ``"action"``; writes ``"state_action_value"`` (Q) and
    ``"state_value"`` (``value(z)``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_modip.modules import Critic
        >>> critic = Critic(latent_dim=50, action_dim=3, mlp_dim=64)
        >>> z, a = torch.randn(8, 50), torch.zeros(8, 3)
        >>> critic.v(z).shape, critic.value(z).shape  # two V heads; value = their min
        (torch.Size([2, 8, 1]), torch.Size([8, 1]))
        >>> td = critic(TensorDict(latent=z, action=a, batch_size=[8]))
        >>> td["state_action_value"].shape, td["state_value"].shape
        (torch.Size([8, 1]), torch.Size([8, 1]))
        >>> Critic(50, 3, mlp_dim=64, behaviour_value=True).behaviour_value(z).shape
        torch.Size([8, 1])
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        *,
        mlp_dim: int = 512,
        value_reduce: str = "min",
        behaviour_value: bool = False,
    ):
        super().__init__()
        if value_reduce not in ("min", "mean"):
            raise ValueError(f"value_reduce must be 'min' or 'mean', got {value_reduce!r}")
        self.latent_dim, self.action_dim, self.value_reduce = latent_dim, action_dim, value_reduce
        self.in_keys = ["latent", "action"]
        self.out_keys = ["state_action_value", "state_value"]

        def head(in_dim: int) -> nn.Sequential:
            net = mlp(in_dim, [mlp_dim, mlp_dim], 1, act=nn.ELU, layer_norm=False)
            zero_init_(net[-1])
            return net

        za = latent_dim + action_dim
        self.q_net = head(za)
        self.v_nets = nn.ModuleList([head(latent_dim) for _ in range(2)])
        self.a_nets = nn.ModuleList([head(za) for _ in range(2)])
        self.vb_net = head(latent_dim) if behaviour_value else None

    @property
    def has_behaviour_value(self) -> bool:
        return self.vb_net is not None

    def q(self, z: Tensor, a: Tensor) -> Tensor:
        """Q_ω(z, a): ``[..., 1]``."""
        return self.q_net(torch.cat([z, a], dim=-1))

    def v(self, z: Tensor) -> Tensor:
        """Both value heads V_ψ1, V_ψ2 stacked: ``[2, ..., 1]``."""
        return torch.stack([net(z) for net in self.v_nets])

    def advantage(self, z: Tensor, a: Tensor) -> Tensor:
        """Both advantage heads A_ζ1, A_ζ2 stacked: ``[2, ..., 1]``."""
        za = torch.cat([z, a], dim=-1)
        return torch.stack([net(za) for net in self.a_nets])

    def behaviour_value(self, z: Tensor) -> Tensor:
        """V_β(z): ``[..., 1]`` (a critic built with ``behaviour_value=True``)."""
        if self.vb_net is None:
            raise ValueError(
                "Critic.behaviour_value: this critic has no V_β head; build it with "
                "behaviour_value=True (config: model.behaviour_value=true)"
            )
        return self.vb_net(z)

    def value(self, z: Tensor) -> Tensor:
        """Terminal state value ``[..., 1]``: min (default) or mean of the two V heads."""
        return self.reduce_heads(self.v(z))

    def reduce_heads(self, v: Tensor) -> Tensor:
        """:meth:`value` from both heads' values ``v`` ``[2, ...]`` (computed elsewhere)."""
        return v.min(0).values if self.value_reduce == "min" else v.mean(0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z, a = (
            require_key(tensordict, k, "Critic reads its input", "Set critic.in_keys.")
            for k in self.in_keys
        )
        tensordict.set(self.out_keys[0], self.q(z, a))
        tensordict.set(self.out_keys[1], self.value(z))
        return tensordict
