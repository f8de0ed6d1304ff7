"""Frames -> the streaming fitter -> surfel clouds, hand meshes, object poses and window diagnostics
(with each window's fit health)."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from dytact_core.errors import ConfigError

from ..msg.outputs import (
    DIAGNOSTICS,
    HAND_MESH,
    OBJECT_POSES,
    SURFELS_HAND,
    SURFELS_OBJECT,
    diagnostics_msg,
    hand_mesh_msg,
    poses_msg,
    surfel_msgs,
    window_values,
)
from .frames import FrameAssembler
from .published import Published


class FitStage:
    """Frames -> StreamingFitter -> surfel clouds per final frame and diagnostics per window.

    The fitter gets the assembler's background plates when the inputs have
    them (:attr:`FrameAssembler.backgrounds`). A window whose fit health
    (:func:`dytact_core.fit.health.fit_health`) has warnings gets a WARN
    status with the sentences after its first line.

    Parameters
    ----------
    config : FitConfig (window >= 1)
    on_window : called with a one-line progress text after each fitted window
    on_progress : called while a window fits, every `log_every` steps, with
        :func:`dytact_core.stream.progress_values` plus ``window`` (its number)
    on_warning : called with one line per health warning of a fitted window
    """

    def __init__(self, config: Any, on_window: Callable[[str], None] | None = None,
                 on_progress: Callable[[dict], None] | None = None,
                 on_warning: Callable[[str], None] | None = None) -> None:
        if config.window < 1:
            raise ConfigError(f"fit stage: window must be >= 1 for a stream, got {config.window}")
        self.config = config
        self.on_window = on_window
        self.on_progress = on_progress
        self.on_warning = on_warning
        self.fitter = None
        self.stamps: list[int] = []
        self.reported = 0
        self.frames_published = 0
        self.last_stamp = 0
        self.sequence: int | None = None  # the live rig's sequence id, into the diagnostics when set

    def add(self, frame: Any, mano: dict, assembler: FrameAssembler) -> Published:
        from dytact_core.stream import StreamingFitter

        if self.fitter is None:
            points, colors = assembler.object_points
            self.fitter = StreamingFitter(assembler.cameras, points, colors, self.config, source="stream",
                                          on_progress=self._progress if self.on_progress else None,
                                          backgrounds=assembler.backgrounds)
        self.stamps.append(int(frame.stamp_ns))
        return self._publish(self.fitter.add_frame(frame, mano), assembler)

    def finish(self, assembler: FrameAssembler) -> Published:
        if self.fitter is None:
            return Published()
        return self._publish(self.fitter.finish(), assembler)

    def cancel(self) -> None:
        """Stop a fit in progress (from another thread): the fitting call raises FitError."""
        if self.fitter is not None:
            self.fitter.cancel()

    def _progress(self, values: dict) -> None:
        self.on_progress({**values, "window": len(self.fitter.reports) + 1})

    def _publish(self, results: list, assembler: FrameAssembler) -> Published:
        import torch

        out = Published()
        for report in self.fitter.reports[self.reported:]:
            self.reported += 1
            values = window_values(report, self.reported, len(self.stamps), assembler.dropped_frames,
                                   assembler.dropped_messages)
            if self.sequence is not None:
                values["sequence"] = self.sequence
            text = (f"window {self.reported}: frames {report.start}-{report.stop - 1}, "
                    f"{report.seconds:.1f} s, loss {values['loss']}, psnr {values['psnr']}, "
                    f"training psnr {values['training_psnr']}, {report.surfels} surfels, "
                    f"{assembler.dropped_frames} frames dropped")
            if self.on_window:
                self.on_window(text)
            warnings = report.health.get("warnings", [])
            for warning in warnings:
                if self.on_warning:
                    self.on_warning(f"window {self.reported} (frames {report.start}-{report.stop - 1}): {warning}")
            message = "\n".join([text] + [f"WARNING: {w}" for w in warnings])
            out.add(DIAGNOSTICS, diagnostics_msg(values, self.stamps[report.stop - 1], message,
                                                 level=1 if assembler.dropped_frames or warnings else 0),
                    self.stamps[report.stop - 1])
        for r in results:
            model = self.fitter.state.model
            hand, obj = surfel_msgs(r.surfels, r.stamp_ns)
            out.add(SURFELS_HAND, hand, r.stamp_ns)
            out.add(SURFELS_OBJECT, obj, r.stamp_ns)
            out.add(HAND_MESH, hand_mesh_msg(r.meshes, r.stamp_ns), r.stamp_ns)
            with torch.no_grad():
                poses = np.stack([o.pose_matrix(r.index).double().numpy() for o in model.objects])
            out.add(OBJECT_POSES, poses_msg(poses, r.stamp_ns), r.stamp_ns)
            self.frames_published += 1
            self.last_stamp = r.stamp_ns
        return out
