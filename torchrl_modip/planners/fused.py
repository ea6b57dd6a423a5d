"""Fused latent rollout for :class:`LatentWorldModel` and :class:`Critic`: the planner's hot loop.

Why: evaluated layer by layer, the TD-MPC2-style MLPs spend most of a plan in per-layer
elementwise passes (LayerNorm, ``F.mish`` — whose CPU kernel is several times slower than an
``exp``) and per-op overhead, not in their matmuls. This evaluator reads the modules' own
weights and evaluates the same functions with fewer, larger ops:

- the dynamics and reward heads share their input ``[z, a]``: their first layers run as one
  matmul (``[z, a] @ [W_dyn; W_rew]^T``);
- the two heads' hidden layers run as one batched matmul; the critic's two V heads likewise;
- Mish is :func:`torchrl_modip.nn.mish` (``x tanh(softplus x)`` from one ``exp``), which
  ``torch.compile`` fuses with the LayerNorm into one vectorised pass;
- optionally in bfloat16 (AMX matmuls), with the heads' :class:`~torchrl_modip.nn.Float32Linear`
  output layers (rewards, V) in float32 as in the modules, and returns accumulated in float32.

Weights are gathered (stacked, cast) again only when a parameter changes (its version counter or
storage), so training updates are always seen. Only our own module classes, built from
:class:`~torchrl_modip.nn.NormedLinear` / ``nn.Linear`` layers, are fused; anything else (a
user's model) is evaluated through the plain protocol by the planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from torchrl_modip.modules import Critic, LatentWorldModel
from torchrl_modip.nn import Float32Linear, Mish, NormedLinear, SimNorm, mish


@dataclass(frozen=True)
class _LayerKind:
    """What follows a Linear: optional LayerNorm (eps) and an activation name."""

    layer_norm_eps: float | None
    act: str | None  # "mish" | "elu" | "simnorm" | None
    simnorm_dim: int = 0


def _kind(layer: nn.Module) -> _LayerKind | None:
    if type(layer) in (nn.Linear, Float32Linear):  # which dtype it runs in: see gather
        return _LayerKind(None, None)
    if not isinstance(layer, NormedLinear):
        return None
    ln, act = layer.ln, layer.act
    eps = ln.eps if isinstance(ln, nn.LayerNorm) else None
    if isinstance(ln, nn.LayerNorm) and not ln.elementwise_affine:
        return None
    if type(act) in (Mish, nn.Mish):
        return _LayerKind(eps, "mish")
    if type(act) is nn.ELU and act.alpha == 1.0:
        return _LayerKind(eps, "elu")
    if isinstance(act, SimNorm):
        return _LayerKind(eps, "simnorm", act.dim)
    if type(act) is nn.Identity:
        return _LayerKind(eps, None)
    return None


def _affine(x: Tensor, w: Tensor, b: Tensor) -> Tensor:
    """Batched ``x @ w + b``; compiled, the bias add fuses into the next elementwise pass."""
    if torch.compiler.is_compiling():
        return torch.bmm(x, w) + b
    return torch.baddbmm(b, x, w)


def _layer_norm(x: Tensor, eps: float, gain: Tensor, shift: Tensor) -> Tensor:
    """LayerNorm; compiled, with both moments from one pass over the row (``var = E[x²] − E[x]²``
    in float32): one read of the input fewer than ``F.layer_norm``'s two-pass variance."""
    if not torch.compiler.is_compiling():  # eager: one ATen kernel beats the composite
        return F.layer_norm(x, x.shape[-1:], eps=eps) * gain + shift
    h = x.float()
    mean = h.mean(-1, keepdim=True)
    var = (h * h).mean(-1, keepdim=True) - mean * mean
    return (h - mean) * torch.rsqrt(var.clamp(min=0.0) + eps) * gain + shift


def _apply(x: Tensor, kind: _LayerKind, gain: Tensor | None, shift: Tensor | None) -> Tensor:
    """LayerNorm and activation after a Linear, returned in ``x``'s dtype (compiled, computed
    in float32)."""
    dtype = x.dtype
    if kind.layer_norm_eps is not None:
        x = _layer_norm(x, kind.layer_norm_eps, gain, shift)
    if kind.act == "mish":
        x = mish(x)
    elif kind.act == "elu":
        x = F.elu(x)
    elif kind.act == "simnorm":
        x = F.softmax(x.unflatten(-1, (-1, kind.simnorm_dim)), dim=-1).flatten(-2)
    return x.to(dtype)


