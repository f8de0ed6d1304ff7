"""Fitting the DyTact model to a capture, window by window."""
from __future__ import annotations

from dytact_core.fit.config import PRESETS, DensityConfig, FitConfig, LearningRates, apply_overrides, preset
from dytact_core.fit.model import DyTactModel, Group, Scene
from dytact_core.fit.window import (
    FitData,
    FitState,
    fit_window,
    init_state,
    load_checkpoint,
    render_views,
    save_checkpoint,
)

__all__ = [
    "PRESETS",
    "DensityConfig",
    "DyTactModel",
    "FitConfig",
    "FitData",
    "FitState",
    "Group",
    "LearningRates",
    "Scene",
    "apply_overrides",
    "fit_window",
    "init_state",
    "load_checkpoint",
    "preset",
    "render_views",
    "save_checkpoint",
]
