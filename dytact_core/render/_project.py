"""Per-camera projection of 2D Gaussian surfels (plain PyTorch, differentiable).

This is the O(C N) half of rasterization, shared by every CPU backend: it turns
world-space surfels into the per-camera quantities the per-pixel compositing
needs, with autograd carrying gradients back to means, quats and scales.

Conventions (gsplat's ``rasterization_2dgs``): for camera c and surfel n let
``t_u = R_cw R_s[:, 0] s_u`` and ``t_v = R_cw R_s[:, 1] s_v`` be the scaled
tangent axes in the camera frame and ``mu_c = R_cw mean + t`` the centre.
``WH = [t_u | t_v | mu_c]`` maps splat coordinates (u, v, 1) to camera space and
``K WH = [K t_u | K t_v | K mu_c]`` to homogeneous pixels; ``M = (K WH)^T``.
This module returns the columns ``Mu = K t_u`` and ``Mv = K t_v``; the third,
``K mu_c``, is rebuilt downstream as ``(z_c m_x, z_c m_y, z_c)`` from the
projected centre ``m = means2d`` and its depth ``z_c``, so that the gradient
reaching ``means2d`` is the gradient with respect to the projected centre in
pixels at fixed depth and fixed tangent axes (2DGS's densification proxy).

The screen-space low-pass filter is a disk around ``centres2d``, whose
definition is the one thing ``convention`` changes here:
- ``"projected"``: the projected centre, ``centres2d = means2d``;
- ``"gsplat"``: the centre of the conic bounding the image of the unit circle
  u^2 + v^2 = 1 (gsplat's ``means2d``, the 2DGS CUDA code's ``point_image``):
  with a, b, c the x, y, z rows of K WH and ``<p, q> = p_u q_u + p_v q_v - p_w q_w``,
  ``centres2d = (<a, c>, <b, c>) / <c, c>``. It differs from the projected
  centre for tilted surfels under perspective, by up to about a pixel for
  small ones. Its gradient reaches means, quats and scales, not ``means2d``
  (gsplat keeps its densification proxy free of it too). Surfels with
  ``<c, c> = 0`` have no centre and are culled, as gsplat culls them.
The normal faces the camera: gsplat's rule flips it where ``n . mu_c >= 0``,
the projected convention where ``n . mu_c > 0`` (they differ only edge-on).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

# Alpha below this is skipped; it also fixes the footprint used for culling.
ALPHA_MIN = 1.0 / 255.0
# Pixels of slack around the exact footprint bounding box: a pixel centre that
# falls outside it has alpha well below ALPHA_MIN, so culling never changes an
# image, only saves work (the tests rely on this).
BBOX_PAD = 1.0
# Values of ``convention`` (see the module docstring and ``_torch``).
CONVENTIONS = ("projected", "gsplat")


class Projection(NamedTuple):
    """Per-camera surfel quantities consumed by the compositing stage.

    Attributes
    ----------
    Mu, Mv : [C, N, 3] ``K t_u`` and ``K t_v``: rows 0 and 1 of M = (K WH)^T.
    means2d : [C, N, 2] projected centres in pixels (differentiable leaf of the proxy).
    centres2d : [C, N, 2] centres of the screen-space filter (``means2d`` itself
        with the projected convention).
    depths : [C, N] camera-frame z of the centres (sort key and ``M_w`` scale).
    normals : [C, N, 3] unit camera-frame normals, flipped to face the camera.
    bbox : [C, N, 4] int32 pixel index ranges ``x_lo, x_hi, y_lo, y_hi`` (half-open)
        whose centres the surfel may touch; empty (``x_lo == x_hi``) when culled.
    radii : [C, N] int32 screen radius in pixels, 0 when culled.
    """

    Mu: Tensor
    Mv: Tensor
    means2d: Tensor
    centres2d: Tensor
    depths: Tensor
    normals: Tensor
    bbox: Tensor
    radii: Tensor


def quat_to_rotmat(quats: Tensor) -> Tensor:  # [N, 4] wxyz -> [N, 3, 3]
    """Rotation matrices of (not necessarily unit) wxyz quaternions."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(quats.shape[:-1] + (3, 3))