class _HeadStack:
    """MLP heads sharing one input, evaluated together: ``[heads, rows, width]`` activations.

    All layers but the last must agree across heads (widths, LayerNorm, activation); the last
    layers are stacked too when they agree, else evaluated per head.
    """

    def __init__(self, heads: list[nn.Sequential]):
        self.heads = heads
        kinds = [[_kind(layer) for layer in head] for head in heads]
        shapes = [[layer.weight.shape for layer in head] for head in heads]
        if any(k is None for ks in kinds for k in ks) or len({len(ks) for ks in kinds}) != 1:
            raise TypeError("unsupported layers")
        if any(
            ks[:-1] != kinds[0][:-1] or s[:-1] != shapes[0][:-1] for ks, s in zip(kinds, shapes)
        ):
            raise TypeError("heads differ before their last layer")
        self.kinds = kinds[0][:-1]
        self.last_kinds = [ks[-1] for ks in kinds]
        self.stack_last = len(set(self.last_kinds)) == 1 and len({s[-1] for s in shapes}) == 1
        self.params = [p for head in heads for p in head.parameters()]

    def version(self) -> tuple:
        return tuple((p._version, p.data_ptr()) for p in self.params)

    def gather(self, dtype: torch.dtype) -> list[Tensor]:
        """Weights in evaluation layout, cast to ``dtype`` (float32 for :class:`Float32Linear`
        layers); four tensors per layer (group).

        First layer: the heads side by side, ``[in, heads * width]`` and ``[heads * width]``
        (one matmul for all heads). Later layers: ``[heads, in, out]`` and ``[heads, 1, out]``
        for ``bmm``. Each is followed by the LayerNorm gain and shift ``[heads, 1, out]``
        (empty tensors without LayerNorm). Unstacked last layers come one head after another.
        """
        depth = len(self.kinds) + 1
        out = []
        for j in range(depth):
            if j == depth - 1 and not self.stack_last:
                groups = [[head[j]] for head in self.heads]
            else:
                groups = [[head[j] for head in self.heads]]
            for group in groups:
                if j == 0:
                    w = torch.cat([m.weight for m in group]).t().contiguous()
                    b = torch.cat([m.bias for m in group])
                else:
                    w = torch.stack([m.weight.t() for m in group])
                    b = torch.stack([m.bias for m in group]).unsqueeze(1)
                lns = [getattr(m, "ln", None) for m in group]
                if all(isinstance(ln, nn.LayerNorm) for ln in lns):
                    g = torch.stack([ln.weight for ln in lns]).unsqueeze(1)
                    s = torch.stack([ln.bias for ln in lns]).unsqueeze(1)
                else:
                    g, s = torch.empty(0), torch.empty(0)
                float32 = all(type(m) is Float32Linear for m in group)
                out += [t.to(torch.float32 if float32 else dtype) for t in (w, b, g, s)]
        return out

    def forward(self, pre: Tensor, weights: list[Tensor]) -> list[Tensor]:
        """From the first layer's output ``[rows, heads * width]`` to each head's output."""
        heads = len(self.heads)
        h = pre.view(pre.shape[0], heads, -1).transpose(0, 1)  # [heads, rows, width]
        h = _apply(h, self.kinds[0], weights[2], weights[3])
        for j, kind in enumerate(self.kinds[1:], start=1):
            w, b, g, s = weights[4 * j : 4 * j + 4]
            h = _apply(_affine(h, w, b), kind, g, s)
        last = weights[4 * len(self.kinds) :]
        if self.stack_last:
            w, b, g, s = last
            h = h.to(w.dtype)
            return list(_apply(_affine(h, w, b), self.last_kinds[0], g, s).unbind(0))
        outs = []
        for i, kind in enumerate(self.last_kinds):
            w, b, g, s = last[4 * i : 4 * i + 4]
            outs.append(_apply(_affine(h[i : i + 1].to(w.dtype), w, b), kind, g, s)[0])
        return outs


