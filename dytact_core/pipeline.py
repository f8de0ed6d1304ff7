"""Capture in, contacts out: the one call most users need.

    from dytact_core.capture import load_capture
    from dytact_core.pipeline import estimate_contacts
    result = estimate_contacts(load_capture("my_capture"))
    result.accumulated["right"].per_vertex   # (V,) summed contact per template vertex
    result.instant[5]["right"].positions     # (P, 3) contact points of frame 5

The sequence is fitted window by window (each warm-started from the last);
a frame's contacts are read off the fitted surfels once no later window
revisits it, exactly as the live fitting node publishes them.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Iterator, NamedTuple

import numpy as np
import torch

from dytact_core.capture import Capture
from dytact_core.contact import AccumulatedContact, ContactAccumulator, InstantContact, face_samples, instant_contacts
from dytact_core.errors import ConfigError
from dytact_core.fit import FitConfig, FitData, FitState, fit_window, init_state, preset
from dytact_core.fit.health import fit_health
from dytact_core.fit.model import DyTactModel


@dataclass
class ContactResult:
    """Contacts of a whole capture and the model they came from.

    instant : T dicts side -> InstantContact (the readout points with d < tau)
    accumulated : side -> AccumulatedContact (sum of c over frames, per face and template vertex)
    state : the final FitState (model, optimisers; checkpoint it to resume)
    stamps_ns : (T,) int64 frame stamps, nanoseconds
    health : whether the fit can be trusted (:func:`dytact_core.fit.health.fit_health`:
        training-view PSNR, the corrected hands' distance from the tracker, what
        foreground information the fit had, and a warning for each check that failed)
    """

    instant: list[dict[str, InstantContact]]
    accumulated: dict[str, AccumulatedContact]
    state: FitState
    stamps_ns: np.ndarray
    health: dict = field(default_factory=dict)


def windows(num_frames: int, window: int, stride: int | None = None) -> list[tuple[int, int]]:
    """Frame ranges [start, stop) of size `window` every `stride` frames, covering all frames.

    window = 0 means one window over the whole sequence. The last window is
    shortened to end at the last frame.
    """
    if num_frames < 1:
        raise ConfigError(f"windows: the capture has no frames ({num_frames})")
    if window < 0:
        raise ConfigError(f"windows: field 'window' must be >= 0, got {window}")
    if window == 0 or window >= num_frames:
        return [(0, num_frames)]
    stride = window if stride is None else stride
    if not 1 <= stride <= window:
        raise ConfigError(f"windows: field 'stride' must be in [1, window={window}], got {stride}")
    out = []
    start = 0
    while True:
        stop = min(start + window, num_frames)
        out.append((start, stop))
        if stop == num_frames:
            return out
        start += stride


def fit_windows(
    capture: Capture,
    config: FitConfig | None = None,
    progress: bool = True,
    data: FitData | None = None,
) -> Iterator[tuple[FitState, range]]:
    """Fit the windows of `config.window` frames every `config.stride` in order,
    each warm-started from the last (`data`: the capture's prepared images, when
    the caller has them).

    After each window, yields the state and the frames that no later window
    revisits: their contacts are final (what a live node publishes then).
    """
    config = config or preset("cpu")
    state = init_state(capture, config)
    data = data or FitData.from_capture(capture, config)
    ranges = windows(capture.num_frames, config.window, config.stride or None)
    for i, (a, b) in enumerate(ranges):
        if progress and len(ranges) > 1:
            print(f"window {i + 1}/{len(ranges)}: frames {a}-{b - 1}", file=sys.stderr, flush=True)
        state = fit_window(capture, (a, b), state, data=data, progress=progress)
        done_until = ranges[i + 1][0] if i + 1 < len(ranges) else capture.num_frames
        # Frames before this window's start were final after the previous window.
        yield state, range(a, done_until)


class ObjectSurface(NamedTuple):
    """What a frame's contacts are measured against: object surfel centres (M, 3),
    and for the disk readout their unit normals (M, 3) and disk radii (M,); `offset`
    (metres) is taken off every distance to them (FitConfig.readout_offset)."""

    centres: np.ndarray
    normals: np.ndarray | None
    radii: np.ndarray | None
    offset: float = 0.0


def object_surface(centres: np.ndarray, normals: np.ndarray, scales: np.ndarray, opacities: np.ndarray,
                   readout: str = "disks", extent: float = 1.0, min_opacity: float = 0.0,
                   offset: float = 0.0) -> ObjectSurface:
    """The object surfels a readout uses (the floaters below `min_opacity` dropped)
    from centres (M, 3), normals (M, 3), scales (M, 2) and opacities (M,).

    A disk's radius is `extent` times the geometric mean of its two scales."""
    keep = np.asarray(opacities) >= min_opacity
    if readout == "centres":
        return ObjectSurface(np.asarray(centres)[keep], None, None, offset)
    radii = extent * np.sqrt(np.prod(np.asarray(scales, dtype=np.float64), axis=1))
    return ObjectSurface(np.asarray(centres)[keep], np.asarray(normals)[keep], radii[keep], offset)


