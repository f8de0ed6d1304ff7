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
- ``frame_psnr``: the same per frame, the per-frame residual: a frame whose
  object (or hand) pose went astray renders worse than its neighbours;
- ``hand_offset_mm``: per hand, the mean distance (mm) between the
  corrected hand mesh and the tracked one over those frames;
- ``foreground``: what told the fit the foreground from the background
  (:attr:`dytact_core.fit.FitData.foreground`);
- ``warnings``: one sentence per check that failed.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from dytact_core.fit.config import FitConfig
from dytact_core.fit.data import FitData
from dytact_core.fit.model import DyTactModel
from dytact_core.fit.views import render_views
from dytact_core.fit.window import _psnr

# Below this training-view PSNR the model does not explain what its cameras saw:
# a clean fit reaches 30-40 dB on its own views, one whose surfels spread over an
# unmodelled background about 7 dB.
MIN_TRAINING_PSNR = 20.0
# A frame this far (dB) below the median frame renders what its cameras saw much worse than
# the others: a lost object track (a pose centimetres off) costs several dB in its frames.
MAX_FRAME_PSNR_DROP = 3.0
# The tracker is off by millimetres (5-8 mm mean vertex error on the synthetic
# captures); a correction of centimetres means the fit followed something else.
MAX_HAND_OFFSET_MM = 15.0


@torch.no_grad()
def frame_errors(model: DyTactModel, data: FitData, frames: Sequence[int], config: FitConfig) -> list[float]:
    """Per frame of `frames`, the mean squared error of the model's renders against `data`'s
    targets over every training camera."""
    out = []
    for j in frames:
        render = render_views(model, j, data.viewmats, data.Ks, data.width, data.height, config.background,
                              config.backend, config.convention, data.backgrounds,
                              model.camera_gains(torch.arange(data.viewmats.shape[0])))
        out.append(float(((render - data.images[j].to(render)) ** 2).mean()))
    return out


def training_psnr(model: DyTactModel, data: FitData, frames: Sequence[int], config: FitConfig) -> float:
    """PSNR (dB) of the model's renders of `frames` against `data`'s targets, all cameras pooled."""
    errors = frame_errors(model, data, frames, config)
    return _psnr(float(np.mean(errors)) if errors else 0.0)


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
    errors = frame_errors(model, data, frames, config)
    psnr = _psnr(float(np.mean(errors)) if errors else 0.0)
    per_frame = [_psnr(e) for e in errors]
    offsets = hand_offsets_mm(model, frames)
    warnings = []
    if data.foreground == "none":
        warnings.append("the fit ran without foreground information (no masks, no background plates, "
                        "background_model 'solid'): its contacts can be far worse than the tracked mesh's; "
                        "give masks or plates, or set background_model=images")
    elif data.foreground == "frames":
        warnings.append("the fit ran without foreground information (no masks, no background plates): the "
                        "background was estimated from the frames, and an object that stays still in most "
                        "frames becomes part of it; its contacts can be worse than the tracked mesh's (on a "
                        "cylinder grasp the object was lost); give masks or plates")
    if psnr < MIN_TRAINING_PSNR:
        warnings.append(f"training-view PSNR is {psnr:.1f} dB (below {MIN_TRAINING_PSNR:.0f}): the fit does not "
                        "explain its own images, and its contacts may be worse than the tracked mesh's")
    if len(per_frame) >= 3:
        median = float(np.median(per_frame))
        bad = [j for j, p in zip(frames, per_frame) if p < median - MAX_FRAME_PSNR_DROP]
        if bad:
            warnings.append(f"frames {bad} render more than {MAX_FRAME_PSNR_DROP:.0f} dB worse than the median frame "
                            f"({median:.1f} dB): the object's or a hand's pose there may have gone astray")
    for side, mm in offsets.items():
        if mm > MAX_HAND_OFFSET_MM:
            warnings.append(f"the corrected {side} hand lies {mm:.1f} mm (mean) from the tracked one (above "
                            f"{MAX_HAND_OFFSET_MM:.0f}): the fit moved it far from the tracker")
    return {"training_psnr": psnr, "frame_psnr": per_frame, "hand_offset_mm": offsets,
            "foreground": data.foreground,
            "background": data.background_source, "frames": [frames[0], frames[-1]] if frames else [],
            "warnings": warnings}


__all__ = ["MAX_FRAME_PSNR_DROP", "MAX_HAND_OFFSET_MM", "MIN_TRAINING_PSNR", "fit_health", "frame_errors",
           "hand_offsets_mm", "training_psnr"]
