"""Options, assembly and saving shared by the importers."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dytact_core.cameras import Camera
from dytact_core.capture import Capture, Frame, ManoSequence, write_npz
from dytact_core.importers.common import (
    ObjectTrack,
    frame_stamps,
    resize_camera,
    resize_image,
    sample_mesh,
    target_size,
    undistort,
)

OBJECT_TRACK_FILE = "object_track.npz"


@dataclass
class ImportOptions:
    """What to import and how (the CLI options of `dytact import`).

    sequence : the sequence inside SRC, when SRC is a dataset root
    frames : "a:b" (b exclusive); None: the longest run of annotated frames
    cameras : camera serials / names (or indices) to keep; None: all
    mano_dir : folder with MANO_RIGHT.pkl / MANO_LEFT.pkl (else DYTACT_MANO_DIR)
    scale, resolution : downsample the images (at most one)
    masks : import the dataset's masks where it has them
    fps : frame rate for the stamps, where the dataset does not give one
    object_points : points sampled on the object mesh for object_init.ply
    seed : seed of that sampling
    object : which object, where a sequence has several and no grasp index (HO-Cap)
    videos : folder of the raw videos, one folder per camera (MANUS)
    calib : camera calibration file, where the layout does not fix one (MANUS)
    object_mesh : the object's mesh in world coordinates, where the dataset has none (MANUS)
    """

    sequence: str | None = None
    frames: str | None = None
    cameras: Sequence[str] | None = None
    mano_dir: str | Path | None = None
    scale: float | None = None
    resolution: tuple[int, int] | None = None
    masks: bool = True
    fps: float | None = None
    object_points: int = 3000
    seed: int = 0
    object: str | None = None
    videos: str | Path | None = None
    calib: str | Path | None = None
    object_mesh: str | Path | None = None


@dataclass
class Imported:
    """A capture read from a dataset, with the object's mesh and poses."""

    capture: Capture
    track: ObjectTrack | None = None
    notes: list[str] = field(default_factory=list)


def assemble(
    cameras: list[Camera],
    distortion: list[Sequence[float] | None],
    num_frames: int,
    load_view: Callable[[int, int], tuple[np.ndarray, np.ndarray | None]],
    hands: dict[str, ManoSequence],
    mesh: object,
    track: ObjectTrack,
    meta: dict,
    options: ImportOptions,
    fps: float,
    source_frames: Sequence[int] | None = None,
) -> Imported:
    """Undistort, resize and gather the views; sample the object at the first frame's pose.

    cameras : source cameras (capture convention, source image size)
    distortion : per camera OpenCV coefficients, None or zeros when pinhole
    load_view(t, c) : (H, W, 3) RGB image and (H, W) 0 / 255 mask or None of
        imported frame t, camera c
    source_frames : source frame numbers, for stamps that keep the gaps between
        them (default: consecutive frames)
    """
    sizes = [target_size(c.width, c.height, options.scale, options.resolution) for c in cameras]
    out_cams = [resize_camera(c, w, h) for c, (w, h) in zip(cameras, sizes)]
    frames = []
    if source_frames is None:
        stamps = frame_stamps(num_frames, fps)
    else:
        frame_stamps(1, fps)  # checks fps
        stamps = [int(round((f - source_frames[0]) * 1e9 / fps)) for f in source_frames]
    for t in range(num_frames):
        images, masks = [], []
        for c, cam in enumerate(cameras):
            img, mask = load_view(t, c)
            dist = distortion[c]
            if dist is not None:
                img = undistort(img, cam.K, dist)
                mask = None if mask is None else undistort(mask, cam.K, dist, mask=True)
            w, h = sizes[c]
            images.append(resize_image(img, w, h))
            masks.append(None if mask is None else resize_image(mask, w, h, mask=True))
        have = [m is not None for m in masks]
        frames.append(Frame(stamp_ns=stamps[t], images=images, masks=masks if all(have) else None))
    if any(f.masks is None for f in frames):
        frames = [Frame(f.stamp_ns, f.images, None) for f in frames]
    points, colors = sample_mesh(mesh, options.object_points, track.poses[0], options.seed)
    lens = {
        "model": "pinhole",
        "undistorted": any(d is not None and np.any(d) for d in distortion),
        "distortion": {cam.name: (None if d is None else [float(v) for v in d])
                       for cam, d in zip(out_cams, distortion)},
        "source_size": {cam.name: [c.width, c.height] for cam, c in zip(out_cams, cameras)},
    }
    meta = {
        **meta,
        "lens": lens,
        "fps": fps,
        "has_masks": frames[0].masks is not None,
        "object_init": {"from": track.mesh_file, "points": int(options.object_points), "seed": int(options.seed),
                        "colours": "texture" if colors is not None else "none", "frame": 0},
        "inputs": {"object_track": OBJECT_TRACK_FILE},
        "units": "metres, nanoseconds",
    }
    capture = Capture(cameras=out_cams, frames=frames, hands=hands, object_points=points, object_colors=colors,
                      object_poses=np.asarray(track.poses, dtype=np.float64),
                      object_pose_valid=np.asarray(track.valid, dtype=bool), meta=meta)
    capture.validate()
    return Imported(capture=capture, track=track)


def save_imported(imported: Imported, out: str | Path, overwrite: bool = False,
                  inputs: Sequence[str | Path] = ()) -> Path:
    """Write the capture (save_capture) and object_track.npz, whole or not at all."""
    from dytact_core.capture import save_capture
    from dytact_core.paths import atomic_output

    out = Path(out)
    with atomic_output(out, overwrite, inputs=inputs) as staged:
        save_capture(imported.capture, staged)
        if imported.track is not None:
            tr = imported.track
            write_npz(staged / OBJECT_TRACK_FILE, {
                "vertices": np.asarray(tr.vertices, dtype=np.float64),
                "faces": np.asarray(tr.faces, dtype=np.int64),
                "poses": np.asarray(tr.poses, dtype=np.float64),
                "valid": np.asarray(tr.valid, dtype=bool),
            })
    return out


def load_object_track(capture_dir: str | Path) -> ObjectTrack | None:
    """The object mesh and per-frame poses an importer stored beside a capture, or None."""
    from dytact_core.capture import read_npz

    path = Path(capture_dir) / OBJECT_TRACK_FILE
    if not path.is_file():
        return None
    a = read_npz(path)
    return ObjectTrack(vertices=a["vertices"], faces=a["faces"], poses=a["poses"], valid=a["valid"],
                       mesh_file=str(path))
