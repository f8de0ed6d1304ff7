"""Rendering a fitted model: colour images from any cameras, with the training
cameras' colour gains and backgrounds."""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from dytact_core.fit.data import FitData
from dytact_core.fit.model import DyTactModel
from dytact_core.fit.state import FitState
from dytact_core.render import rasterize


def _render_training_views(state: FitState, data: FitData, frame: int):
    """The model at `frame` from every training camera, over black (colours before any gain)."""
    cfg = state.config
    scene = state.model.scene(frame)
    return rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                     data.viewmats.to(scene.means), data.Ks.to(scene.means), data.width, data.height,
                     background=torch.zeros(3, dtype=scene.means.dtype), backend=cfg.backend,
                     convention=cfg.convention)


@torch.no_grad()
def render_views(
    model: DyTactModel,
    frame: int,
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    backend: str = "auto",
    convention: str | None = None,
    backgrounds: Tensor | None = None,  # [C, H, W, 3]
    gains: Tensor | None = None,  # [C, 3]
) -> Tensor:  # [C, H, W, 3]
    """Colour images of the fitted scene at `frame` from arbitrary cameras, clipped to [0, 1],
    over the solid `background` colour or, when given, over per-camera `backgrounds`;
    with `gains` (training cameras' colour gains, DyTactModel.camera_gains), the
    scene's colours scaled by them (none: the average camera's, for any other camera)."""
    scene = model.scene(frame)
    solid = background if backgrounds is None and gains is None else (0.0, 0.0, 0.0)
    out = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                    viewmats.to(scene.means), Ks.to(scene.means), width, height,
                    background=torch.tensor(solid, dtype=scene.means.dtype), backend=backend, convention=convention)
    colors = _apply_gains(out, gains, background, backgrounds is not None)
    if backgrounds is not None:
        colors = colors + (1.0 - out.alphas) * backgrounds.to(colors)
    return colors.clamp(0, 1)


def _apply_gains(out, gains: Tensor | None, background: Sequence[float], has_backgrounds: bool) -> Tensor:
    """A render's colours ([K, H, W, 3], made over black wherever `gains` or per-camera
    backgrounds are in play, else over the solid `background`) with the scene scaled
    by `gains` ([K, 3], or None) and, without per-camera backgrounds, the solid colour
    put back behind it, unscaled: the background is not the camera's to scale."""
    if gains is None:
        return out.colors
    colors = out.colors * gains[:, None, None, :].to(out.colors)
    if has_backgrounds:
        return colors
    return colors + (1.0 - out.alphas) * torch.tensor(background, dtype=colors.dtype, device=colors.device)
