"""One long capture fitted in chunks that can run at the same time.

A capture of T frames is cut into chunks of `chunk` frames, each starting
`chunk - overlap` frames after the last (:func:`plan_chunks`). Each chunk is
fitted on its own by the streaming fitter (its windows warm-started in
order, as in one sequential fit), starting cold from the tracked MANO: its
object starts at the pose the tracked hands carry it to by the chunk's
first frame (:func:`chunk_start_object_points`), since the capture's object
cloud is given at frame 0.

Overlaps are reconciled by one rule: **the earlier chunk's frames win**. A
chunk's first `overlap` frames are its warm-up and are dropped; every frame
is owned by exactly one chunk (the first that covers it), so the merged
contacts list each frame once and the accumulated map is the sum, in frame
order, of the per-frame maps of the owned frames (:func:`merge_chunks`),
as :class:`dytact_core.contact.ContactAccumulator` sums a sequential fit's.
The earlier chunk wins because it has fitted more frames before the overlap
(its frames there are warm), and a sequential fit, too, only ever looks
back. With `chunk` and `overlap` multiples of the window, every chunk's
windows are the sequential fit's, and the first chunk's frames are exactly
the sequential fit's.

No Ray here: the core never imports it (``dytact_nodes.batch`` runs the
chunks on a Ray cluster; :func:`fit_chunked` runs them one after another).

    plan = plan_chunks(capture.num_frames, chunk=8, overlap=2)
    starts = chunk_start_object_points(capture, config, [c.start for c in plan])
    parts = [fit_chunk(chunk_capture(capture, c, starts[c.start]), c, config) for c in plan]
    result = merge_chunks(parts, capture.stamps_ns)
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np
import torch

from dytact_core.capture import MANO_FIELDS, Capture
from dytact_core.contact import FACE_SAMPLES, AccumulatedContact, ContactAccumulator, InstantContact, frame_maps
from dytact_core.errors import ConfigError, FitError
from dytact_core.fit import FitConfig


class Chunk(NamedTuple):
    """Frames [start, stop) fitted together; frames [own_start, stop) are this chunk's in the result."""

    index: int
    start: int
    stop: int
    own_start: int

    @property
    def owned(self) -> range:
        return range(self.own_start, self.stop)


def plan_chunks(num_frames: int, chunk: int, overlap: int = 0) -> list[Chunk]:
    """Chunks of `chunk` frames every `chunk - overlap` frames covering [0, num_frames).

    The last chunk ends at the last frame (it may be shorter). Chunk k owns
    the frames after the end of chunk k - 1 (the earlier chunk wins the
    overlap), so the owned ranges partition the frames.
    """
    if num_frames < 1:
        raise ConfigError(f"plan_chunks: the capture has no frames ({num_frames})")
    if chunk < 1:
        raise ConfigError(f"plan_chunks: field 'chunk' must be >= 1, got {chunk}")
    if not 0 <= overlap < chunk:
        raise ConfigError(f"plan_chunks: field 'overlap' must be in [0, chunk={chunk}), got {overlap}")
    out: list[Chunk] = []
    start, own = 0, 0
    while True:
        stop = min(start + chunk, num_frames)
        out.append(Chunk(len(out), start, stop, own))
        if stop == num_frames:
            return out
        start, own = start + chunk - overlap, stop


def chunk_config(config: FitConfig, plan: Sequence[Chunk]) -> FitConfig:
    """The config each chunk is fitted with: `window` 0 ("all frames") becomes one window per chunk,
    since the streaming fitter needs a window length."""
    if config.window:
        return config
    return config.override(window=max(c.stop - c.start for c in plan))


@torch.no_grad()
def chunk_start_object_points(capture: Capture, config: FitConfig, starts: Sequence[int]) -> dict[int, np.ndarray]:
    """start -> (M, 3) the capture's object points moved to where the object is at frame `start`.

    The object cloud is given at frame 0. From there the pose is carried frame
    by frame by the tracked hands alone, with the fitter's no-image rule
    (:func:`dytact_core.fit.tracking.init_object_pose` without a score): a hand
    that grasps the object moves it rigidly, a touch or an open hand does not.
    Nothing is fitted, so a chunk starts as cold as the tracker leaves it.
    (The fitter's image score, on the model as initialised, chose worse here:
    on bench/batch.py's capture it put frame 8's object 66 mm off, this rule 24 mm.)
    """
    from dytact_core.fit.model import DyTactModel
    from dytact_core.fit.tracking import init_object_pose
    from dytact_core.surfels.rotations import quat_to_matrix

    points = np.asarray(capture.object_points, dtype=np.float64)
    last = max(starts, default=0)
    if last == 0:
        return {int(s): points for s in starts}
    prefix = capture.subset(range(last + 1))
    prefix.gt = None
    # The MLP does not move the tracked meshes this uses; no need to build it.
    model = DyTactModel.from_capture(prefix, config.override(use_refine=False))
    obj = model.objects[0]
    for j in range(1, last + 1):
        init_object_pose(model, obj, j, config.object_follow_distance)
    out = {}
    for s in starts:
        R = quat_to_matrix(obj.pose_quats[s].double()).numpy()
        t = obj.pose_trans[s].double().numpy()
        out[int(s)] = points @ R.T + t
    return out


