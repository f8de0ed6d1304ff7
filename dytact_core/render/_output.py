"""The maps ``rasterize`` returns, in a module of their own: the gsplat backend
builds them itself, and so need not import the package that imports it."""
from __future__ import annotations

from typing import NamedTuple

from torch import Tensor


class RenderOutput(NamedTuple):
    """What ``rasterize`` returns.

    Attributes
    ----------
    colors : [C, H, W, D] composited colour plus ``T * background``.
    alphas : [C, H, W, 1] accumulated opacity 1 - T.
    depth_expected : [C, H, W, 1] sum_i w_i z_i / max(alpha, 1e-10), z_i camera
        z in metres: the ray-splat intersection depth, or the centre depth with
        convention "gsplat" (see ``_torch``).
    depth_median : [C, H, W, 1] depth of the last contributor while T > 0.5, 0 if none.
    normals : [C, H, W, 3] sum_i w_i n_i in the CAMERA frame (OpenCV axes), each
        n_i a unit normal facing the camera; not renormalised. Use
        ``normals_to_world`` for the world frame.
    distortion : [C, H, W, 1] depth distortion, 2DGS's or gsplat's by convention
        (see ``_torch``).
    radii : [C, N] int32 screen radius in pixels; 0 where culled (not visible).
    means2d : [C, N, 2] projected surfel centres in pixels. After ``backward``
        its ``.grad`` holds the densification proxy: the gradient of the loss
        with respect to the projected centre at fixed depth and tangent axes,
        summed over pixels (2DGS's ``means2D`` gradient). None when nothing
        requires grad (and with the gsplat backend, where gsplat's
        ``meta["gradient_2dgs"]`` plays that role and is returned instead).
    """

    colors: Tensor
    alphas: Tensor
    depth_expected: Tensor
    depth_median: Tensor
    normals: Tensor
    distortion: Tensor
    radii: Tensor
    means2d: Tensor
