"""Whether a fit can be trusted: the checks a user sees next to its contacts.

A fit whose renders do not explain its own training images, or whose
corrected hand has wandered far from the tracker it started from, gives
contacts that can be worse than the tracked mesh's, and a fit that ran
without any foreground information (no masks, no background plates, the
background not modelled) is known to lose most of its contacts. None of
that is visible in the contacts themselves, so :func:`fit_health` measures
it and says so in plain words:

- ``training_psnr``: PSNR (dB) of the fitted model's renders, composited as
  the fit composites them, against the fit's own targets, over every
  training camera of the frames checked;
- ``hand_offset_mm``: per hand, the mean distance (mm) between the
  corrected hand mesh and the tracked one over those frames;
- ``foreground``: what told the fit the foreground from the background
  (:attr:`dytact_core.fit.FitData.foreground`);
- ``warnings``: one sentence per check that failed.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from dytact_core.fit.config import FitConfig
from dytact_core.fit.model import DyTactModel
from dytact_core.fit.window import FitData, render_views

# Below this training-view PSNR the model does not explain what its cameras saw:
# a clean fit reaches 30-40 dB on its own views, one whose surfels spread over an
# unmodelled background about 7 dB.
MIN_TRAINING_PSNR = 20.0
# The tracker is off by millimetres (5-8 mm mean vertex error on the synthetic
# captures); a correction of centimetres means the fit followed something else.
MAX_HAND_OFFSET_MM = 15.0


@torch.no_grad()
def training_psnr(model: DyTactModel, data: FitData, frames: Sequence[int], config: FitConfig) -> float:
    """PSNR (dB) of the model's renders of `frames` against `data`'s targets, all cameras pooled."""
    se, n = 0.0, 0
    for j in frames:
        render = render_views(model, j, data.viewmats, data.Ks, data.width, data.height, config.background,
                              config.backend, config.convention, data.backgrounds)
        target = data.images[j].to(render)
        se += float(((render - target) ** 2).sum())
        n += target.numel()
    mse = se / max(n, 1)
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)


@torch.no_grad()
def hand_offsets_mm(model: DyTactModel, frames: Sequence[int]) -> dict[str, float]:
    """side -> mean distance (mm) from the corrected hand mesh to the tracked one over `frames`."""
    out = {}
    for side in model.sides:
        tracked = getattr(model, f"vertices_{side}")  # [T, V, 3], the tracked meshes
        dists = [float((model.hand_vertices(side, j) - tracked[j]).double().norm(dim=-1).mean()) for j in frames]
        out[side] = 1e3 * float(np.mean(dists)) if dists else 0.0
    return out


def fit_health(model: DyTactModel, data: FitData, frames: Sequence[int], config: FitConfig) -> dict:
    """The checks of the module docstring over `frames`, as a JSON-ready dict."""
    frames = list(frames)
    psnr = training_psnr(model, data, frames, config)
    offsets = hand_offsets_mm(model, frames)
    warnings = []
    if data.foreground == "none":
        warnings.append("the fit ran without foreground information (no masks, no background plates, "
                        "background_model 'solid'): its contacts can be far worse than the tracked mesh's; "
                        "give masks or plates, or set background_model=images")
    if psnr < MIN_TRAINING_PSNR:
        warnings.append(f"training-view PSNR is {psnr:.1f} dB (below {MIN_TRAINING_PSNR:.0f}): the fit does not "
                        "explain its own images, and its contacts may be worse than the tracked mesh's")
    for side, mm in offsets.items():
        if mm > MAX_HAND_OFFSET_MM:
            warnings.append(f"the corrected {side} hand lies {mm:.1f} mm (mean) from the tracked one (above "
                            f"{MAX_HAND_OFFSET_MM:.0f}): the fit moved it far from the tracker")
    return {"training_psnr": psnr, "hand_offset_mm": offsets, "foreground": data.foreground,
            "background": data.background_source, "frames": [frames[0], frames[-1]] if frames else [],
            "warnings": warnings}


__all__ = ["MAX_HAND_OFFSET_MM", "MIN_TRAINING_PSNR", "fit_health", "hand_offsets_mm", "training_psnr"]