def project_surfels(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 2]
    opacities: Tensor,  # [N]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    near: float,
    far: float,
    convention: str = "projected",
) -> Projection:
    """Project surfels into every camera (see the module docstring for conventions).

    Surfels whose centre depth is outside (near, far), whose opacity is below
    1/255, or whose footprint misses the image are culled: empty bbox, radius 0.
    """
    gsplat = convention == "gsplat"
    R_cw = viewmats[:, None, :3, :3]  # [C, 1, 3, 3]
    t_cw = viewmats[:, None, :3, 3]  # [C, 1, 3]
    K = Ks[:, None]  # [C, 1, 3, 3]
    mean_c = (R_cw @ means[None, :, :, None])[..., 0] + t_cw  # [C, N, 3]
    R_c = R_cw @ quat_to_rotmat(quats)[None]  # [C, N, 3, 3]
    t_u = R_c[..., 0] * scales[None, :, 0:1]  # [C, N, 3]
    t_v = R_c[..., 1] * scales[None, :, 1:2]
    Mu = (K @ t_u[..., None])[..., 0]
    Mv = (K @ t_v[..., None])[..., 0]
    Mw = (K @ mean_c[..., None])[..., 0]
    depths = mean_c[..., 2]
    # Dividing by z is safe to differentiate only where z > near; culled
    # surfels get a dummy depth so their (unused) entries stay finite.
    safe_z = torch.where(depths > near, depths, torch.ones_like(depths))
    means2d = Mw[..., :2] / safe_z[..., None]
    if gsplat:
        # Centre of the conic bounding the unit circle's image, from Mw = K mu_c
        # itself (not via means2d): its gradient skips the proxy, as in gsplat.
        rows = torch.stack([Mu, Mv, Mw], dim=-1)  # [C, N, 3 (x, y, z), 3 (u, v, w)]
        sig = rows.new_tensor([1.0, 1.0, -1.0])
        c = rows[..., 2, :]  # [C, N, 3]
        c22 = (c * sig * c).sum(-1)  # [C, N]
        has_centre = c22 != 0
        safe_c22 = torch.where(has_centre, c22, torch.ones_like(c22))
        cross = (rows[..., :2, :] * (sig * c)[..., None, :]).sum(-1)  # [C, N, 2]
        centres2d = torch.where(has_centre[..., None], cross / safe_c22[..., None], means2d)
    else:
        has_centre = torch.ones_like(depths, dtype=torch.bool)
        centres2d = means2d
    normal = R_c[..., 2]
    # The normal faces the camera: it must point against the viewing ray.
    towards = (normal * mean_c).sum(-1, keepdim=True)  # [C, N, 1]
    flip = towards >= 0 if gsplat else towards > 0
    normals = normal * torch.where(flip, -1.0, 1.0).to(normal)
    with torch.no_grad():
        bbox, radii = _footprint_bbox(
            Mu, Mv, means2d, centres2d, depths, opacities, width, height, near, far, has_centre,
        )
    return Projection(Mu, Mv, means2d, centres2d, depths, normals, bbox, radii)