class FusedLatentRollout:
    """The planner's rollout and terminal V for a LatentWorldModel and Critic, in few large ops.

    ``rollout(z, actions)`` with ``z [R, L]`` and time-major ``actions [H, R, A]`` returns the
    per-step rewards ``[H, R]`` (float32), the final latent and, when the world model has a
    termination head and ``termination`` is on, ``[R]`` 1 where no termination was predicted
    (rewards after a predicted termination are 0; else ``None``); ``value(z)`` is
    ``critic.value(z)``. ``dtype`` is the compute precision (float32 or bfloat16);
    ``compile=True`` compiles one imagined step and the value (small graphs: quick to compile,
    and nothing to fuse across steps, whose boundaries are matmuls). Use :meth:`maybe` to build
    one only for module classes it knows.
    """

    def __init__(
        self, world_model, critic, *, dtype=torch.float32, compile=False, termination=True
    ):
        self.world_model, self.critic, self.dtype = world_model, critic, dtype
        # evaluated by the module itself: one small head per step, outside the fused pair
        self.termination = termination and world_model.termination_head is not None
        self.latent_dim = world_model.latent_dim
        self.model_heads = _HeadStack([world_model.dynamics, world_model.reward_head])
        if self.model_heads.stack_last:
            raise TypeError("dynamics and reward heads are expected to differ in their last layer")
        self.value_heads = _HeadStack(list(critic.v_nets)) if critic is not None else None
        self.compile = compile
        self._bind()

    def _bind(self) -> None:
        self._cache_key, self._weights = None, None
        step, value = self._step, self._value
        if self.compile:
            step, value = torch.compile(step, dynamic=False), torch.compile(value, dynamic=False)
        self._step_fn, self._value_fn = step, value

    def __getstate__(self) -> dict:  # compiled functions do not pickle: rebuilt on load
        drop = ("_step_fn", "_value_fn", "_weights", "_cache_key")
        return {k: v for k, v in self.__dict__.items() if k not in drop}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    @classmethod
    def maybe(cls, world_model, critic, **kwargs) -> FusedLatentRollout | None:
        """A fused evaluator when the modules are ours and fusable, else ``None``."""
        if type(world_model) is not LatentWorldModel:
            return None
        if critic is not None and type(critic) is not Critic:
            return None
        try:
            return cls(world_model, critic, **kwargs)
        except TypeError:
            return None

    def _gathered(self) -> tuple[list[Tensor], list[Tensor]]:
        """(world-model weights, value-head weights), re-gathered after any parameter change."""
        stacks = [self.model_heads, self.value_heads]
        key = tuple(s.version() for s in stacks if s is not None) + (self.dtype,)
        if key != self._cache_key:
            with torch.no_grad():
                self._weights = tuple(s.gather(self.dtype) if s else [] for s in stacks)
            self._cache_key = key
        return self._weights

    def rollout(self, z: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        weights, z, rewards = self._gathered()[0], z.to(self.dtype), []
        alive = z.new_ones(z.shape[0], dtype=torch.float32) if self.termination else None
        for a in actions.to(self.dtype):
            z, reward = self._step_fn(z, a, weights)
            if alive is not None:
                reward = reward * alive
                alive = alive * ~self.world_model.terminates(z.float())
            rewards.append(reward)
        return torch.stack(rewards), z, alive

    def value(self, z: Tensor) -> Tensor:
        return self.critic.reduce_heads(self.head_values(z))

    def head_values(self, z: Tensor) -> Tensor:
        """Both V heads stacked, ``[2, R, 1]`` float32 (``Critic.v``)."""
        return self._value_fn(z, self._gathered()[1])

    def _step(self, z: Tensor, a: Tensor, weights: list[Tensor]) -> tuple[Tensor, Tensor]:
        """One imagined step: both heads' first layer in one matmul, then the stacked heads."""
        pre = torch.mm(torch.cat([z, a], dim=-1), weights[0]) + weights[1]
        z, reward = self.model_heads.forward(pre, weights)
        return z, self.world_model.to_reward(reward).squeeze(-1).float()

    def _value(self, z: Tensor, weights: list[Tensor]) -> Tensor:
        pre = torch.mm(z.to(self.dtype), weights[0]) + weights[1]
        return torch.stack(self.value_heads.forward(pre, weights)).float()
