"""CUDA backend: gsplat's ``rasterization_2dgs``, mapped onto ``RenderOutput``.

gsplat is optional. It is imported only when this backend is used, and its
absence (or a missing GPU) raises ``KernelUnavailable`` with what to install.

Where gsplat differs from the CPU backends (documented, not hidden):
- depths are those of the surfel centres (gsplat composites the centre depth
  as an extra channel), not the ray-splat intersection depths;
- alpha is clamped at 0.999 instead of 0.99, and its screen-space filter is
  gsplat's;
- the densification proxy is gsplat's ``meta["gradient_2dgs"]`` tensor, whose
  ``.grad`` after backward plays the role of ``means2d.grad``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from dytact_core.errors import KernelUnavailable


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
    from dytact_core.render import RenderOutput

    if not torch.cuda.is_available():
        raise KernelUnavailable("backend 'gsplat' needs CUDA, and torch.cuda is not available here")
    if means.device.type != "cuda":
        raise KernelUnavailable(f"backend 'gsplat' needs CUDA tensors; got device {means.device}")
    try:
        from gsplat import rasterization_2dgs
    except ImportError:
        raise KernelUnavailable("backend 'gsplat' needs the gsplat package: pip install gsplat") from None
    D = colors.shape[1]
    # gsplat takes three scales; the third (along the normal) is unused by 2DGS.
    scales3 = torch.cat([scales, torch.ones_like(scales[:, :1])], dim=1)
    render, alphas, normals, _, distortion, median, meta = rasterization_2dgs(
        means, quats, scales3, opacities, colors, viewmats, Ks, width, height,
        near_plane=near, far_plane=far, render_mode="RGB+ED", distloss=True,
    )
    # gsplat rotates its normal maps to the world with the first camera's
    # rotation; undo that to return camera-frame normals like the CPU backends.
    normals = normals @ viewmats[0, :3, :3].T
    radii = meta["radii"]
    if radii.ndim == 3:  # newer gsplat returns per-axis radii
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
