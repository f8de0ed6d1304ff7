"""SH irradiance shading of surfel colours."""
from __future__ import annotations

import math

import pytest
import torch

from dytact_core.errors import ConfigError
from dytact_core.fit import init_state, preset
from dytact_core.surfels.shading import Lighting, outward, sh_basis
from dytact_core.synth import SynthConfig, generate_capture


def test_sh_basis_by_hand():
    z = torch.tensor([[0.0, 0.0, 1.0]])
    # At the pole only Y_0, Y_1^0 and Y_2^0 are non-zero: 1/(2 sqrt(pi)), sqrt(3/(4 pi)), sqrt(5/(4 pi)).
    expected = torch.zeros(1, 9)
    expected[0, 0] = 0.5 / math.sqrt(math.pi)
    expected[0, 2] = math.sqrt(3 / (4 * math.pi))
    expected[0, 6] = math.sqrt(5 / (4 * math.pi))
    torch.testing.assert_close(sh_basis(z), expected, atol=1e-6, rtol=0)


def test_sh_basis_is_orthonormal_on_the_sphere():
    # Fibonacci points integrate smooth functions on the sphere accurately.
    n = 20000
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (3 - math.sqrt(5)) * i
    r = torch.sqrt(1 - z * z)
    dirs = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)
    Y = sh_basis(dirs)
    gram = Y.T @ Y * (4 * math.pi / n)
    # The normalisation constants are given to 6 digits.
    torch.testing.assert_close(gram, torch.eye(9, dtype=torch.float64), atol=2e-5, rtol=0)


def test_lighting_starts_at_a_constant_shade_of_one():
    normals = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    torch.testing.assert_close(Lighting()(normals), torch.ones(50, 3))
    with pytest.raises(ConfigError, match=r"sh_basis: normals must be \[N, 3\]"):
        sh_basis(torch.zeros(3))


def test_outward_flips_normals_away_from_the_centroid():
    means = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]])
    normals = torch.tensor([[-1.0, 0, 0], [-1.0, 0, 0]])
    torch.testing.assert_close(outward(normals, means), torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]]))


def test_shaded_model_renders_like_the_plain_one_until_the_light_is_learnt():
    capture = generate_capture(SynthConfig(views=2, heldout_views=1, frames=5, width=48, height=48, seed=3))
    plain = init_state(capture, preset("tiny")).model.scene(2)
    shaded_model = init_state(capture, preset("tiny", shading=True)).model
    torch.testing.assert_close(shaded_model.scene(2).colors, plain.colors)
    with torch.no_grad():
        shaded_model.lighting.coeffs[2] = 0.5  # brighter towards +z
    normals = shaded_model.scene(2).normals()
    lit = shaded_model.scene(2).colors
    hand = shaded_model.scene(2).slice("hand_right")
    up = normals[hand, 2] > 0.9
    assert torch.all(lit[hand][up] > plain.colors[hand][up])
