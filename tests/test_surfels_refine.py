from __future__ import annotations

import math

import pytest
import torch

from dytact_core.errors import ConfigError
from dytact_core.surfels import RefineConfig, RefinementMLP, positional_encoding


def _inputs(n: int = 32, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    means = (0.1 * torch.randn(n, 3, generator=gen)).requires_grad_(True)
    quats = torch.randn(n, 4, generator=gen).requires_grad_(True)
    scales = (0.003 * torch.rand(n, 2, generator=gen) + 1e-3).requires_grad_(True)
    return means, quats, scales


def test_positional_encoding_by_hand():
    p = torch.tensor([[0.25, -0.5]])
    enc = positional_encoding(p, 2)
    expected = torch.tensor(
        [[0.25, -0.5,
          math.sin(math.pi * 0.25), math.sin(-math.pi * 0.5), math.sin(2 * math.pi * 0.25), math.sin(-2 * math.pi * 0.5),
          math.cos(math.pi * 0.25), math.cos(-math.pi * 0.5), math.cos(2 * math.pi * 0.25), math.cos(-2 * math.pi * 0.5)]]
    )
    torch.testing.assert_close(enc, expected)
    assert positional_encoding(torch.zeros(5, 3), 0).shape == (5, 3)


@pytest.mark.parametrize("preset,depth,width,params", [("paper", 8, 256, 492_297), ("cpu", 4, 64, 20_425)])
def test_presets(preset, depth, width, params):
    mlp = RefinementMLP(num_frames=10, config=preset)
    assert mlp.in_dim == 114
    linears = [m for m in mlp.hidden if isinstance(m, torch.nn.Linear)]
    assert len(linears) == depth and all(m.out_features == width for m in linears)
    assert sum(p.numel() for p in mlp.parameters()) == params


def test_zero_at_init_and_identity_refine():
    mlp = RefinementMLP(num_frames=10, config="cpu")
    means, quats, scales = _inputs()
    dx, dr, ds = mlp(means, quats, scales, frame=3)
    assert torch.count_nonzero(dx) == 0 and torch.count_nonzero(dr) == 0 and torch.count_nonzero(ds) == 0
    m2, q2, s2 = mlp.refine(means, quats, scales, frame=3)
    torch.testing.assert_close(m2, means)
    torch.testing.assert_close(q2, quats / quats.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(s2, scales)


def test_stop_gradient_inputs_but_mlp_trains():
    torch.manual_seed(0)
    mlp = RefinementMLP(num_frames=10, config="cpu")
    with torch.no_grad():
        # Non-zero head, so gradients reach every layer, not only the head.
        mlp.head.weight.normal_(0, 0.1)
    means, quats, scales = _inputs()
    dx, dr, ds = mlp(means, quats, scales, frame=9)
    (dx.square().sum() + dr.square().sum() + ds.square().sum()).backward()
    for p in mlp.parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert means.grad is None and quats.grad is None and scales.grad is None
    # refine() adds the offsets, so the inputs still get the identity path's gradient.
    m2, _, _ = mlp.refine(means, quats, scales, frame=0)
    m2.sum().backward()
    torch.testing.assert_close(means.grad, torch.ones_like(means))


def test_frame_index_is_normalised():
    mlp = RefinementMLP(num_frames=5, config=RefineConfig(depth=1, width=4, freqs_j=0))
    means, quats, scales = _inputs(3)
    enc_last = mlp.encode(means, quats, scales, frame=4)
    enc_mid = mlp.encode(means, quats, scales, frame=2)
    assert torch.all(enc_last[:, -1] == 1.0) and torch.all(enc_mid[:, -1] == 0.5)


def test_refine_errors():
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        RefinementMLP(num_frames=3, config="huge")
    with pytest.raises(ConfigError, match="num_frames"):
        RefinementMLP(num_frames=0)
    with pytest.raises(ConfigError, match="extent"):
        RefinementMLP(num_frames=2, extent=0.0)
    mlp = RefinementMLP(num_frames=2, config="cpu")
    means, quats, scales = _inputs(4)
    with pytest.raises(ConfigError, match=r"frame 2 outside \[0, 2\)"):
        mlp(means, quats, scales, frame=2)
    with pytest.raises(ConfigError, match=r"expected means \[N, 3\]"):
        mlp(means, quats[:, :3], scales, frame=0)


def test_more_refine_errors():
    with pytest.raises(ConfigError, match="num_freqs must be >= 0"):
        positional_encoding(torch.zeros(2, 3), -1)
    with pytest.raises(ConfigError, match="depth and width must be >= 1"):
        RefinementMLP(num_frames=2, config=RefineConfig(depth=0))
    with pytest.raises(ConfigError, match=r"'center' must have shape \(3,\)"):
        RefinementMLP(num_frames=2, center=(0.0, 0.0))