def scene_object_surface(scene, config: FitConfig, normals: torch.Tensor | None = None) -> ObjectSurface:
    """:func:`object_surface` of every object group of a model's scene, as `config` reads it out
    (`normals`: the scene's surfel normals [N, 3], when already computed)."""
    objs = [slice(g.start, g.stop) for g in scene.groups if g.kind == "object"]
    normals = scene.normals() if normals is None else normals
    parts = [np.concatenate([t[sl].detach().double().cpu().numpy() for sl in objs])
             for t in (scene.means, normals, scene.scales, scene.opacities)]
    return object_surface(*parts, readout=config.readout, extent=config.readout_extent,
                          min_opacity=config.readout_min_opacity, offset=config.readout_offset)


def hand_readout_points(model: DyTactModel, scene, side: str, config: FitConfig,
                        normals: torch.Tensor | None = None) -> tuple:
    """What one hand's contacts are read from at a frame, by `config.hand_readout`:
    (positions (P, 3), normals (P, 3), face ids (P,)) of the hand mesh's samples
    (:func:`dytact_core.contact.face_samples`, the baseline's rule) or of the surfels."""
    if config.hand_readout == "mesh":
        return face_samples(scene.hand_vertices[f"hand_{side}"], model.hands[side].faces)
    sl = scene.slice(f"hand_{side}")
    normals = scene.normals() if normals is None else normals
    return scene.means[sl], normals[sl], model.hands[side].params["face_ids"]


@torch.no_grad()
def model_contacts(
    model: DyTactModel,
    frames: range | list[int],
    stamps_ns: np.ndarray,
    tau: float = 0.004,
    accumulators: dict[str, ContactAccumulator] | None = None,
    config: FitConfig | None = None,
    scenes: list | None = None,
    keep_frames: bool = False,
) -> tuple[list[dict[str, InstantContact]], dict[str, ContactAccumulator]]:
    """Per-frame instant contacts of every hand, added to `accumulators` (new ones if None).

    `config` picks the readout (default: FitConfig's, the corrected hand mesh against
    the object surfels' disks); `scenes`: the model's scene at each of `frames`, when
    the caller has built them already; `keep_frames`: new accumulators keep each frame's
    vertex values (:class:`~dytact_core.contact.ContactAccumulator`)."""
    config = config or FitConfig(tau=tau)
    if accumulators is None:
        accumulators = {
            side: ContactAccumulator(model.hands[side].faces, model.hands[side].num_vertices, side, config.reduce,
                                     keep_frames)
            for side in model.sides
        }
    instant = []
    for i, j in enumerate(frames):
        scene = model.scene(j) if scenes is None else scenes[i]
        normals = scene.normals()
        surface = scene_object_surface(scene, config, normals)
        per_side = {}
        for side in model.sides:
            points, point_normals, face_ids = hand_readout_points(model, scene, side, config, normals)
            contact, values = instant_contacts(
                points, point_normals, face_ids, surface.centres,
                side=side, stamp_ns=int(stamps_ns[j]), tau=tau,
                object_normals=surface.normals, object_radii=surface.radii, offset=surface.offset,
            )
            accumulators[side].add(face_ids, values)
            per_side[side] = contact
        instant.append(per_side)
    return instant, accumulators


def estimate_contacts(
    capture: Capture,
    config: FitConfig | None = None,
    progress: bool = True,
) -> ContactResult:
    """Fit the DyTact model to `capture` and return its contacts frame by frame.

    Parameters
    ----------
    capture : a validated capture (see ``dytact_core.capture``)
    config : fitting configuration (default: the "cpu" preset); its `window`
        and `stride` set the windows
    progress : print progress to stderr
    """
    config = config or preset("cpu")
    instant: list[dict[str, InstantContact]] = []
    acc = None
    data = FitData.from_capture(capture, config)
    for state, final in fit_windows(capture, config, progress, data):
        frames, acc = model_contacts(state.model, final, capture.stamps_ns, config.tau, acc, config, keep_frames=True)
        instant.extend(frames)
    health = fit_health(state.model, data, range(capture.num_frames), config)
    if progress:
        for warning in health["warnings"]:
            print(f"WARNING: {warning}", file=sys.stderr, flush=True)
    return ContactResult(
        instant=instant,
        accumulated={side: a.result() for side, a in acc.items()},
        state=state,
        stamps_ns=capture.stamps_ns,
        health=health,
    )
