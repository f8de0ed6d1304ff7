"""Static scene lighting for surfel colours: second-order spherical-harmonic irradiance.

A hand turns under the fixed lights of a capture rig, so the same skin is
brighter in one frame than in the next; a surfel with one colour cannot
follow, and the photometric loss then bends geometry and opacity to make up
for it. A Lambertian surface under any distant, static lighting has an
irradiance that nine real spherical harmonics of the normal capture to
within a few percent (Ramamoorthi and Hanrahan, 2001), so a surfel's colour
at a frame is its albedo times

    shade(n) = sum_k c_k Y_k(n),   c : [9, 3] (one set per colour channel),

with n its unit normal in the world at that frame and c shared by every
surfel of the scene. c starts at a constant shade of 1, where the model is
the plain static-colour one.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from dytact_core.errors import ConfigError

# Real spherical harmonics of degrees 0-2 (the usual normalisation).
_Y0, _Y1, _Y2A, _Y2B, _Y2C = 0.282095, 0.488603, 1.092548, 0.315392, 0.546274


def sh_basis(normals: Tensor) -> Tensor:  # [N, 3] unit -> [N, 9]
    """The nine real spherical harmonics of degree <= 2 at unit vectors."""
    if normals.ndim != 2 or normals.shape[1] != 3:
        raise ConfigError(f"sh_basis: normals must be [N, 3], got {tuple(normals.shape)}")
    x, y, z = normals.unbind(-1)
    return torch.stack([
        torch.full_like(x, _Y0),
        _Y1 * y, _Y1 * z, _Y1 * x,
        _Y2A * x * y, _Y2A * y * z, _Y2B * (3 * z * z - 1), _Y2A * x * z, _Y2C * (x * x - y * y),
    ], dim=-1)


class Lighting(nn.Module):
    """Learnable SH irradiance shared by a scene: ``shade(normals) -> [N, 3]``."""

    def __init__(self) -> None:
        super().__init__()
        coeffs = torch.zeros(9, 3)
        coeffs[0] = 1.0 / _Y0
        self.coeffs = nn.Parameter(coeffs)

    def forward(self, normals: Tensor) -> Tensor:  # [N, 3] -> [N, 3]
        return (sh_basis(normals) @ self.coeffs).clamp_min(0.0)


def outward(normals: Tensor, means: Tensor) -> Tensor:  # [N, 3], [N, 3] -> [N, 3]
    """Normals flipped to point away from the centroid of `means` (a closed body's
    outside, for surfels whose normal sign is arbitrary)."""
    away = means - means.mean(dim=0, keepdim=True)
    sign = torch.where((normals * away).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    return normals * sign


__all__ = ["Lighting", "outward", "sh_basis"]
