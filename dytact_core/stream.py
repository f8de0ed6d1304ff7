"""Fitting a capture that arrives frame by frame (a live stream or a bag).

`StreamingFitter` buffers synchronized frames, fits each window as soon as
its last frame arrives (warm-started from the previous window), and hands
back the frames that no later window revisits, with their contacts and
surfels. The offline `estimate_contacts` fits the same windows with the
same calls, so a stream and an offline run give the same contacts.

    fitter = StreamingFitter(cameras, object_points, object_colors, config)
    for frame, mano in frames:                    # mano: side -> MANO params of this frame
        for result in fitter.add_frame(frame, mano):
            publish(result)
    for result in fitter.finish():                # flushes the last, partial window
        publish(result)
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import torch

from dytact_core.cameras import Camera
from dytact_core.capture import MANO_FIELDS, Capture, Frame, ManoSequence
from dytact_core.contact import AccumulatedContact, ContactAccumulator, InstantContact
from dytact_core.errors import CaptureError, ConfigError, FitError
from dytact_core.fit import FitConfig, FitState, fit_window, init_state
from dytact_core.fit.data import FitData
from dytact_core.fit.health import fit_health
from dytact_core.pipeline import model_contacts


@dataclass
class FrameResult:
    """One final frame: its contacts and its surfels.

    index : frame number in the stream (0-based); stamp_ns : capture time, ns
    contacts : side -> InstantContact
    surfels : group name ("hand_right", "object0", ...) -> arrays
        positions (N, 3), normals (N, 3), scales (N, 2), opacity (N,), rgb (N, 3) in [0, 1]
    meshes : side -> (V, 3) the hand mesh the surfels are bound to (the
        corrected pose), what the mesh readout reads contacts from
    """

    index: int
    stamp_ns: int
    contacts: dict[str, InstantContact]
    surfels: dict[str, dict[str, np.ndarray]]
    meshes: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class WindowReport:
    """What one fitted window did, for diagnostics and progress lines."""

    start: int
    stop: int
    seconds: float
    surfels: int
    history: list[dict] = field(default_factory=list)
    health: dict = field(default_factory=dict)  # dytact_core.fit.health.fit_health of the window's frames


class StreamingFitter:
    """Window-by-window fitting of frames that arrive one at a time.

    Parameters
    ----------
    cameras : the C calibrated training cameras, in the order of each frame's images
    object_points : (M, 3) object initialization points (world, first frame)
    object_colors : (M, 3) uint8 or None
    config : fitting configuration; `window` (0 is not allowed here: a stream
        has no end to wait for) and `stride` set the windows
    progress : print the fitter's progress bar to stderr
    on_progress : called every `log_every` steps of a window with a dict:
        start, stop (the window's frames), step, iterations, loss, psnr,
        surfels, seconds (in this window so far) and eta_s (seconds left in it)
    backgrounds : one background plate (H, W, 3) uint8 per camera, or None
        (``Capture.backgrounds``). Without plates, FitConfig.background_model
        "images" estimates each camera's background from the frames received
        so far, so such a stream can differ from an offline fit of the whole
        capture; with plates, or with the "solid" model, the two agree
    """

    def __init__(
        self,
        cameras: list[Camera],
        object_points: np.ndarray,
        object_colors: np.ndarray | None,
        config: FitConfig,
        progress: bool = False,
        source: str = "stream",
        on_progress: Callable[[dict], None] | None = None,
        backgrounds: list[np.ndarray] | None = None,
    ) -> None:
        if config.window < 1:
            raise ConfigError("StreamingFitter: FitConfig.window must be >= 1 for a stream (0 means 'all frames')")
        if not cameras:
            raise CaptureError(f"{source}: no cameras")
        self.cameras = list(cameras)
        self.object_points = np.asarray(object_points, dtype=np.float64)
        self.object_colors = object_colors
        self.backgrounds = backgrounds
        self.config = config
        self.progress = progress
        self.on_progress = on_progress
        self.source = source
        self.stride = config.stride or config.window
        self.frames: list[Frame] = []
        self.mano: dict[str, list[np.ndarray]] = {}
        self.state: FitState | None = None
        self.next_start = 0  # first frame of the next window
        self.emitted = 0  # frames handed out so far
        self.last_stop = 0  # end of the last fitted window
        self.accumulators: dict[str, ContactAccumulator] = {}
        self.reports: list[WindowReport] = []
        self._cancelled = threading.Event()

    # -- input -----------------------------------------------------------------
    def add_frame(self, frame: Frame, mano: Mapping[str, Mapping[str, np.ndarray]]) -> list[FrameResult]:
        """Add one synchronized frame; returns the frames that became final (often none).

        `mano` maps each hand side to its parameters of this frame:
        global_orient (3,), hand_pose (45,), betas (10,), transl (3,).
        """
        if len(frame.images) != len(self.cameras):
            raise CaptureError(f"{self.source}: frame {len(self.frames)} has {len(frame.images)} images, "
                               f"expected {len(self.cameras)} cameras")
        if self.frames and frame.stamp_ns <= self.frames[-1].stamp_ns:
            raise CaptureError(f"{self.source}: frame stamps must increase: {frame.stamp_ns} after "
                               f"{self.frames[-1].stamp_ns}")
        sides = sorted(mano)
        if self.frames and sides != sorted(self.mano):
            raise CaptureError(f"{self.source}: frame {len(self.frames)} tracks hands {sides}, "
                               f"earlier frames {sorted(self.mano)}")
        if not sides:
            raise CaptureError(f"{self.source}: frame {len(self.frames)} has no tracked hand")
        for side in sides:
            row = np.concatenate([np.asarray(mano[side][k], dtype=np.float64).reshape(-1) for k in MANO_FIELDS])
            self.mano.setdefault(side, []).append(row)
        self.frames.append(frame)
        out = []
        while len(self.frames) >= self.next_start + self.config.window:
            stop = self.next_start + self.config.window
            self._fit(self.next_start, stop)
            out += self._emit(self.next_start + self.stride)
            self.next_start += self.stride
        return out

    def finish(self) -> list[FrameResult]:
        """Fit the last, partial window (unless the last window already reached the end) and emit the rest."""
        total = len(self.frames)
        if self.emitted >= total:
            return []
        if self.last_stop < total:
            self._fit(self.next_start, total)
        return self._emit(total)

    def cancel(self) -> None:
        """Stop a fit in progress (from another thread) within `log_every` steps: it raises FitError."""
        self._cancelled.set()

    # -- results ---------------------------------------------------------------
    @property
    def accumulated(self) -> dict[str, AccumulatedContact]:
        """side -> contact accumulated over every frame emitted so far."""
        return {side: acc.result() for side, acc in self.accumulators.items()}

    def capture(self) -> Capture:
        """The frames received so far as a Capture (what the fitter sees)."""
        hands = {}
        for side, rows in self.mano.items():
            arr = np.stack(rows)
            parts = np.split(arr, np.cumsum([3, 45, 10])[:3], axis=1)
            hands[side] = ManoSequence(side, *parts)
        return Capture(cameras=self.cameras, frames=list(self.frames), hands=hands,
                       object_points=self.object_points, object_colors=self.object_colors, source=self.source,
                       backgrounds=self.backgrounds)

    # -- internals -------------------------------------------------------------
    def _fit(self, start: int, stop: int) -> None:
        capture = self.capture()
        if self.state is None:
            self.state = init_state(capture, self.config)
        data = FitData.from_capture(capture, self.config)
        t0 = time.perf_counter()
        before = len(self.state.history)
        # In slices of log_every steps (a resumed window continues exactly), so that cancel() is heard.
        while True:
            if self._cancelled.is_set():
                raise FitError(f"{self.source}: fit of frames {start}-{stop - 1} cancelled")
            self.state = fit_window(capture, (start, stop), self.state, data=data, progress=self.progress,
                                    stop_after=self.config.log_every)
            if self.on_progress is not None:
                self.on_progress(progress_values(self.state, start, stop, time.perf_counter() - t0))
            if self.state.window == (start, stop) and self.state.window_step >= self.config.iterations:
                break
        health = fit_health(self.state.model, data, range(start, stop), self.config)
        self.reports.append(WindowReport(start, stop, time.perf_counter() - t0, self.state.model.num_surfels(),
                                         self.state.history[before:], health))
        self.last_stop = stop

    def _emit(self, until: int) -> list[FrameResult]:
        until = min(until, len(self.frames))
        if until <= self.emitted:
            return []
        model = self.state.model
        stamps = np.array([f.stamp_ns for f in self.frames], dtype=np.int64)
        frames = range(self.emitted, until)
        scenes = [model.scene(j) for j in frames]  # one per frame, for the contacts and the arrays
        contacts, self.accumulators = model_contacts(model, frames, stamps, self.config.tau,
                                                     self.accumulators or None, self.config, scenes)
        out = [FrameResult(j, int(stamps[j]), c, surfel_arrays(model, j, scene), hand_meshes(model, j, scene))
               for j, c, scene in zip(frames, contacts, scenes)]
        self.emitted = until
        return out


def progress_values(state: FitState, start: int, stop: int, seconds: float) -> dict:
    """Where the fit of window [start, stop) stands: steps, the last logged loss and PSNR, time and ETA."""
    step, total = state.window_step, state.config.iterations
    last = state.history[-1] if state.history else {}
    return {"start": start, "stop": stop, "step": step, "iterations": total,
            "loss": float(last.get("loss", float("nan"))), "psnr": float(last.get("psnr", float("nan"))),
            "surfels": state.model.num_surfels(), "seconds": seconds,
            "eta_s": seconds / step * (total - step) if step else float("nan")}


@torch.no_grad()
def hand_meshes(model, frame: int, scene=None) -> dict[str, np.ndarray]:
    """side -> (V, 3) float64 posed hand mesh at `frame` (what /dytact/hand/mesh carries;
    `scene`: the model's scene at `frame`, when already built)."""
    scene = model.scene(frame) if scene is None else scene
    return {side: scene.hand_vertices[f"hand_{side}"].double().numpy() for side in model.sides}


@torch.no_grad()
def surfel_arrays(model, frame: int, scene=None) -> dict[str, dict[str, np.ndarray]]:
    """Every group's surfels at `frame` as numpy arrays (what /dytact/surfels/* carry;
    `scene`: the model's scene at `frame`, when already built)."""
    scene = model.scene(frame) if scene is None else scene
    normals = scene.normals()
    out = {}
    for g in scene.groups:
        sl = slice(g.start, g.stop)
        out[g.name] = {
            "positions": scene.means[sl].double().numpy(),
            "normals": normals[sl].double().numpy(),
            "scales": scene.scales[sl].double().numpy(),
            "opacity": scene.opacities[sl].double().numpy(),
            "rgb": scene.colors[sl].double().numpy(),
        }
        if g.kind == "hand":
            out[g.name]["face_id"] = model.hands[g.name.removeprefix("hand_")].params["face_ids"].numpy().copy()
    return out
