"""Network building blocks shared by every MODIP component (TD-MPC2 ``common/layers.py`` style).

One definition each: :class:`SimNorm`, :class:`NormedLinear`, :class:`Float32Linear` (heads'
output layers), :func:`mlp`, :class:`LNResNet` (the IDQL denoiser trunk),
:class:`SinusoidalPosEmb` (diffusion-step embedding) and :class:`Mish` (the activation of the
world model and the DP, with a faster CPU kernel).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "Mish",
    "mish",
    "SimNorm",
    "NormedLinear",
    "Float32Linear",
    "mlp",
    "zero_init_",
    "LNResNet",
    "SinusoidalPosEmb",
]


def _tanh_softplus(x: Tensor) -> Tensor:
    """tanh(softplus(x)) = n / (n + 2) with n = e^x (e^x + 2): no cancellation for x << 0; x is
    capped at 20, where the value is 1 in float32, so n stays finite."""
    e = torch.exp(x.clamp(max=20.0))
    n = e * (e + 2)
    return n / (n + 2)


class _MishFunction(torch.autograd.Function):
    """Mish with a hand-written backward: d/dx = t + x (1 - t^2) sigmoid(x), t = tanh(sp(x))."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        t = _tanh_softplus(x)
        ctx.save_for_backward(x, t)
        return x * t

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        x, t = ctx.saved_tensors
        return grad * (t + x * (1 - t * t) * torch.sigmoid(x))


def mish(x: Tensor) -> Tensor:
    """Mish(x) = x tanh(softplus(x)), computed from one exp (and a sigmoid in the backward).

    Why not ``F.mish``: on this project's AVX2 CPU machine ATen's Mish kernels (tanh, log1p) are
    the slowest ops of an update; this form is 2.2x faster forward + backward and 3x forward
    alone (``benchmarks/update.py``), and ``torch.compile`` fuses it into one pass. Same values
    up to float rounding (tested against ``F.mish``).
    """
    if x.dtype in (torch.float16, torch.bfloat16):  # computed in float32, as ATen does
        return mish(x.float()).to(x.dtype)
    if torch.is_grad_enabled() and x.requires_grad:
        return _MishFunction.apply(x)
    return x * _tanh_softplus(x)


class Mish(nn.Module):
    """``nn.Mish`` computed by :func:`mish` (no parameters; checkpoints are interchangeable)."""

    def forward(self, x: Tensor) -> Tensor:
        return mish(x)


class SimNorm(nn.Module):
    """Simplicial normalisation (TD-MPC2): a softmax over consecutive groups of ``simnorm_dim``.

    A latent of 50 with ``simnorm_dim=5`` is 10 simplices; each group sums to one, which bounds
    the latent and keeps the consistency loss well scaled.
    """

    def __init__(self, simnorm_dim: int = 5):
        super().__init__()
        self.dim = simnorm_dim

    def forward(self, x: Tensor) -> Tensor:
        return F.softmax(x.unflatten(-1, (-1, self.dim)), dim=-1).flatten(-2)

    def extra_repr(self) -> str:
        return f"simnorm_dim={self.dim}"


class NormedLinear(nn.Linear):
    """Linear → (dropout) → LayerNorm → activation, in TD-MPC2's order.

    ``layer_norm=False`` gives a plain Linear → activation layer (the critic's MLPs have no
    LayerNorm, Appendix D); ``act=None`` leaves the output un-activated.
    """

    def __init__(
        self,
        in_f: int,
        out_f: int,
        act: nn.Module | None = None,
        dropout: float = 0.0,
        layer_norm: bool = True,
    ):
        super().__init__(in_f, out_f)
        self.dropout = nn.Dropout(dropout) if dropout else nn.Identity()
        self.ln = nn.LayerNorm(out_f) if layer_norm else nn.Identity()
        self.act = act if act is not None else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.ln(self.dropout(super().forward(x))))


class Float32Linear(nn.Linear):
    """A Linear evaluated in float32, also under bfloat16 autocast: the output layer of heads.

    Why: rewards, Q and V come out of these layers, and bfloat16 keeps 8 significant bits: a
    value of 256-512 is rounded to a multiple of 2, coarser than what separates one state's
    candidate plans or one TD target from the next. Hidden layers stay in the autocast dtype;
    this layer is one small matmul.
    """

    def forward(self, x: Tensor) -> Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return F.linear(x.float(), self.weight.float(), self.bias.float())


def mlp(
    in_dim: int,
    hidden_dims: list[int],
    out_dim: int,
    *,
    act: type[nn.Module] = Mish,
    layer_norm: bool = True,
    dropout: float = 0.0,
    out_act: nn.Module | None = None,
) -> nn.Sequential:
    """MLP of :class:`NormedLinear` hidden layers (activation class ``act``) and an output layer.

    Without ``out_act`` the output layer is a :class:`Float32Linear`; with it (e.g. ``SimNorm``) the
    output layer is a ``NormedLinear`` ending in ``out_act``, as TD-MPC2's encoder and dynamics.
    """
    dims = [in_dim, *hidden_dims]
    layers: list[nn.Module] = [
        NormedLinear(i, o, act=act(), dropout=dropout, layer_norm=layer_norm)
        for i, o in zip(dims[:-1], dims[1:])
    ]
    if out_act is None:
        layers.append(Float32Linear(dims[-1], out_dim))
    else:
        layers.append(NormedLinear(dims[-1], out_dim, act=out_act, layer_norm=layer_norm))
    return nn.Sequential(*layers)


def zero_init_(layer: nn.Linear) -> nn.Linear:
    """Zero a layer's weight and bias in place (TD-MPC2's initialisation of value-like heads)."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class _ResBlock(nn.Module):
    """IDQL residual block: x + Linear(4h→h)(act(Linear(h→4h)(LayerNorm(Dropout(x)))))."""

    def __init__(self, hidden: int, dropout: float, act: type[nn.Module]):
        super().__init__()
        self.net = nn.Sequential(
            nn.Dropout(dropout) if dropout else nn.Identity(),
            nn.LayerNorm(hidden),
            nn.Linear(hidden, 4 * hidden),
            act(),
            nn.Linear(4 * hidden, hidden),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.net(x)


class LNResNet(nn.Module):
    """IDQL's LN-ResNet: input projection, ``blocks`` residual blocks, activation, output layer."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        hidden: int = 256,
        blocks: int = 3,
        dropout: float = 0.1,
        act: type[nn.Module] = Mish,
    ):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden),
            *(_ResBlock(hidden, dropout, act) for _ in range(blocks)),
            act(),
            nn.Linear(hidden, out_dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of a (diffusion-step) scalar: ``[...] -> [..., dim]``."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"SinusoidalPosEmb needs an even dim >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.to(self.freqs.dtype).unsqueeze(-1) * self.freqs
        return torch.cat([arg.sin(), arg.cos()], dim=-1)
