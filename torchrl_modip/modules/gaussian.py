"""Tanh-Gaussian MLP chunk policy: the unimodal actor of the paper's "MLP policy" ablation."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_modip.nn import mlp

__all__ = ["GaussianChunkPolicy"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


def _log_det_tanh(u: Tensor) -> Tensor:
    """``log(1 - tanh(u)²)`` elementwise, stably."""
    return 2 * (math.log(2) - u - F.softplus(-2 * u))


class GaussianChunkPolicy(nn.Module):
    """``π(chunk | cond) = tanh(N(μ(cond), σ(cond)²))`` over the flattened chunk.

    Same chunk-policy protocol as :class:`~torchrl_modip.modules.DiffusionChunkPolicy`
    (``sample_chunks``, ``deterministic_chunks``, ``bc_loss``), so the ablation changes only the
    policy class. The MLP is TD-MPC2's policy network (cond → 512 → 512 → 2·H_π·A, LayerNorm +
    Mish); ``log σ`` is squashed into ``[log_std_min, log_std_max]`` as in TD-MPC2, with a
    minimum of -5 (rather than -10) so the distillation NLL stays well conditioned.
    ``deterministic_chunks`` is ``tanh(μ)``; ``rsample_chunks`` draws with gradient (the
    reparameterisation TD-MPC2's policy objective differentiates).

    ``bc_loss`` is the β-NLL of Seitzer et al. (2022), each dimension's Gaussian term weighted
    by ``stop_grad(σ^{2β})``. With β = 0 (the plain NLL) a target that the mean misses is
    "explained" by raising σ there instead of moving μ: on the scripted Lift demos, whose
    gripper actions are exactly ±1, the cloned gripper never closed (σ at its maximum on the
    closing states, 0/10 successes; docs/design.md "The MLP prior's loss: β-NLL"). β = 0.5 is the
    paper's recommendation; β = 1 gives the mean the squared-error gradient.
    """

    def __init__(
        self,
        cond_dim: int,
        action_dim: int,
        *,
        chunk: int = 4,
        mlp_dim: int = 512,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        nll_beta: float = 0.5,
    ):
        super().__init__()
        self.cond_dim, self.action_dim, self.chunk = cond_dim, action_dim, chunk
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.nll_beta = nll_beta
        self.net = mlp(cond_dim, [mlp_dim, mlp_dim], 2 * chunk * action_dim)

    def _mean_log_std(self, cond: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = self.net(cond).chunk(2, dim=-1)
        span = self.log_std_max - self.log_std_min
        return mean, self.log_std_min + 0.5 * span * (torch.tanh(raw) + 1)

    def bc_loss(self, cond: Tensor, chunk: Tensor, *, reduction: str = "mean") -> Tensor:
        """Negative log-likelihood of target chunks ``[..., H_π, A]`` under the tanh-Gaussian.

        Targets are clipped to ±(1 − 1e-6) before ``atanh``; the tanh Jacobian term is included
        (it does not depend on the parameters, but makes the value a true NLL at β = 0).
        """
        mean, log_std = self._mean_log_std(cond)
        a = chunk.flatten(-2).clamp(-1 + 1e-6, 1 - 1e-6)
        u = torch.atanh(a)
        gauss = -0.5 * ((u - mean) * torch.exp(-log_std)).pow(2) - log_std - _HALF_LOG_2PI
        if self.nll_beta:
            gauss = gauss * torch.exp(2 * self.nll_beta * log_std.detach())
        nll = -(gauss - _log_det_tanh(u)).sum(-1)
        return nll if reduction == "none" else nll.mean()

    def rsample_chunks(
        self, cond: Tensor, *, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One reparameterised chunk per condition, differentiable in the parameters:
        ``(chunk [..., H_π, A], log π(chunk) [..., 1], log N(u; μ, σ) [..., 1])``, the
        second with the tanh Jacobian, the third of the pre-tanh sample ``u`` alone."""
        mean, log_std = self._mean_log_std(cond)
        noise = torch.randn(mean.shape, generator=generator, device=cond.device, dtype=mean.dtype)
        u = mean + log_std.exp() * noise
        gauss_log_prob = (-0.5 * noise.pow(2) - log_std - _HALF_LOG_2PI).sum(-1, keepdim=True)
        log_prob = gauss_log_prob - _log_det_tanh(u).sum(-1, keepdim=True)
        chunk = torch.tanh(u).view(*cond.shape[:-1], self.chunk, self.action_dim)
        return chunk, log_prob, gauss_log_prob

    @torch.no_grad()
    def sample_chunks(
        self, cond: Tensor, num_samples: int, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """``num_samples`` chunks per condition in [-1, 1]: ``[..., D] -> [..., n, H_π, A]``."""
        mean, log_std = (t.unsqueeze(-2) for t in self._mean_log_std(cond))
        shape = (*cond.shape[:-1], num_samples, mean.shape[-1])
        noise = torch.randn(shape, generator=generator, device=cond.device)
        chunks = torch.tanh(mean + log_std.exp() * noise)
        return chunks.view(*shape[:-1], self.chunk, self.action_dim)

    @torch.no_grad()
    def deterministic_chunks(self, cond: Tensor) -> Tensor:
        """``tanh(μ(cond))`` as ``[..., H_π, A]``."""
        mean = self._mean_log_std(cond)[0]
        return torch.tanh(mean).view(*cond.shape[:-1], self.chunk, self.action_dim)