def chunk_capture(capture: Capture, chunk: Chunk, object_points: np.ndarray) -> Capture:
    """The frames of `chunk` as a capture of their own (no ground truth), the object cloud at its first frame."""
    part = capture.subset(range(chunk.start, chunk.stop))
    part.gt = None
    part.object_points = np.asarray(object_points, dtype=np.float64)
    return part


@dataclass
class ChunkResult:
    """What one fitted chunk contributes: its owned frames' contacts and per-frame contact maps.

    frames : absolute indices of the owned frames, increasing
    instant : per owned frame, side -> InstantContact
    maps : per owned frame, side -> (per_face (F,), per_vertex (V,)), what
        ContactAccumulator.add adds for that frame
    faces : side -> (F, 3) the hand template's faces; num_vertices : side -> V
    """

    chunk: Chunk
    frames: list[int]
    instant: list[dict[str, InstantContact]]
    maps: list[dict[str, tuple[np.ndarray, np.ndarray]]]
    faces: dict[str, np.ndarray]
    num_vertices: dict[str, int]
    seconds: float = 0.0
    surfels: int = 0
    windows: list[tuple[int, int]] = field(default_factory=list)


def fit_chunk(capture: Capture, chunk: Chunk, config: FitConfig, progress: bool = False) -> ChunkResult:
    """Fit `capture` (the frames of `chunk`, see :func:`chunk_capture`) with the streaming fitter,
    window by window, each warm-started from the last; keep the owned frames."""
    from dytact_core.stream import StreamingFitter

    if capture.num_frames != chunk.stop - chunk.start:
        raise ConfigError(f"fit_chunk: chunk {chunk.index} spans {chunk.stop - chunk.start} frames "
                          f"[{chunk.start}, {chunk.stop}), the capture given has {capture.num_frames}")
    t0 = time.perf_counter()
    source = f"{capture.source} chunk {chunk.index} (frames {chunk.start}-{chunk.stop - 1})"
    fitter = StreamingFitter(capture.cameras, capture.object_points, capture.object_colors, config,
                             progress=progress, source=source)
    results = []
    for j, frame in enumerate(capture.frames):
        mano = {side: {k: getattr(seq, k)[j] for k in MANO_FIELDS} for side, seq in capture.hands.items()}
        results += fitter.add_frame(frame, mano)
    results += fitter.finish()
    if [r.index for r in results] != list(range(capture.num_frames)):
        raise FitError(f"{source}: the streaming fitter emitted frames {[r.index for r in results]}, "
                       f"expected 0-{capture.num_frames - 1} once each")
    model = fitter.state.model
    faces = {s: model.hands[s].faces.detach().cpu().numpy().astype(np.int64) for s in model.sides}
    nverts = {s: int(model.hands[s].num_vertices) for s in model.sides}
    offset = chunk.own_start - chunk.start
    owned = results[offset:]
    maps = [{side: readout_maps(r, side, faces[side], nverts[side], config) for side in model.sides}
            for r in owned]
    return ChunkResult(
        chunk=chunk, frames=[chunk.start + r.index for r in owned], instant=[r.contacts for r in owned],
        maps=maps, faces=faces, num_vertices=nverts, seconds=time.perf_counter() - t0,
        surfels=model.num_surfels(), windows=[(chunk.start + w.start, chunk.start + w.stop) for w in fitter.reports],
    )


def readout_maps(result, side: str, faces: np.ndarray, num_vertices: int,
                 config: FitConfig) -> tuple[np.ndarray, np.ndarray]:
    """One emitted frame's (per_face, per_vertex) contact maps of `side`, rebuilt from its contacts.

    Every readout point not in contact has the value 0 exactly, so the
    in-contact points (their indices and values) give every point's value:
    the maps equal what the fitter's accumulator added for this frame.
    """
    contact = result.contacts[side]
    if config.hand_readout == "mesh":
        face_ids = np.repeat(np.arange(len(faces)), FACE_SAMPLES)
    else:
        face_ids = result.surfels[f"hand_{side}"]["face_id"]
    values = np.zeros(len(face_ids))
    values[contact.surfel_index] = contact.value
    return frame_maps(face_ids, values, faces, num_vertices, config.reduce)


