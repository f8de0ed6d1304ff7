"""Differentiable 2D Gaussian surfel (2DGS) rasterization.

``rasterize`` is the one public entry point. It checks its inputs, projects
the surfels into every camera (``_project``, plain PyTorch), composites them
per pixel with the chosen backend and assembles the maps:

- ``"torch"``: ``_torch._rasterize_torch``, the readable dense reference;
- ``"cpu"``: ``_cpu``, a tiled numba kernel with an explicit backward pass
  (with convention "projected" and cameras without gradient, the projection
  too runs there, fused, ``_cpu.project_cpu``; ``_project`` is its reference);
- ``"gsplat"``: ``gsplat.rasterization_2dgs`` on CUDA (``_gsplat``);
- ``"auto"``: gsplat for CUDA tensors when it is installed, else the CPU kernel.

``convention`` picks the rendering function. ``"gsplat"`` is exactly what
gsplat's ``rasterization_2dgs`` computes (filter centre, alpha clamp, centre
depth, distortion); ``"projected"`` is this project's original function: the
screen-space filter around the projected centre K mu / z, alpha clamped at
0.99, ray-splat intersection depths and 2DGS's distortion. The CPU backends
compute either and default to ``DEFAULT_CONVENTION``; the gsplat backend only
``"gsplat"``. The module docstrings of ``_project`` and ``_torch`` give the
exact formulas and every difference.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from dytact_core.errors import KernelUnavailable, RenderError
from dytact_core.render._output import RenderOutput
from dytact_core.render._project import CONVENTIONS, Projection, project_surfels
from dytact_core.render._torch import RasterMaps, _rasterize_torch

__all__ = ["rasterize", "RenderOutput", "normals_to_world", "BACKENDS", "CONVENTIONS", "DEFAULT_CONVENTION"]

BACKENDS = ("auto", "torch", "cpu", "gsplat")
# What the CPU backends compute when no convention is given.
DEFAULT_CONVENTION = "projected"


def normals_to_world(
    normals: Tensor,  # [C, H, W, 3] camera frame
    viewmats: Tensor,  # [C, 4, 4] world-to-camera
) -> Tensor:  # [C, H, W, 3]
    """Rotate camera-frame normal maps into the world frame (n_w = R_cw^T n_c)."""
    if normals.ndim != 4 or normals.shape[-1] != 3:
        raise RenderError(f"normals: shape {tuple(normals.shape)}, expected [C, H, W, 3]")
    if viewmats.shape != (normals.shape[0], 4, 4):
        raise RenderError(
            f"viewmats: shape {tuple(viewmats.shape)}, expected [{normals.shape[0]}, 4, 4]"
        )
    return torch.einsum("cji,chwj->chwi", viewmats[:, :3, :3], normals)


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz, any norm > 0
    scales: Tensor,  # [N, 2]
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D]
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    background: Tensor | None = None,  # [D] or [C, D]
    near: float = 0.01,
    far: float = 100.0,
    backend: str = "auto",
    convention: str | None = None,
) -> RenderOutput:
    """Render N surfels into C cameras of size height x width.

    Parameters
    ----------
    means : [N, 3] world-space centres (metres).
    quats : [N, 4] wxyz rotations; the surfel normal is the rotated z axis.
    scales : [N, 2] standard deviations along the two tangent axes (metres).
    opacities : [N] in [0, 1].
    colors : [N, D] any number of channels.
    viewmats : [C, 4, 4] world-to-camera (OpenCV: x right, y down, z forward).
    Ks : [C, 3, 3] pinhole intrinsics; pixel centres at integer + 0.5.
    width, height : image size in pixels.
    background : [D] or [C, D] colour added with weight T; black if None.
    near, far : surfels whose centre depth is outside (near, far) are culled;
        they also set the depth mapping of the distortion term.
    backend : one of ``BACKENDS``.
    convention : one of ``CONVENTIONS`` (see the module docstring); None gives
        ``DEFAULT_CONVENTION`` on the CPU backends and "gsplat" on gsplat's.

    Returns
    -------
    RenderOutput, see its docstring.

    Raises
    ------
    RenderError on wrong shapes, dtypes, devices or values (the message shows them);
    KernelUnavailable when the requested backend cannot run here.
    """
    bg = _check_inputs(
        means, quats, scales, opacities, colors, viewmats, Ks, width, height, background,
        near, far, backend, convention,
    )
    if backend == "auto":
        backend = _auto_backend(means)
    if backend == "gsplat":
        if convention not in (None, "gsplat"):
            raise KernelUnavailable(
                f"backend 'gsplat' computes convention 'gsplat' only, not {convention!r}"
            )
        from dytact_core.render._gsplat import rasterize_gsplat

        return rasterize_gsplat(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height, bg, near, far
        )
    if means.device.type != "cpu":
        raise KernelUnavailable(
            f"backend {backend!r} runs on CPU tensors; got device {means.device}"
        )
    convention = convention or DEFAULT_CONVENTION
    if (backend == "cpu" and convention == "projected" and means.shape[0]
            and not (viewmats.requires_grad or Ks.requires_grad)):
        # The same projection on the numba kernels, forward and backward fused.
        from dytact_core.render._cpu import project_cpu

        proj = project_cpu(means, quats, scales, opacities, viewmats, Ks, width, height, near, far)
    else:
        proj = project_surfels(
            means, quats, scales, opacities, viewmats, Ks, width, height, near, far, convention
        )
    if proj.means2d.requires_grad:
        proj.means2d.retain_grad()
    C, N = proj.depths.shape
    if N == 0:
        maps = _empty_maps(C, height, width, colors)
    elif backend == "torch":
        maps = _rasterize_torch(proj, opacities, colors, width, height, near, far, convention=convention)
    else:
        from dytact_core.render._cpu import rasterize_cpu

        maps = rasterize_cpu(proj, opacities, colors, width, height, near, far, convention)
    return _assemble(maps, proj, bg, colors.shape[1])


def _auto_backend(means: Tensor) -> str:
    if means.device.type == "cuda":
        from dytact_core.render._gsplat import gsplat_available

        if gsplat_available():
            return "gsplat"
        raise KernelUnavailable(
            "backend 'auto' got CUDA tensors but gsplat is not importable: "
            "pip install gsplat, or move the tensors to the CPU"
        )
    return "cpu"


def _empty_maps(C: int, H: int, W: int, colors: Tensor) -> RasterMaps:
    zeros = colors.new_zeros((C, H, W))
    # Keep the (empty) inputs in the graph so backward still reaches them.
    tie = colors.sum() * 0
    return RasterMaps(
        colors.new_zeros((C, H, W, colors.shape[1] + 4)) + tie,
        zeros + 1 + tie, zeros + tie, zeros + tie,
    )


def _assemble(maps: RasterMaps, proj: Projection, bg: Tensor, D: int) -> RenderOutput:
    """Turn raw compositing maps into ``RenderOutput`` (background, alpha, normalised depth)."""
    T = maps.transmittance[..., None]  # [C, H, W, 1]
    alphas = 1.0 - T
    colors = maps.features[..., :D] + T * bg[:, None, None, :]
    depth_expected = maps.features[..., D:D + 1] / torch.clamp(alphas, min=1e-10)
    return RenderOutput(
        colors=colors,
        alphas=alphas,
        depth_expected=depth_expected,
        depth_median=maps.depth_median[..., None],
        normals=maps.features[..., D + 1:D + 4],
        distortion=maps.distortion[..., None],
        radii=proj.radii,
        means2d=proj.means2d,
    )


def _check_inputs(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, background,
    near, far, backend, convention,
) -> Tensor:
    """Validate everything ``rasterize`` takes; return the background as [C, D]."""
    if backend not in BACKENDS:
        raise RenderError(f"backend {backend!r} is not one of {BACKENDS}")
    if convention is not None and convention not in CONVENTIONS:
        raise RenderError(f"convention {convention!r} is not one of {CONVENTIONS}")
    named = {
        "means": means, "quats": quats, "scales": scales, "opacities": opacities,
        "colors": colors, "viewmats": viewmats, "Ks": Ks,
    }
    for name, value in named.items():
        if not isinstance(value, Tensor):
            raise RenderError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    if means.ndim != 2 or means.shape[1] != 3:
        raise RenderError(f"means: shape {tuple(means.shape)}, expected [N, 3]")
    N = means.shape[0]
    if colors.ndim != 2 or colors.shape[0] != N or colors.shape[1] < 1:
        raise RenderError(f"colors: shape {tuple(colors.shape)}, expected [{N}, D] with D >= 1")
    D = colors.shape[1]
    if viewmats.ndim != 3 or viewmats.shape[1:] != (4, 4) or viewmats.shape[0] < 1:
        raise RenderError(f"viewmats: shape {tuple(viewmats.shape)}, expected [C, 4, 4]")
    C = viewmats.shape[0]
    expected = {
        "quats": (N, 4), "scales": (N, 2), "opacities": (N,), "Ks": (C, 3, 3),
    }
    for name, shape in expected.items():
        if tuple(named[name].shape) != shape:
            raise RenderError(
                f"{name}: shape {tuple(named[name].shape)}, expected {list(shape)}"
            )
    dtype, device = means.dtype, means.device
    if dtype not in (torch.float32, torch.float64):
        raise RenderError(f"means: dtype {dtype}, expected float32 or float64")
    for name, value in named.items():
        if value.dtype != dtype:
            raise RenderError(f"{name}: dtype {value.dtype}, expected {dtype} like means")
        if value.device != device:
            raise RenderError(f"{name}: device {value.device}, expected {device} like means")
    for name, value in named.items():
        if not bool(torch.isfinite(value).all()):
            raise RenderError(f"{name}: has non-finite values")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise RenderError(f"{name}: expected a positive int, got {value!r}")
    if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
        raise RenderError(f"near/far: expected 0 < near < far, both finite; got {near!r}, {far!r}")
    if N and bool((quats.norm(dim=-1) == 0).any()):
        bad = int(torch.nonzero(quats.norm(dim=-1) == 0)[0, 0])
        raise RenderError(f"quats: row {bad} has zero norm")
    if N and bool(((opacities < 0) | (opacities > 1)).any()):
        bad = int(torch.nonzero((opacities < 0) | (opacities > 1))[0, 0])
        raise RenderError(f"opacities: value {float(opacities[bad])} at {bad} is outside [0, 1]")
    if background is None:
        return colors.new_zeros((C, D))
    if not isinstance(background, Tensor):
        raise RenderError(f"background: expected a torch.Tensor, got {type(background).__name__}")
    if background.dtype != dtype or background.device != device:
        raise RenderError(
            f"background: dtype {background.dtype} on {background.device}, expected {dtype} on {device}"
        )
    if tuple(background.shape) == (D,):
        return background[None].expand(C, D)
    if tuple(background.shape) == (C, D):
        return background
    raise RenderError(f"background: shape {tuple(background.shape)}, expected [{D}] or [{C}, {D}]")
