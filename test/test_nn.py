"""Tests for the shared layers in torchrl_modip.nn."""

import pytest
import torch
from torch import nn

from torchrl_modip.nn import (
    Float32Linear,
    LNResNet,
    Mish,
    NormedLinear,
    SimNorm,
    SinusoidalPosEmb,
    mish,
    mlp,
    zero_init_,
)


def test_simnorm_groups_sum_to_one():
    x = SimNorm(5)(torch.randn(3, 4, 50))
    assert x.shape == (3, 4, 50)
    groups = x.view(3, 4, 10, 5)
    torch.testing.assert_close(groups.sum(-1), torch.ones(3, 4, 10))
    assert (x > 0).all()


@pytest.mark.parametrize("layer_norm", [True, False])
def test_normed_linear(layer_norm):
    layer = NormedLinear(7, 16, act=nn.ELU(), dropout=0.5, layer_norm=layer_norm)
    assert isinstance(layer.ln, nn.LayerNorm) == layer_norm
    layer.eval()
    x = torch.randn(8, 7)
    y = layer(x)
    assert y.shape == (8, 16) and (y >= -1).all()  # ELU lower bound
    if layer_norm:
        pre = nn.functional.layer_norm(nn.functional.linear(x, layer.weight, layer.bias), (16,))
        torch.testing.assert_close(y, nn.functional.elu(pre), atol=1e-5, rtol=1e-5)
    assert isinstance(NormedLinear(3, 4).act, nn.Identity)  # act=None: no activation


def test_mlp_structure_and_out_act():
    plain = mlp(6, [32, 32], 3)
    assert len(plain) == 3 and type(plain[-1]) is Float32Linear
    assert all(isinstance(m, NormedLinear) for m in plain[:-1])
    assert plain(torch.randn(5, 6)).shape == (5, 3)
    normed = mlp(6, [32], 10, act=nn.ELU, out_act=SimNorm(5))
    assert isinstance(normed[-1], NormedLinear) and isinstance(normed[0].act, nn.ELU)
    torch.testing.assert_close(normed(torch.randn(4, 6)).view(4, 2, 5).sum(-1), torch.ones(4, 2))
    no_ln = mlp(6, [32], 1, layer_norm=False)
    assert not any(isinstance(m, nn.LayerNorm) for m in no_ln.modules())


def test_zero_init():
    net = mlp(4, [8], 2)
    zero_init_(net[-1])
    assert torch.count_nonzero(net(torch.randn(3, 4))) == 0


def test_lnresnet_shapes_blocks_and_dropout():
    net = LNResNet(10, 4, hidden=32, blocks=3, dropout=0.1)
    blocks = [m for m in net.modules() if type(m).__name__ == "_ResBlock"]
    assert len(blocks) == 3
    widths = [m.out_features for m in blocks[0].modules() if isinstance(m, nn.Linear)]
    assert widths == [128, 32]
    x = torch.randn(6, 10)
    assert net(x).shape == (6, 4)
    net.eval()
    torch.testing.assert_close(net(x), net(x))
    net.train()
    assert not torch.allclose(net(x), net(x))


def test_sinusoidal_pos_emb():
    emb = SinusoidalPosEmb(16)
    out = emb(torch.arange(5))
    assert out.shape == (5, 16)
    assert out.abs().max() <= 1
    assert torch.linalg.matrix_rank(out) == 5  # distinct steps map to distinct embeddings
    with pytest.raises(ValueError):
        SinusoidalPosEmb(7)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16, torch.float16])
def test_mish_matches_aten_values_and_gradients(dtype):
    """Our Mish is ATen's function (values and gradients), with no overflow at large inputs."""
    x = torch.cat([torch.linspace(-30, 30, 601), torch.tensor([-1e4, 1e4])]).to(dtype)
    ours, ref = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    tol = {"atol": 1e-5, "rtol": 1e-5} if dtype in (torch.float32, torch.float64) else {}
    y = Mish()(ours)
    torch.testing.assert_close(y, nn.functional.mish(ref), **tol)
    y.sum().backward()
    nn.functional.mish(ref).sum().backward()
    torch.testing.assert_close(ours.grad, ref.grad, **tol)
    with torch.no_grad():
        torch.testing.assert_close(mish(x), nn.functional.mish(x), **tol)
    assert torch.isfinite(y).all() and torch.isfinite(ours.grad).all()
    assert isinstance(mlp(3, [4], 2)[0].act, Mish)  # the default activation of our MLPs


def test_float32_linear_under_autocast():
    """The heads' output layer: float32 output and gradients under bfloat16 autocast, the plain
    Linear's values outside it."""
    torch.manual_seed(0)
    layer, x = Float32Linear(8, 1), torch.randn(4, 8)
    torch.testing.assert_close(layer(x), nn.functional.linear(x, layer.weight, layer.bias))
    with torch.autocast("cpu", torch.bfloat16):
        hidden = nn.functional.linear(x, torch.eye(8))  # bfloat16, as a hidden layer's output
        y = layer(hidden)
    assert hidden.dtype == torch.bfloat16 and y.dtype == torch.float32
    y.sum().backward()
    assert layer.weight.grad.dtype == torch.float32 and layer.weight.grad.abs().sum() > 0
