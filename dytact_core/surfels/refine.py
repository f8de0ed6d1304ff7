"""Time-dependent refinement module R_theta (DyTact, eq. 3).

Input: the stop-gradient world attributes of every hand surfel (x' [3],
r' [4], s' [2]) and the frame index j, each NeRF-encoded,
gamma(p, L) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)),
identity included as in NeRF's code. Output: offsets (dx' [3], dr' [4],
ds' [2]) added in world space.

Normalisation (the paper is silent; these keep every encoded input in
about [-1, 1], where the chosen frequencies are meaningful):
- x' enters as (x' - center) / extent and s' as s' / extent, with `center`
  and `extent` (metres) fixed at construction from the capture's hand
  region; r' enters as the unit quaternion.
- j enters as j / max(num_frames - 1, 1) in [0, 1]. A raw integer j would
  make every sin(2^k pi j) zero.
- dx' and ds' are produced in the same normalised units and multiplied by
  `extent`, so they are metres; dr' is added to the unit quaternion, which
  is renormalised; s' + ds' is clamped at `min_scale` to stay positive.

Presets (per-surfel cost of one forward pass; the input width is
3*17 + 4*9 + 2*9 + 1*9 = 114):
- "paper": 8 hidden layers of width 256 (the paper's MLP), 0.49 M
  parameters, about 0.49 M multiply-adds per surfel.
- "cpu": 4 hidden layers of width 64, 20 k parameters, about 20 k
  multiply-adds per surfel (25x cheaper). Its effect on accuracy is
  measured by the contact benchmark's ablation, not assumed here.
The last layer is zero-initialised, so the module starts as the identity.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dytact_core.errors import ConfigError
from dytact_core.surfels.rotations import normalize_quat


@dataclass(frozen=True)
class RefineConfig:
    """Architecture of R_theta; the defaults are the paper's."""

    depth: int = 8
    width: int = 256
    freqs_x: int = 8
    freqs_r: int = 4
    freqs_s: int = 4
    freqs_j: int = 4
    min_scale: float = 1e-6

    @classmethod
    def preset(cls, name: str) -> "RefineConfig":
        """"paper" (8 x 256) or "cpu" (4 x 64)."""
        presets = {"paper": cls(), "cpu": cls(depth=4, width=64)}
        if name not in presets:
            raise ConfigError(f"RefineConfig.preset: unknown preset {name!r}, expected one of {sorted(presets)}")
        return presets[name]


def positional_encoding(p: Tensor, num_freqs: int) -> Tensor:  # [..., D] -> [..., D * (1 + 2 L)]
    """NeRF encoding with the identity: (p, sin(2^k pi p), cos(2^k pi p)) for k < L."""
    if num_freqs < 0:
        raise ConfigError(f"positional_encoding: num_freqs must be >= 0, got {num_freqs}")
    freqs = math.pi * 2.0 ** torch.arange(num_freqs, dtype=p.dtype, device=p.device)
    angles = (p[..., None, :] * freqs[:, None]).flatten(-2)  # [..., L * D]
    return torch.cat([p, torch.sin(angles), torch.cos(angles)], dim=-1)


class RefinementMLP(nn.Module):
    """R_theta: world offsets of the hand surfels for one frame.

    Parameters
    ----------
    num_frames : T, used to normalise the frame index to [0, 1]
    center : (3,) metres, centre of the region the hands move in
    extent : metres, half-size of that region
    config : RefineConfig or a preset name ("paper", "cpu")
    """

    def __init__(
        self,
        num_frames: int,
        center: Tensor | tuple[float, float, float] = (0.0, 0.0, 0.0),  # [3]
        extent: float = 0.2,
        config: RefineConfig | str = "paper",
    ) -> None:
        super().__init__()
        if isinstance(config, str):
            config = RefineConfig.preset(config)
        if num_frames < 1:
            raise ConfigError(f"RefinementMLP: field 'num_frames' must be >= 1, got {num_frames}")
        if not extent > 0:
            raise ConfigError(f"RefinementMLP: field 'extent' must be positive, got {extent}")
        if config.depth < 1 or config.width < 1:
            raise ConfigError(f"RefinementMLP: depth and width must be >= 1, got {config.depth} x {config.width}")
        self.config = config
        self.num_frames = int(num_frames)
        self.extent = float(extent)
        center = torch.as_tensor(center, dtype=torch.float32)
        if center.shape != (3,):
            raise ConfigError(f"RefinementMLP: field 'center' must have shape (3,), got {tuple(center.shape)}")
        self.register_buffer("center", center)
        in_dim = (
            3 * (1 + 2 * config.freqs_x)
            + 4 * (1 + 2 * config.freqs_r)
            + 2 * (1 + 2 * config.freqs_s)
            + (1 + 2 * config.freqs_j)
        )
        layers: list[nn.Module] = []
        dim = in_dim
        for _ in range(config.depth):
            layers += [nn.Linear(dim, config.width), nn.ReLU(inplace=True)]
            dim = config.width
        self.hidden = nn.Sequential(*layers)
        self.head = nn.Linear(dim, 9)
        # Zero last layer: training starts exactly from the template binding.
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.in_dim = in_dim

    def encode(self, means: Tensor, quats: Tensor, scales: Tensor, frame: int) -> Tensor:
        """Stop-gradient, normalised, encoded input features (N, in_dim)."""
        n = means.shape[0]
        if means.shape != (n, 3) or quats.shape != (n, 4) or scales.shape != (n, 2):
            raise ConfigError(
                "RefinementMLP: expected means [N, 3], quats [N, 4], scales [N, 2], got "
                f"{tuple(means.shape)}, {tuple(quats.shape)}, {tuple(scales.shape)}"
            )
        if not 0 <= int(frame) < self.num_frames:
            raise ConfigError(f"RefinementMLP: frame {frame} outside [0, {self.num_frames})")
        x = (means.detach() - self.center.to(means)) / self.extent
        r = normalize_quat(quats.detach())
        s = scales.detach() / self.extent
        j = torch.full((n, 1), int(frame) / max(self.num_frames - 1, 1), dtype=means.dtype, device=means.device)
        c = self.config
        return torch.cat(
            [
                positional_encoding(x, c.freqs_x),
                positional_encoding(r, c.freqs_r),
                positional_encoding(s, c.freqs_s),
                positional_encoding(j, c.freqs_j),
            ],
            dim=-1,
        )

    def forward(
        self,
        means: Tensor,  # [N, 3]
        quats: Tensor,  # [N, 4]
        scales: Tensor,  # [N, 2]
        frame: int,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Offsets dx' (N, 3) metres, dr' (N, 4), ds' (N, 2) metres."""
        out = self.head(self.hidden(self.encode(means, quats, scales, frame)))
        return out[:, :3] * self.extent, out[:, 3:7], out[:, 7:9] * self.extent

    def refine(
        self,
        means: Tensor,  # [N, 3]
        quats: Tensor,  # [N, 4]
        scales: Tensor,  # [N, 2]
        frame: int,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Refined world attributes x' + dx', normalize(r' + dr'), max(s' + ds', min_scale)."""
        dx, dr, ds = self(means, quats, scales, frame)
        return means + dx, normalize_quat(quats + dr), (scales + ds).clamp_min(self.config.min_scale)
