"""Synthetic captures with exact ground truth (hands grasping objects on a camera dome).

Heavy modules (torch, the hand model) load on first use, so `dytact --help`
stays fast: ``from dytact_core.synth import SynthConfig, generate_capture``.
"""
from __future__ import annotations

from typing import Any

_LAZY = {
    "SynthConfig": "dytact_core.synth.generate",
    "generate_capture": "dytact_core.synth.generate",
    "REALISM": "dytact_core.synth.generate",
    "make_object": "dytact_core.synth.shapes",
    "OBJECT_NAMES": "dytact_core.synth.shapes",
    "render_scene": "dytact_core.synth.mesh_render",
    "rasterize_mesh": "dytact_core.synth.mesh_render",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'dytact_core.synth' has no attribute {name!r}")
