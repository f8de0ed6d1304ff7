"""Readable PyTorch twin of the surfel compositing kernel: the test oracle.

Every pixel composites every surfel of its camera (dense [P, N] tensors, P
pixels of a chunk), with masks for the skip and termination rules, so the
code reads like the math and autograd supplies the backward pass. It is slow
and memory-hungry by design; ``dytact_core.render._cpu`` is the fast twin.

Per pixel centre (px, py) and surfel, in depth order of the surfel centres,
with a, b, c the x, y and z rows of K WH (the columns M_u, M_v, M_w of M) and
f the filter centre (``Projection.centres2d``):
  h_u = px c - a, h_v = py c - b, p = h_u x h_v, (u, v) = (p_x, p_y) / p_z
  rho3d = u^2 + v^2, rho2d = 2 |(px, py) - f|^2
  rho = min(rho3d, rho2d); alpha = min(alpha_max, o exp(-rho / 2))
A surfel is skipped where alpha < 1/255, where its depth is not beyond
``near``, or where the pixel lies outside its bounding box (which only ever
holds pixels with alpha < 1/255, see ``_project``). Compositing stops before
the first surfel that would bring the transmittance below 1e-4 (3DGS/gsplat).

What ``convention`` changes (``"projected"``, the default, against ``"gsplat"``,
which is what gsplat's ``rasterization_2dgs`` computes, CUDA kernel and all):
- the filter centre f (see ``_project``);
- alpha_max: 0.99 (2DGS's CUDA code) against 0.999 (gsplat);
- depth: the ray-splat intersection ``c . (u, v, 1)`` where rho3d wins and the
  centre depth z_c where the filter wins (the filter stands for the splat as a
  blob at its centre), against z_c everywhere (gsplat composites the centre
  depth as an extra colour channel). It feeds the depth maps and distortion;
- distortion (w_i = alpha_i T_i): 2DGS's sum_{j<i} w_i w_j (m_i - m_j)^2 with
  m = far / (far - near) (1 - near / depth), against gsplat's
  sum_{j<i} 2 w_i w_j (depth_i - depth_j) in metres;
- p_z = 0 (the ray runs in the splat's plane): rho3d = inf, so the filter
  decides, against skipping the surfel (gsplat); and termination at exactly
  T = 1e-4 (gsplat stops there too). Both only matter on a measure-zero set.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from dytact_core.render._project import ALPHA_MIN, Projection

ALPHA_MAX = 0.99
ALPHA_MAX_GSPLAT = 0.999
T_MIN = 1e-4
MEDIAN_T = 0.5


class RasterMaps(NamedTuple):
    """Raw per-pixel outputs of the compositing stage (both twins return this).

    Attributes
    ----------
    features : [C, H, W, D + 4] sums of w_i f_i with f_i = (colour (D), depth, normal (3)).
    transmittance : [C, H, W] final transmittance T (alpha = 1 - T).
    depth_median : [C, H, W] depth of the last contributor while T > 0.5 (0 if none).
    distortion : [C, H, W] depth distortion (its formula is the convention's,
        see the module docstring).
    """

    features: Tensor
    transmittance: Tensor
    depth_median: Tensor
    distortion: Tensor


def _rasterize_torch(
    proj: Projection,
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D]
    width: int,
    height: int,
    near: float,
    far: float,
    pixel_chunk: int = 4096,
    recompute: bool = False,
    convention: str = "projected",
) -> RasterMaps:
    """Composite every surfel at every pixel, one camera and pixel chunk at a time.

    ``recompute=True`` wraps each chunk in activation checkpointing so that
    memory holds one chunk's [P, N] tensors instead of the whole image's
    (used by the benchmark on big scenes; the result is identical).
    """
    C = proj.depths.shape[0]
    gsplat = convention == "gsplat"
    ys, xs = torch.meshgrid(
        torch.arange(height, device=colors.device),
        torch.arange(width, device=colors.device),
        indexing="ij",
    )
    xs, ys = xs.reshape(-1), ys.reshape(-1)  # [H W] pixel indices
    per_camera = []
    for c in range(C):
        # Stable sort: ties keep index order, as the kernel's per-tile sort does.
        order = torch.sort(proj.depths[c], stable=True).indices
        surfels = (
            proj.Mu[c, order], proj.Mv[c, order], proj.means2d[c, order], proj.centres2d[c, order],
            proj.depths[c, order], proj.normals[c, order], opacities[order], colors[order],
            proj.bbox[c, order],
        )
        chunks = []
        for start in range(0, xs.numel(), pixel_chunk):
            x, y = xs[start:start + pixel_chunk], ys[start:start + pixel_chunk]
            if recompute and torch.is_grad_enabled():
                chunks.append(checkpoint(_composite, x, y, *surfels, near, far, gsplat,
                                         use_reentrant=False))
            else:
                chunks.append(_composite(x, y, *surfels, near, far, gsplat))
        per_camera.append([torch.cat(parts, dim=0) for parts in zip(*chunks)])
    features, trans, median, dist = (torch.stack([cam[k] for cam in per_camera]) for k in range(4))
    return RasterMaps(
        features.reshape(C, height, width, -1),
        trans.reshape(C, height, width),
        median.reshape(C, height, width),
        dist.reshape(C, height, width),
    )


def _composite(
    x: Tensor,  # [P] pixel column indices
    y: Tensor,  # [P] pixel row indices
    Mu: Tensor,  # [N, 3] depth-sorted from here on
    Mv: Tensor,  # [N, 3]
    means2d: Tensor,  # [N, 2]
    centres2d: Tensor,  # [N, 2]
    depths: Tensor,  # [N]
    normals: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D]
    bbox: Tensor,  # [N, 4] int
    near: float,
    far: float,
    gsplat: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Front-to-back compositing of depth-sorted surfels at P pixels."""
    dtype = Mu.dtype
    px = (x.to(dtype) + 0.5)[:, None, None]  # [P, 1, 1]
    py = (y.to(dtype) + 0.5)[:, None, None]
    # Rows of K WH: pixel x, pixel y and depth as linear forms of (u, v, 1).
    row_x = torch.stack([Mu[:, 0], Mv[:, 0], means2d[:, 0] * depths], dim=-1)  # [N, 3]
    row_y = torch.stack([Mu[:, 1], Mv[:, 1], means2d[:, 1] * depths], dim=-1)
    row_z = torch.stack([Mu[:, 2], Mv[:, 2], depths], dim=-1)

    # Ray-splat intersection in splat coordinates: the (u, v, 1) that maps to (px, py).
    h_u = px * row_z - row_x  # [P, N, 3]
    h_v = py * row_z - row_y
    p = torch.linalg.cross(h_u, h_v, dim=-1)
    has_hit = p[..., 2] != 0
    pz = torch.where(has_hit, p[..., 2], torch.ones_like(p[..., 2]))
    u, v = p[..., 0] / pz, p[..., 1] / pz  # [P, N]
    rho3d = torch.where(has_hit, u * u + v * v, torch.full_like(u, float("inf")))
    d2 = centres2d[None] - torch.cat([px, py], dim=-1)  # [P, N, 2]
    rho2d = 2.0 * (d2 * d2).sum(-1)
    use3d = rho3d <= rho2d
    rho = torch.where(use3d, rho3d, rho2d)
    if gsplat:
        depth = depths.expand_as(u)
    else:
        depth = torch.where(use3d, u * Mu[:, 2] + v * Mv[:, 2] + depths, depths.expand_as(u))
    alpha = torch.clamp(opacities * torch.exp(-0.5 * rho), max=ALPHA_MAX_GSPLAT if gsplat else ALPHA_MAX)

    # Skip rules, then transmittance with early termination.
    xc, yc = x[:, None], y[:, None]
    inside = (xc >= bbox[:, 0]) & (xc < bbox[:, 1]) & (yc >= bbox[:, 2]) & (yc < bbox[:, 3])
    valid = inside & (alpha >= ALPHA_MIN) & (depth > near)
    if gsplat:
        valid = valid & has_hit
    a = torch.where(valid, alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1.0 - a, dim=1)  # transmittance after each surfel
    T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], dim=1)
    # A prefix, as T only decreases; gsplat also stops at T == T_MIN exactly.
    alive = T_after > T_MIN if gsplat else T_after >= T_MIN
    contrib = valid & alive
    w = torch.where(contrib, a * T_before, torch.zeros_like(a))  # [P, N]
    T_final = torch.where(alive, 1.0 - a, torch.ones_like(a)).prod(dim=1)

    safe_depth = torch.where(contrib, depth, torch.ones_like(depth))
    feats = (
        w @ colors,
        (w * safe_depth).sum(1, keepdim=True),
        w @ normals,
    )
    features = torch.cat(feats, dim=-1)  # [P, D + 4]

    # Median: the last contributor reached while T > 0.5.
    is_med = contrib & (T_before > MEDIAN_T)
    position = torch.arange(1, w.shape[1] + 1, device=w.device)
    last = (is_med * position).argmax(dim=1, keepdim=True)  # [P, 1]
    median = torch.where(
        is_med.any(dim=1), safe_depth.gather(1, last)[:, 0], torch.zeros_like(T_final)
    )

    # Distortion with running sums over the surfels in front (2DGS's, gsplat's).
    A = 1.0 - T_before
    if gsplat:
        wd = w * safe_depth
        D1 = torch.cumsum(wd, dim=1) - wd  # exclusive prefix sums
        distortion = (2.0 * w * (safe_depth * A - D1)).sum(1)
    else:
        m = far / (far - near) * (1.0 - near / safe_depth)
        wm = w * m
        D1 = torch.cumsum(wm, dim=1) - wm
        D2 = torch.cumsum(wm * m, dim=1) - wm * m
        distortion = (w * (m * m * A + D2 - 2.0 * m * D1)).sum(1)
    return features, T_final, median, distortion
