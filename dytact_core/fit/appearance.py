"""What each training camera adds to the scene's render, estimated in closed
form from the model between steps: the background behind the scene (for a fit
with neither masks nor plates) and the camera's colour gain."""
from __future__ import annotations

import numpy as np
import torch

from dytact_core.fit.background import footprint_backgrounds
from dytact_core.fit.data import FitData, _resize
from dytact_core.fit.state import FitState
from dytact_core.fit.views import _render_training_views


@torch.no_grad()
def refresh_backgrounds(state: FitState, data: FitData, stop: int) -> None:
    """Estimate the backgrounds again outside the model's footprint in frames [0, stop)
    (:func:`~dytact_core.fit.background.footprint_backgrounds`), in place in `data`
    and its coarse level. Only a fit with neither masks nor plates does this
    (FitConfig.background_margin > 0): with them, the background is known."""
    cfg = state.config
    if data.masks is not None or data.background_source != "frames" or cfg.background_margin <= 0:
        return
    feet = [_render_training_views(state, data, j).alphas[..., 0].cpu().numpy() > 0.5 for j in range(stop)]
    est = footprint_backgrounds(data.images[:stop].numpy(), np.stack(feet), cfg.background_margin,
                                data.backgrounds.numpy())
    data.backgrounds = torch.from_numpy(est.images)
    if data.coarse is not None and data.coarse.backgrounds is not None:
        c = data.coarse
        data.coarse.backgrounds = torch.from_numpy(np.stack([_resize(b, c.width, c.height) for b in est.images]))


# Pixels a render covers at least this solidly (alpha) measure a camera's gain.
GAIN_MIN_ALPHA = 0.9


@torch.no_grad()
def estimate_camera_gains(state: FitState, data: FitData, stop: int) -> None:
    """Set each training camera's colour gain (FitConfig.camera_gains) to the least-squares
    ratio of its images to the model's renders, per channel, over the pixels of frames
    [0, stop) that the render covers solidly (alpha >= GAIN_MIN_ALPHA); the gains'
    geometric mean is then 1 (:meth:`DyTactModel.camera_gains`).

    A gain learnt by gradient steps, one camera per step, wandered: on cameras
    that agree it cost the benchmark mug 0.84 dB of held-out PSNR. Estimated in
    closed form from every frame, it does not wander.
    """
    model = state.model
    if model.log_gains is None:
        return
    C = data.viewmats.shape[0]
    num = torch.zeros(C, 3, dtype=torch.float64)
    den = torch.zeros(C, 3, dtype=torch.float64)
    for j in range(stop):
        out = _render_training_views(state, data, j)
        solid = (out.alphas >= GAIN_MIN_ALPHA).double()  # [C, H, W, 1]
        render = out.colors.double() * solid
        num += (render * data.images[j].double()).sum(dim=(1, 2))
        den += (render * render).sum(dim=(1, 2))
    ok = den > 0
    gains = torch.where(ok, num / den.clamp_min(1e-12), torch.ones_like(num)).clamp(0.25, 4.0)
    model.log_gains.copy_(gains.log().to(model.log_gains))