@dataclass
class ChunkedContacts:
    """The merged contacts of a chunked fit, in the shape of a sequential one.

    instant : T dicts side -> InstantContact; accumulated : side -> AccumulatedContact
    stamps_ns : (T,) int64; owner : (T,) int64, the chunk each frame came from
    """

    instant: list[dict[str, InstantContact]]
    accumulated: dict[str, AccumulatedContact]
    stamps_ns: np.ndarray
    owner: np.ndarray


def merge_chunks(parts: Sequence[ChunkResult], stamps_ns: np.ndarray) -> ChunkedContacts:
    """Join the owned frames of every chunk; the accumulated map is the sum over them, in frame order.

    Raises FitError unless the owned frames are 0..T-1, each exactly once.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    T = len(stamps_ns)
    rows = sorted((j, i, k) for i, p in enumerate(parts) for k, j in enumerate(p.frames))
    frames = [j for j, _, _ in rows]
    if frames != list(range(T)):
        seen = np.bincount(np.asarray(frames, dtype=np.int64), minlength=T) if frames else np.zeros(T, np.int64)
        lost = np.nonzero(seen == 0)[0].tolist()
        twice = np.nonzero(seen > 1)[0].tolist()
        raise FitError(f"merge_chunks: frames must be 0-{T - 1} once each; lost {lost[:10]}, "
                       f"more than once {twice[:10]}")
    first = parts[0]
    accs = {side: ContactAccumulator(first.faces[side], first.num_vertices[side], side, keep_frames=True)
            for side in first.faces}
    instant, owner = [], np.zeros(T, dtype=np.int64)
    for j, i, k in rows:
        part = parts[i]
        for side, (per_face, per_vertex) in part.maps[k].items():
            add_frame_maps(accs[side], per_face, per_vertex)
        instant.append(part.instant[k])
        owner[j] = part.chunk.index
    return ChunkedContacts(instant, {s: a.result() for s, a in accs.items()}, stamps_ns, owner)


def add_frame_maps(acc: ContactAccumulator, per_face: np.ndarray, per_vertex: np.ndarray) -> None:
    """Add one frame's maps to `acc`, exactly as :meth:`ContactAccumulator.add` does with its own."""
    acc.per_face += per_face
    acc.per_vertex += per_vertex
    acc.frames_in_contact += per_vertex > 0
    acc.num_frames += 1
    if acc.frames is not None:
        acc.frames.append(per_vertex)


def fit_chunked(capture: Capture, config: FitConfig, chunk: int, overlap: int = 0,
                progress: bool = True) -> tuple[ChunkedContacts, list[ChunkResult]]:
    """Fit `capture` in chunks one after another (what ``dytact batch --chunk`` runs in parallel)."""
    plan = plan_chunks(capture.num_frames, chunk, overlap)
    config = chunk_config(config, plan)
    starts = chunk_start_object_points(capture, config, [c.start for c in plan])
    parts = []
    for c in plan:
        if progress:
            print(f"chunk {c.index + 1}/{len(plan)}: frames {c.start}-{c.stop - 1}", file=sys.stderr, flush=True)
        parts.append(fit_chunk(chunk_capture(capture, c, starts[c.start]), c, config, progress=progress))
    return merge_chunks(parts, capture.stamps_ns), parts


def contact_difference(a_instant: Sequence[dict[str, InstantContact]], a_acc: dict[str, AccumulatedContact],
                       b_instant: Sequence[dict[str, InstantContact]], b_acc: dict[str, AccumulatedContact],
                       frames: Sequence[int] | None = None) -> dict[str, dict[str, float]]:
    """How far fit b's contacts are from fit a's, per side.

    accumulated_rel_l1 : sum |a - b| / sum |a| of the accumulated per-vertex maps
    accumulated_max : max |a - b| of the same maps (frames of contact value)
    face_f1 : mean over `frames` (default all) of the F1 score between the sets of
        template faces in contact in a and in b (1 when both are empty)
    """
    frames = range(len(a_instant)) if frames is None else frames
    out = {}
    for side in a_acc:
        va, vb = a_acc[side].per_vertex, b_acc[side].per_vertex
        f1s = []
        for j in frames:
            fa, fb = set(a_instant[j][side].face_id.tolist()), set(b_instant[j][side].face_id.tolist())
            f1s.append(1.0 if not fa and not fb else 2 * len(fa & fb) / (len(fa) + len(fb)))
        out[side] = {"accumulated_rel_l1": float(np.abs(va - vb).sum() / max(np.abs(va).sum(), 1e-12)),
                     "accumulated_max": float(np.abs(va - vb).max()) if len(va) else 0.0,
                     "face_f1": float(np.mean(f1s)) if f1s else 1.0}
    return out