def _footprint_bbox(
    Mu: Tensor,  # [C, N, 3]
    Mv: Tensor,  # [C, N, 3]
    means2d: Tensor,  # [C, N, 2]
    centres2d: Tensor,  # [C, N, 2]
    depths: Tensor,  # [C, N]
    opacities: Tensor,  # [N]
    width: int,
    height: int,
    near: float,
    far: float,
    has_centre: Tensor,  # [C, N] bool
) -> tuple[Tensor, Tensor]:
    """Pixel ranges covering every pixel where a surfel's alpha can reach 1/255.

    alpha >= 1/255 needs rho <= r2 = 2 ln(255 o). The rho3d part of the
    footprint is the image of the disk u^2 + v^2 <= r2, a conic whose bounding
    box comes from its dual conic ``H diag(r2, r2, -1) H^T`` with ``H = K WH``
    (the same construction as 2DGS/gsplat's AABB, which uses a fixed cutoff
    instead of the opacity-aware one). When the disk reaches the camera plane the
    image is unbounded and the whole image is used. The rho2d part is the disk
    of radius sqrt(r2 / 2) around the filter centre. Computed in float64.
    """
    Mu, Mv, m2, z = Mu.double(), Mv.double(), means2d.double(), depths.double()
    f2 = centres2d.double()
    o = opacities.double()[None].expand_as(z)
    r2 = 2.0 * torch.log(torch.clamp(255.0 * o, min=1e-30))  # [C, N]
    Mw = torch.cat([m2 * z[..., None], z[..., None]], dim=-1)
    rows = torch.stack([Mu, Mv, Mw], dim=-1)  # [C, N, 3(x,y,z row), 3(u,v,w)]
    a, b, c = rows[..., 0, :], rows[..., 1, :], rows[..., 2, :]
    dual = torch.stack([r2, r2, -torch.ones_like(r2)], dim=-1)

    def cstar(p: Tensor, q: Tensor) -> Tensor:
        return (p * dual * q).sum(-1)

    c22 = cstar(c, c)
    cx = cstar(a, c) / c22
    cy = cstar(b, c) / c22
    hx = torch.sqrt(torch.clamp(cx * cx - cstar(a, a) / c22, min=0.0))
    hy = torch.sqrt(torch.clamp(cy * cy - cstar(b, b) / c22, min=0.0))
    bounded = (c22 < 0) & torch.isfinite(cx + cy + hx + hy)
    full = torch.zeros_like(cx)
    x0 = torch.where(bounded, cx - hx, full)
    x1 = torch.where(bounded, cx + hx, full + width)
    y0 = torch.where(bounded, cy - hy, full)
    y1 = torch.where(bounded, cy + hy, full + height)
    rf = torch.sqrt(torch.clamp(r2 / 2.0, min=0.0))
    x0 = torch.minimum(x0, f2[..., 0] - rf) - BBOX_PAD
    x1 = torch.maximum(x1, f2[..., 0] + rf) + BBOX_PAD
    y0 = torch.minimum(y0, f2[..., 1] - rf) - BBOX_PAD
    y1 = torch.maximum(y1, f2[..., 1] + rf) + BBOX_PAD
    # Pixel x's centre is x + 0.5: keep the x whose centre lies in [x0, x1].
    big = float(max(width, height) + 1)
    x_lo = torch.ceil(torch.clamp(x0 - 0.5, -1.0, big)).clamp(0, width)
    x_hi = (torch.floor(torch.clamp(x1 - 0.5, -1.0, big)) + 1).clamp(0, width)
    y_lo = torch.ceil(torch.clamp(y0 - 0.5, -1.0, big)).clamp(0, height)
    y_hi = (torch.floor(torch.clamp(y1 - 0.5, -1.0, big)) + 1).clamp(0, height)
    visible = (z > near) & (z < far) & (r2 > 0) & has_centre & (x_lo < x_hi) & (y_lo < y_hi)
    bbox = torch.stack([x_lo, x_hi, y_lo, y_hi], dim=-1)
    bbox = torch.where(visible[..., None], bbox, torch.zeros_like(bbox)).to(torch.int32)
    reach = torch.stack([x1 - m2[..., 0], m2[..., 0] - x0, y1 - m2[..., 1], m2[..., 1] - y0], -1)
    reach = torch.clamp(reach.amax(-1), 0.0, float(math.hypot(width, height)))
    radii = torch.where(visible, torch.ceil(reach), torch.zeros_like(reach)).to(torch.int32)
    return bbox, radii
