"""One exception hierarchy for the whole project.

Every error names what was wrong where: the file, topic or field, and the
offending value, so a user can fix the input without reading a traceback.
"""
from __future__ import annotations


class DytactError(Exception):
    """Root of every error DyTact raises on purpose."""


class ConfigError(DytactError, ValueError):
    """A configuration value or command-line option is out of range."""


class CalibrationError(DytactError, ValueError):
    """A camera's intrinsics or extrinsics are invalid."""


class HandModelError(DytactError, ValueError):
    """A hand model file or hand parameters are invalid."""


class CaptureError(DytactError, ValueError):
    """A capture (in memory or on disk) is missing data or is inconsistent."""


class RenderError(DytactError, ValueError):
    """Rasterizer inputs have the wrong shape, dtype or device."""


class KernelUnavailable(DytactError, RuntimeError):
    """A requested rasterizer backend cannot run here (no CUDA, no gsplat...)."""


class FitError(DytactError, RuntimeError):
    """Fitting cannot proceed (bad checkpoint, diverged optimisation...)."""


class BagError(DytactError, ValueError):
    """An MCAP bag is unreadable or carries data that breaks the topic contract."""


class SyncError(DytactError, ValueError):
    """Time synchronisation was configured or fed inconsistently."""


class CaptureWarning(UserWarning):
    """Capture data was converted on load (a PNG in another form); the message names the file."""
