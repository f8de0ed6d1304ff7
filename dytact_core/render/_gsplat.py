"""CUDA backend: gsplat's ``rasterization_2dgs``, mapped onto ``RenderOutput``.

gsplat is optional. It is imported only when this backend is used, and its
absence (or a missing GPU) raises ``KernelUnavailable`` with what to install.
``rasterize_gsplat`` checks the device and imports gsplat; ``render_with``
is the mapping alone (arguments in, ``RenderOutput`` out), so the tests run it
on CPU with gsplat's PyTorch reference standing in for the CUDA kernels.

The CPU backends compute the same function with ``convention="gsplat"``
(tests/test_gsplat_parity.py checks it against gsplat's reference):
- the screen-space filter is centred on gsplat's ``means2d``, the centre of
  the conic bounding the unit circle's image, not the projected centre;
- depths are the surfel centres' (gsplat composites the centre depth as an
  extra colour channel), not the ray-splat intersection depths, and the
  distortion is gsplat's (metres, not 2DGS's squared NDC depths);
- alpha is clamped at 0.999 instead of 0.99;
- normals are flipped to face the camera where n . mu_c >= 0 (not > 0);
  gsplat returns them in the world frame, each camera's with its own rotation,
  and they are rotated back here;
- the densification proxy is gsplat's ``meta["gradient_2dgs"]`` tensor, whose
  ``.grad`` after backward plays the role of ``means2d.grad``: the gradient at
  fixed depth and tangent axes, without the filter centre's share.
What stays different: gsplat evaluates a surfel only on the 16 x 16 tiles its
box (3.33 times the unit circle's half extent, at least 1 pixel) touches, and
culls it when that box misses the image, while the CPU backends use the exact
footprint where alpha >= 1/255. For tiny or strongly foreshortened surfels
gsplat can therefore drop a faint fringe (alpha of a few 1/255) that
depends on where the tile edges fall; the CPU backends keep it, as a
rasterizer without tiles would. gsplat also ignores K's skew entry.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from dytact_core.errors import KernelUnavailable
from dytact_core.render._output import RenderOutput


def gsplat_available() -> bool:
    """True when CUDA is usable and gsplat is installed."""
    if not torch.cuda.is_available():
        return False
    import importlib.util

    return importlib.util.find_spec("gsplat") is not None


def rasterize_gsplat(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 2]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    background: Tensor,  # [C, D]
    near: float,
    far: float,
):
    """Render with gsplat on CUDA; same arguments and result as ``rasterize``."""
    if not torch.cuda.is_available():
        raise KernelUnavailable("backend 'gsplat' needs CUDA, and torch.cuda is not available here")
    if means.device.type != "cuda":
        raise KernelUnavailable(f"backend 'gsplat' needs CUDA tensors; got device {means.device}")
    try:
        from gsplat import rasterization_2dgs
    except ImportError:
        raise KernelUnavailable("backend 'gsplat' needs the gsplat package: pip install gsplat") from None
    return render_with(
        rasterization_2dgs, means, quats, scales, opacities, colors, viewmats, Ks, width, height,
        background, near, far,
    )


def render_with(
    rasterization_2dgs: Callable,
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 2]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    background: Tensor,  # [C, D]
    near: float,
    far: float,
):
    """Call a function with gsplat 1.5's ``rasterization_2dgs`` signature; return ``RenderOutput``."""
    C, D = viewmats.shape[0], colors.shape[1]
    # gsplat takes three scales; the third (along the normal) is unused by 2DGS.
    scales3 = torch.cat([scales, torch.ones_like(scales[:, :1])], dim=1)
    # With a depth channel, gsplat concatenates it to the colours per camera,
    # so they must be [C, N, D] (an [N, D] tensor fails in torch.cat).
    colors_c = colors[None].expand(C, -1, -1)
    render, alphas, normals, _, distortion, median, meta = rasterization_2dgs(
        means, quats, scales3, opacities, colors_c, viewmats, Ks, width, height,
        near_plane=near, far_plane=far, render_mode="RGB+ED", distloss=True,
    )
    # gsplat rotates camera c's normal map to the world with inv(viewmats[c]);
    # rotate it back (n_c = R_cw n_w) to return camera-frame normals.
    normals = torch.einsum("cij,chwj->chwi", viewmats[:, :3, :3], normals)
    radii = meta["radii"]
    if radii.ndim == 3:  # gsplat >= 1.5 returns per-axis radii
        radii = radii.amax(dim=-1)
    return RenderOutput(
        colors=render[..., :D] + (1.0 - alphas) * background[:, None, None, :],
        alphas=alphas,
        depth_expected=render[..., D:D + 1],
        depth_median=median,
        normals=normals,
        distortion=distortion,
        radii=radii.to(torch.int32),
        means2d=meta.get("gradient_2dgs", meta["means2d"]),
    )
