"""DyTact core: dynamic hand-object contact from multi-view video.

Plain PyTorch/numpy; never imports rclpy (the ROS layer is `dytact_nodes`).
Units are metres and seconds; time stamps are integer nanoseconds.
Shape letters used throughout: N surfels, F faces, V vertices, C cameras,
T frames, H, W image size, P contact points, B batch.
"""
from __future__ import annotations

from dytact_core.errors import (
    BagError,
    CalibrationError,
    CaptureError,
    ConfigError,
    DytactError,
    FitError,
    HandModelError,
    KernelUnavailable,
    RenderError,
    SyncError,
)

__version__ = "0.1.0"

__all__ = [
    "BagError",
    "CalibrationError",
    "CaptureError",
    "ConfigError",
    "DytactError",
    "FitError",
    "HandModelError",
    "KernelUnavailable",
    "RenderError",
    "SyncError",
    "__version__",
]
