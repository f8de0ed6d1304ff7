"""Fitting the DyTact model to a capture, window by window.

The names below load on first use (PEP 562), not when the package is
imported: ``dytact --help`` imports ``dytact_core.fit.cli`` to build its
parser, and the modules here import torch, which takes seconds to load.
"""
from __future__ import annotations

import importlib

# Each public name -> the submodule that defines it.
_EXPORTS = {
    "PRESETS": "config",
    "DensityConfig": "config",
    "FitConfig": "config",
    "LearningRates": "config",
    "apply_overrides": "config",
    "preset": "config",
    "DyTactModel": "model",
    "Group": "model",
    "Scene": "model",
    "FitData": "data",
    "FitState": "state",
    "init_state": "state",
    "fit_window": "window",
    "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "render_views": "views",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
