"""Shared builders for the bag tests: a tiny, valid capture with ground truth, made here (no synth)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dytact_core.cameras import dome_rig
from dytact_core.capture import Capture, Frame, GroundTruth, ManoSequence, load_capture, save_capture

STAMP0 = 1_700_000_000_123_456_789


def make_capture(T: int = 3, C: int = 2, size: tuple[int, int] = (24, 16), masks: bool = True,
                 gt: bool = True, seed: int = 0, sides: tuple[str, ...] = ("right",)) -> Capture:
    rng = np.random.default_rng(seed)
    w, h = size
    cams = dome_rig(C, 0.6, width=w, height=h)
    frames = []
    for t in range(T):
        images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in cams]
        mk = [(rng.random((h, w)) > 0.5).astype(np.uint8) * 255 for _ in cams] if masks else None
        frames.append(Frame(stamp_ns=STAMP0 + t * 33_333_333, images=images, masks=mk))

    def mano(side: str, dtype) -> ManoSequence:
        return ManoSequence(side, *(rng.normal(size=(T, n)).astype(dtype) for n in (3, 45, 10, 3)))

    hands = {s: mano(s, np.float32) for s in sides}
    M = 50
    points = rng.normal(size=(M, 3)) * 0.05
    colors = rng.integers(0, 256, (M, 3), dtype=np.uint8)
    truth = None
    if gt:
        V = 20
        held = dome_rig(1, 0.6, width=w, height=h, prefix="held")
        truth = GroundTruth(
            hand_vertices={s: rng.normal(size=(T, V, 3)) for s in sides},
            hand_faces={s: rng.integers(0, V, (30, 3)).astype(np.int64) for s in sides},
            object_vertices=rng.normal(size=(12, 3)),
            object_faces=rng.integers(0, 12, (20, 3)).astype(np.int64),
            object_poses=np.tile(np.eye(4), (T, 1, 1)),
            distance={s: rng.random((T, V)) * 0.01 for s in sides},
            mano={s: mano(s, np.float64) for s in sides},
            heldout_cameras=held,
            heldout_images=[[rng.integers(0, 256, (h, w, 3), dtype=np.uint8)] for _ in range(T)],
            heldout_masks=None,
        )
    return Capture(cameras=cams, frames=frames, hands=hands, object_points=points, object_colors=colors,
                   gt=truth, meta={"scenario": "test", "seed": seed})


def make_capture_dir(root: Path, **kwargs) -> Path:
    return save_capture(make_capture(**kwargs), root / "capture")


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_support_capture_round_trips_on_disk(tmp_path):
    cap = load_capture(make_capture_dir(tmp_path))
    assert cap.num_frames == 3 and cap.gt is not None
