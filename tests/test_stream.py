"""A stream fitted frame by frame gives the same contacts as the offline pipeline."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.capture import MANO_FIELDS
from dytact_core.errors import CaptureError, ConfigError
from dytact_core.fit import preset
from dytact_core.pipeline import estimate_contacts
from dytact_core.stream import StreamingFitter
from dytact_core.synth import SynthConfig, generate_capture


@pytest.fixture(scope="module")
def capture():
    return generate_capture(SynthConfig(views=2, heldout_views=0, frames=6, width=48, height=48, seed=5))


def _mano(capture, j):
    return {s: {k: getattr(m, k)[j] for k in MANO_FIELDS} for s, m in capture.hands.items()}


def _stream(capture, cfg):
    fitter = StreamingFitter(capture.cameras, capture.object_points, capture.object_colors, cfg)
    results, arrivals = [], []
    for j, frame in enumerate(capture.frames):
        got = fitter.add_frame(frame, _mano(capture, j))
        arrivals.append([r.index for r in got])
        results += got
    tail = fitter.finish()
    arrivals.append([r.index for r in tail])
    return fitter, results + tail, arrivals


@pytest.mark.parametrize("pose_refine", [False, True])
def test_stream_matches_offline(capture, pose_refine):
    # The solid background: with background_model "images" and no plates, a stream estimates each
    # camera's background from the frames it has (test_process_plates covers the plates).
    cfg = preset("tiny", iterations=6, window=3, stride=2, threads=1, hand_pose_refine=pose_refine,
                 background_model="solid")
    offline = estimate_contacts(capture, cfg, progress=False)
    fitter, results, arrivals = _stream(capture, cfg)
    # Windows (0,3) (2,5) (4,6): frames become final when the next window starts.
    assert arrivals == [[], [], [0, 1], [], [2, 3], [], [4, 5]]
    assert [r.index for r in results] == list(range(capture.num_frames))
    assert [r.stamp_ns for r in results] == [int(s) for s in capture.stamps_ns]
    for r, off in zip(results, offline.instant):
        for side in off:
            np.testing.assert_array_equal(r.contacts[side].face_id, off[side].face_id)
            np.testing.assert_allclose(r.contacts[side].positions, off[side].positions, rtol=0, atol=1e-6)
    for side, acc in offline.accumulated.items():
        # Same windows, same calls, same thread count: the maps agree to float precision.
        np.testing.assert_allclose(fitter.accumulated[side].per_vertex, acc.per_vertex, rtol=0, atol=1e-6)
    assert offline.state.step == fitter.state.step


def test_stream_surfels_cover_every_group(capture):
    cfg = preset("tiny", iterations=2, window=6)
    fitter, results, _ = _stream(capture, cfg)
    groups = results[0].surfels
    assert set(groups) == {"hand_right", "object0"}
    hand = groups["hand_right"]
    n = len(hand["positions"])
    assert hand["normals"].shape == (n, 3) and hand["scales"].shape == (n, 2) and hand["face_id"].shape == (n,)
    np.testing.assert_allclose(np.linalg.norm(hand["normals"], axis=1), 1.0, atol=1e-5)


def test_stream_rejects_bad_frames(capture):
    cfg = preset("tiny", iterations=2, window=3)
    fitter = StreamingFitter(capture.cameras, capture.object_points, capture.object_colors, cfg)
    fitter.add_frame(capture.frames[1], _mano(capture, 1))
    with pytest.raises(CaptureError, match=r"frame stamps must increase"):
        fitter.add_frame(capture.frames[0], _mano(capture, 0))
    with pytest.raises(CaptureError, match=r"has 1 images, expected 2 cameras"):
        bad = type(capture.frames[2])(capture.frames[2].stamp_ns, capture.frames[2].images[:1])
        fitter.add_frame(bad, _mano(capture, 2))
    with pytest.raises(ConfigError, match=r"window must be >= 1 for a stream"):
        StreamingFitter(capture.cameras, capture.object_points, None, preset("tiny"))
