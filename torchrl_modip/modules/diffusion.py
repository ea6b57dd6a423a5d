"""DDPM diffusion policy over flattened action chunks (IDQL-style, Appendix C)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrl_modip.nn import LNResNet, Mish, SinusoidalPosEmb

__all__ = ["squaredcos_cap_v2_betas", "DiffusionChunkPolicy"]


def squaredcos_cap_v2_betas(steps: int, max_beta: float = 0.999) -> Tensor:
    """Squared-cosine betas over ``steps`` steps, as diffusers' ``squaredcos_cap_v2`` schedule.

    ``beta_i = min(1 - ᾱ((i+1)/K) / ᾱ(i/K), max_beta)`` with ``ᾱ(t) = cos((t+0.008)/1.008·π/2)²``
    (Nichol & Dhariwal), computed in float64.
    """

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor(
        [
            min(1 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), max_beta)
            for i in range(steps)
        ],
        dtype=torch.float64,
    )


class DiffusionChunkPolicy(nn.Module):
    """ε-prediction DDPM ``π(a_t … a_{t+H_π-1} | cond)`` — MODIP's diffusion policy.

    The denoiser is IDQL's LN-ResNet on ``concat(noisy flat chunk, cond, step embedding)``; the
    step embedding is sinusoidal followed by an MLP (``emb → 2·emb → emb``, Mish) as in IDQL.
    The schedule is the squared-cosine one over exactly ``K = denoising_steps`` steps.

    The condition is standardised per dimension first (``cond_norm``: a ``BatchNorm1d`` without
    affine parameters; batch statistics in training, their running averages when sampling and
    in eval mode), as Diffusion Policy normalises its observations. MODIP's SimNorm latent
    varies by only ~0.07 per dimension across states, and next to the order-1 noisy chunk the
    denoiser all but ignored it: cloned on scripted Lift demos (3,000 updates, frozen latent),
    held-out gripper-sign agreement 0.62 raw vs 0.88 standardised, BC success 0/10 vs 4/10.

    Sampling (:meth:`sample_chunks`) runs the DDPM reverse chain with the "fixed small"
    posterior variance β̃_k (clamped at 1e-20) and, like diffusers' ``clip_sample=True``, clips
    the predicted x̂₀ to [-1, 1] at every step, so the final sample (x̂₀ of step 0) lies in
    [-1, 1]. All ``num_samples`` chunks per condition are drawn in one batch: K network calls in
    total. Sampling never needs gradients and always runs the denoiser in eval mode (dropout
    off): the module's train/eval flag is switched for the chain and restored afterwards, so
    sampling during training (planner proposals, regulariser targets) is safe.

    :meth:`deterministic_chunks` (the actor's DETERMINISTIC/MODE/MEAN readout, used by every
    evaluation) is one sample drawn with torch's global RNG, as Diffusion Policy evaluates: a DP
    has no mode, and any fixed noise is a different deterministic policy. On hopper-medium the
    same DP scored 278.5 with one fixed noise draw where fresh samples scored 1,159.7, and the
    noise-free chain from zero scored below sampling too (the 3k-update BC: 771.0 against
    1,209.4; docs/design.md "How the DP alone is read out"). The evaluation seeds torch per
    episode, so its results repeat. ``deterministic_draws = n > 1`` reads out the mean of ``n``
    draws instead, a Monte-Carlo ``E[chunk | cond]``: the analogue of a Gaussian policy's
    ``tanh(μ)`` (``python -m torchrl_modip.evaluate ... draws=n``); the mean of a multimodal DP
    can fall between its modes, so 1 stays the default.
    """

    deterministic_draws: int = 1

    def __init__(
        self,
        cond_dim: int,
        action_dim: int,
        *,
        chunk: int = 4,
        denoising_steps: int = 5,
        hidden: int = 256,
        blocks: int = 3,
        dropout: float = 0.1,
        emb_dim: int = 256,
    ):
        super().__init__()
        self.cond_dim, self.action_dim, self.chunk = cond_dim, action_dim, chunk
        self.denoising_steps = denoising_steps
        flat = chunk * action_dim
        # the latent's spread across states is a few hundredths: standardise it (docstring)
        self.cond_norm = nn.BatchNorm1d(cond_dim, affine=False)
        self.step_emb = nn.Sequential(
            SinusoidalPosEmb(emb_dim),
            nn.Linear(emb_dim, 2 * emb_dim),
            Mish(),
            nn.Linear(2 * emb_dim, emb_dim),
        )
        self.denoiser = LNResNet(
            flat + cond_dim + emb_dim, flat, hidden=hidden, blocks=blocks, dropout=dropout
        )
        betas = squaredcos_cap_v2_betas(denoising_steps)
        abar = torch.cumprod(1 - betas, 0)
        abar_prev = torch.cat([abar.new_ones(1), abar[:-1]])
        coefs = {
            "sqrt_abar": abar.sqrt(),
            "sqrt_one_minus_abar": (1 - abar).sqrt(),
            # DDPM posterior q(x_{k-1} | x_k, x̂_0): mean = c0·x̂_0 + ck·x_k, std = sqrt(β̃_k)
            "post_c0": abar_prev.sqrt() * betas / (1 - abar),
            "post_ck": (1 - betas).sqrt() * (1 - abar_prev) / (1 - abar),
            "post_std": ((1 - abar_prev) / (1 - abar) * betas).clamp(min=1e-20).sqrt(),
        }
        self.register_buffer("betas", betas.float())
        for name, value in coefs.items():
            self.register_buffer(name, value.float())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        # A checkpoint from before cond_norm holds a DP trained on the raw condition: keep it so.
        if prefix + "cond_norm.running_mean" not in state_dict:
            self.cond_norm = nn.Identity()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def epsilon(self, noisy: Tensor, step: Tensor, cond: Tensor) -> Tensor:
        """ε_φ(a^k, k, cond): ``noisy [N, H·A]``, ``step [N] or [1]``, ``cond [N, D]``."""
        emb = self.step_emb(step).expand(noisy.shape[0], -1)
        return self.denoiser(torch.cat([noisy, self.cond_norm(cond), emb], dim=-1))

    def bc_loss(self, cond: Tensor, chunk: Tensor, *, reduction: str = "mean") -> Tensor:
        """Denoising loss on target chunks ``[..., H_π, A]`` given ``cond [..., D]``.

        Squared error summed over the flattened chunk (the ‖·‖² of the equation), averaged over
        the batch (``reduction="none"`` returns the per-sample values).
        """
        x0 = chunk.reshape(-1, self.chunk * self.action_dim)
        cond = cond.reshape(-1, cond.shape[-1])
        k = torch.randint(self.denoising_steps, (x0.shape[0],), device=x0.device)
        eps = torch.randn_like(x0)
        noisy = self.sqrt_abar[k, None] * x0 + self.sqrt_one_minus_abar[k, None] * eps
        # Eq. (4): L_DP = E_{a,k,ε} ‖ε − ε_φ(a^k, k, cond)‖²
        per_sample = (eps - self.epsilon(noisy, k, cond)).pow(2).sum(-1)
        if reduction == "none":
            return per_sample.view(chunk.shape[:-2])
        return per_sample.mean()

    @torch.no_grad()
    def sample_chunks(
        self, cond: Tensor, num_samples: int, *, generator: torch.Generator | None = None
    ) -> Tensor:
        """``num_samples`` chunks per condition in [-1, 1]: ``[..., D] -> [..., n, H_π, A]``."""
        batch = cond.shape[:-1]
        rows = cond.reshape(-1, cond.shape[-1]).repeat_interleave(num_samples, 0)
        x = torch.randn(
            rows.shape[0], self.chunk * self.action_dim, generator=generator, device=cond.device
        )
        was_training = self.training
        self.eval()
        try:
            for k in reversed(range(self.denoising_steps)):
                eps = self.epsilon(x, torch.full((1,), k, device=cond.device), rows)
                x0 = (x - self.sqrt_one_minus_abar[k] * eps) / self.sqrt_abar[k]
                x = self.post_c0[k] * x0.clamp(-1.0, 1.0) + self.post_ck[k] * x
                if k > 0:
                    x = x + self.post_std[k] * torch.randn(
                        x.shape, generator=generator, device=x.device
                    )
        finally:
            self.train(was_training)
        return x.view(*batch, num_samples, self.chunk, self.action_dim)

    @torch.no_grad()
    def sample_chunks_from_noise(
        self, cond: Tensor, noise: Tensor, steps: int | None = None
    ) -> Tensor:
        """The DDIM (eta=0) chunk for each initial noise: ``cond [..., D]``, ``noise [..., H_π·A]``
        -> ``[..., H_π, A]``, a deterministic function of ``(cond, noise)`` on the same ε-network
        and schedule as :meth:`sample_chunks` (DSRL steers the DP through this map).

        ``steps`` (default K) of the K trained steps, evenly spaced from K-1 down to 0; each
        step is ``x <- sqrt(ᾱ_prev)·x̂₀ + sqrt(1-ᾱ_prev)·ε`` with x̂₀ clipped to [-1, 1] as in
        :meth:`sample_chunks` (diffusers' DDIM with ``clip_sample=True``), so the last x̂₀ is
        the chunk. Runs the denoiser in eval mode, like :meth:`sample_chunks`.
        """
        steps = self.denoising_steps if steps is None else steps
        if not 1 <= steps <= self.denoising_steps:
            raise ValueError(f"steps must be in [1, {self.denoising_steps}], got {steps}")
        batch = cond.shape[:-1]
        rows = cond.reshape(-1, cond.shape[-1])
        x = noise.reshape(rows.shape[0], self.chunk * self.action_dim).to(rows.dtype)
        ks = torch.linspace(self.denoising_steps - 1, 0, steps).round().long().tolist()
        abar = self.sqrt_abar.pow(2)
        was_training = self.training
        self.eval()
        try:
            for i, k in enumerate(ks):
                eps = self.epsilon(x, torch.full((1,), k, device=cond.device), rows)
                x0 = ((x - self.sqrt_one_minus_abar[k] * eps) / self.sqrt_abar[k]).clamp(-1, 1)
                abar_prev = abar[ks[i + 1]] if i + 1 < len(ks) else abar.new_ones(())
                x = abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps
        finally:
            self.train(was_training)
        return x.view(*batch, self.chunk, self.action_dim)

    def deterministic_chunks(self, cond: Tensor) -> Tensor:
        """One chunk per condition ``[..., H_π, A]``: a sample from the global RNG, or the mean
        of ``deterministic_draws`` samples (docstring)."""
        return self.sample_chunks(cond, self.deterministic_draws).mean(-3)
