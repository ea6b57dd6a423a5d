"""TD-MPC2's policy objective (``tdmpc2/tdmpc2.py``, ``update_pi``), the online policy step of
the ``tdmpc2`` ablation: the Gaussian prior maximises the critic's Q of its own reparameterised
action at the replay's latents, plus an entropy bonus, Q divided by a running percentile range.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from torchrl_modip.modules import get_chunk_policy
from torchrl_modip.objectives.keys import read_key

_PERCENTILES = (0.05, 0.95)  # TD-MPC2's RunningScale: the 5th and 95th percentiles


class RunningScale(nn.Module):
    """TD-MPC2's ``RunningScale``: ``S <- S + tau (max(P95(x) - P5(x), 1) - S)``, ``S = 1`` at
    first, the percentiles over all entries of ``x`` (linearly interpolated, as TD-MPC2's
    ``_percentile``); ``scale(x)`` is ``x / S``.

    ``value`` is a buffer, so it is saved with the module. A non-finite update leaves ``S`` as
    it was (TD-MPC2 has no such guard; here a skipped non-finite step must not poison ``S``).
    """

    def __init__(self, tau: float = 0.01, *, device: torch.device | None = None):
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(1, device=device))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """One EMA step of ``S`` towards the clamped 5–95 percentile range of ``x``."""
        q = torch.tensor(_PERCENTILES, device=x.device)
        low, high = torch.quantile(x.detach().float().flatten(), q)
        new = (high - low).clamp(min=1.0).reshape(1)
        self.value.lerp_(torch.where(torch.isfinite(new), new, self.value), self.tau)

    def forward(self, x: Tensor) -> Tensor:
        return x / self.value


class TDMPC2PolicyLoss(LossModule):
    r"""``L_pi = -mean_t rho^t mean_B [alpha H_s(pi(.|z_t)) + Q(z_t, a_t) / S]``, TD-MPC2's.

    TD-MPC2's ``update_pi``: ``a_t ~ pi(.|z_t)`` is a reparameterised draw from the policy at
    each latent ``z_t`` of the input, Q is read with the critic's parameters detached (only the
    policy trains), ``S`` (:class:`RunningScale`) is updated on the first latents' Q before
    scaling, ``H_s`` is TD-MPC2's ``scaled_entropy``, ``alpha`` its ``entropy_coef`` and
    ``rho^t`` its per-step weights (mean over the batch, weighted, then mean over ``t``).

    Where this departs from TD-MPC2's code:

    * Action chunks. The policy emits a chunk of ``H_pi`` actions; chunk step ``k`` is valued by
      ``Q(z^k, a^k)`` at the latent ``z^k`` the world model reaches from ``z`` by the chunk's
      earlier actions (``z^0 = z``, computed without gradient, so each action is credited by its
      own Q only), and Q is the mean over the chunk's steps. With ``H_pi = 1`` (the ablation's
      setting) this is TD-MPC2's objective; ``H_pi > 1`` needs ``world_model``.
    * One Q net (the critic's ``q``), not the mean of two Q heads drawn from an ensemble of five,
      and a scalar regression head, not a two-hot distribution over symlog bins.
    * MODIP's trainer passes ``rho = loss.rollout_coef`` (App. D's 0.99) and
      ``scale_tau = loss.tau``: TD-MPC2 ties both to its model loss's settings (its ``rho``,
      0.5, and ``tau``), and so does the trainer, to the world model's.
    * The latents are the encoded states ``h(s_t)`` of the replay slice (what this critic's Q was
      trained on, ``Q(h(s), a)``), not the latents unrolled by the dynamics from ``h(s_0)``.
    * ``H_s``: TD-MPC2's ``scaled_entropy`` is ``-log_prob * entropy_scale`` with
      ``entropy_scale = |A| log N(u; mu, sigma) / (log_prob + 1e-8)``, which evaluates to
      ``-|A| log N(u; mu, sigma)`` of the pre-tanh sample ``u`` (the ratio cancels the squashed
      log-prob, and with it the tanh Jacobian); that expression is used here, with ``|A|`` the
      policy's dimension ``H_pi * A``. No task embedding or action mask (single task).
    * The Gaussian's ``log sigma`` floor is -5, not -10 (:class:`GaussianChunkPolicy`).
    * ``S`` keeps its value on a non-finite batch (:class:`RunningScale`).

    Args:
        actor: the Gaussian chunk policy, or the ProbabilisticActor holding one (anything
            :func:`~torchrl_modip.modules.get_chunk_policy` accepts whose policy offers
            ``rsample_chunks``), conditioned on the latent alone. It is the only module trained.
        critic: offers ``q(z, a) -> [..., 1]``; queried with its parameters detached and kept out
            of this loss's module tree (its parameters are not in ``loss.parameters()``).

    Keyword Args:
        world_model: offers ``next(z, a)``; needed for chunks longer than one action, queried
            without gradient and kept out of the module tree too.
        entropy_coef: ``alpha`` (TD-MPC2's ``entropy_coef``, 1e-4).
        rho: the per-step weight base (TD-MPC2's ``rho``, 0.5, which weights its model loss too).
        scale_tau: the EMA rate of ``S`` (TD-MPC2 uses its target networks' ``tau``, 0.01).

    Keys (``loss.set_keys(...)``): ``latent`` (default ``"latent"``): ``z_t``, ``[B, L]`` for a
    ``[B]`` input or ``[B, T, L]`` for a ``[B, T]`` one (``T`` consecutive states, weighted by
    ``rho^t``). Detached: this loss never trains the encoder. The input is not modified.

    Output: ``loss_policy``, and the diagnostics ``policy_q`` (mean unscaled Q of the policy's
    draws), ``policy_entropy`` (mean ``-log pi(a)``, tanh Jacobian included),
    ``policy_scaled_entropy`` (mean ``H_s``) and ``policy_scale`` (``S`` after the update).
    State: the loss's ``state_dict`` holds ``S`` (``scale.value``) beside the actor's weights.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_modip.modules import Critic, make_gaussian_actor
        >>> from torchrl_modip.objectives import TDMPC2PolicyLoss
        >>> actor = make_gaussian_actor(50, 3, chunk=1, mlp_dim=64, in_key="latent")
        >>> loss = TDMPC2PolicyLoss(actor, Critic(50, 3, mlp_dim=64))
        >>> batch = TensorDict(latent=torch.randn(8, 4, 50), batch_size=[8, 4])
        >>> out = loss(batch)
        >>> sorted(out.keys())
        ['loss_policy', 'policy_entropy', 'policy_q', 'policy_scale', 'policy_scaled_entropy']
        >>> out["loss_policy"].backward()  # reaches the actor only
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys.

        Attributes:
            latent: the latents ``z_t`` the policy is sampled at. Defaults to ``"latent"``.
        """

        latent: NestedKey = "latent"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    actor: nn.Module
    actor_params: TensorDictParams
    target_actor_params: TensorDictParams

    out_keys = [
        "loss_policy",
        "policy_q",
        "policy_entropy",
        "policy_scaled_entropy",
        "policy_scale",
    ]

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        *,
        world_model: nn.Module | None = None,
        entropy_coef: float = 1e-4,
        rho: float = 0.5,
        scale_tau: float = 0.01,
    ) -> None:
        super().__init__()
        policy = get_chunk_policy(actor)
        if not hasattr(policy, "rsample_chunks"):
            raise TypeError(
                f"TDMPC2PolicyLoss differentiates reparameterised draws: {type(policy).__name__} "
                "has no rsample_chunks (use the Gaussian chunk policy, policy.kind=gaussian)"
            )
        if policy.chunk > 1 and world_model is None:
            raise ValueError(
                f"TDMPC2PolicyLoss: chunks of {policy.chunk} actions are valued along the world "
                "model's latents; pass world_model (or use chunks of one action)"
            )
        self.convert_to_functional(actor, "actor")
        # Queried, not trained: kept out of the module tree (see the class docstring).
        self.__dict__["chunk_policy"] = policy
        self.__dict__["critic"] = critic
        self.__dict__["critic_weights"] = TensorDict.from_module(critic)
        self.__dict__["world_model"] = world_model
        self.entropy_coef, self.rho = entropy_coef, rho
        self.scale = RunningScale(scale_tau, device=next(policy.parameters()).device)
        self._set_in_keys()

    def _set_in_keys(self) -> None:  # also called by set_keys
        self.in_keys = [self.tensor_keys.latent]

    def _chunk_q(self, z: Tensor, chunk: Tensor) -> Tensor:
        """Mean over the chunk's steps of ``Q(z^k, a^k)``, gradient through the actions only."""
        qs = []
        with self.critic_weights.detach().to_module(self.critic):
            for k, action in enumerate(chunk.unbind(-2)):
                if k:
                    with torch.no_grad():
                        z = self.world_model.next(z, chunk[..., k - 1, :])
                qs.append(self.critic.q(z, action))
        return torch.stack(qs).mean(0)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        z = read_key(self, tensordict, "latent").detach()
        if tensordict.ndim == 1:
            z = z.unsqueeze(1)  # one step: [B, 1, L]
        with self.actor_params.to_module(self.actor, preserve_module_state=False):
            chunk, log_prob, gauss_log_prob = self.chunk_policy.rsample_chunks(z)
        q = self._chunk_q(z, chunk)  # [B, T, 1]
        self.scale.update(q[:, 0])
        scaled_entropy = -chunk[0, 0].numel() * gauss_log_prob
        objective = self.entropy_coef * scaled_entropy + self.scale(q)
        weights = self.rho ** torch.arange(z.shape[1], device=z.device, dtype=objective.dtype)
        return TensorDict(
            {
                "loss_policy": -(objective.mean((0, 2)) * weights).mean(),
                "policy_q": q.detach().mean(),
                "policy_entropy": -log_prob.detach().mean(),
                "policy_scaled_entropy": scaled_entropy.detach().mean(),
                "policy_scale": self.scale.value[0].clone(),
            },
            batch_size=[],
        )
