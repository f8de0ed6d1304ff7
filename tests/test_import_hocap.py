"""HO-Cap importer: a synthetic capture in HO-Cap's layout, bad inputs, end to end."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from dytact_core.errors import CaptureError, HandModelError
from dytact_core.importers import ImportOptions, read_source
from dytact_nodes import cli

from test_import_support import HOCAP_SERIALS, hand_vertices, write_hocap, write_mano_dir


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("hocap")
    mano = write_mano_dir(root / "mano")
    seq, expected = write_hocap(root / "data", mano)
    return root, mano, seq, expected


def _read(seq, mano, **kw):
    return read_source("hocap", seq, ImportOptions(mano_dir=mano, object_points=300, **kw))


def test_import_gives_back_cameras_hands_object_and_images(fixture):
    root, mano, seq, exp = fixture
    imp = _read(seq, mano)
    cap = imp.capture
    assert cap.camera_names == [f"cam_{s}" for s in HOCAP_SERIALS]
    for got, want in zip(cap.cameras, exp.cameras):  # the tag_1 frame is the synthetic world
        np.testing.assert_allclose(got.K, want.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.R, want.R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.t, want.t, rtol=0, atol=1e-9)
    h = cap.hands["right"]
    assert sorted(cap.hands) == ["right"]
    np.testing.assert_allclose(
        hand_vertices(mano, "right", h.global_orient, h.hand_pose, h.betas, h.transl),
        hand_vertices(mano, "right", exp.global_orient, exp.hand_pose, exp.betas, exp.transl), rtol=0, atol=1e-6)
    assert cap.meta["source"]["object"] == "G01_2"  # the object nearest the hand
    np.testing.assert_allclose(imp.track.poses, exp.object_poses, rtol=0, atol=1e-6)
    for t in range(cap.num_frames):
        for c in range(cap.num_cameras):
            err = np.abs(cap.frames[t].images[c].astype(int) - exp.images[t][c].astype(int))
            assert err.mean() < 2.0
            np.testing.assert_array_equal(cap.frames[t].masks[c], exp.masks[t][c])
    assert (cap.object_colors == [200, 120, 40]).all()


def test_object_choice_and_no_masks(fixture):
    root, mano, seq, exp = fixture
    cap = _read(seq, mano, object="G01_2", masks=False).capture
    assert cap.meta["source"]["object"] == "G01_2" and cap.frames[0].masks is None
    with pytest.raises(CaptureError, match=r"G01_1/textured_mesh\.obj: object mesh file is missing"):
        _read(seq, mano, object="G01_1")
    with pytest.raises(CaptureError, match=r"object 'G9' is not in field 'object_ids'"):
        _read(seq, mano, object="G9")


def _copy(fixture, tmp_path):
    root, mano, seq, exp = fixture
    shutil.copytree(root / "data", tmp_path / "data")
    return tmp_path / "data" / seq.relative_to(root / "data")


def test_bad_inputs(fixture, tmp_path, monkeypatch):
    seq = _copy(fixture, tmp_path)
    mano = fixture[1]
    with pytest.raises(CaptureError, match=r"camera 'x' is not in the sequence"):
        _read(seq, mano, cameras=["x"])
    monkeypatch.delenv("DYTACT_MANO_DIR", raising=False)
    with pytest.raises(HandModelError, match="MANO model files are needed"):
        read_source("hocap", seq, ImportOptions())
    pm = np.load(seq / "poses_m.npy")
    pm[0] = -1
    np.save(seq / "poses_m.npy", pm)
    with pytest.raises(CaptureError, match=r"poses_m\.npy: no frame has a pose for every hand"):
        _read(seq, mano)
    np.save(seq / "poses_m.npy", pm[:, :, :48])
    with pytest.raises(CaptureError, match=r"poses_m\.npy: array has shape \(2, 5, 48\).*unknown layout"):
        _read(seq, mano)
    meta = json.loads((seq / "meta.json").read_text())
    del meta["realsense"]
    (seq / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CaptureError, match=r"meta\.json: field 'realsense' is missing.*unknown HO-Cap"):
        _read(seq, mano)


def test_cli_import_then_fit(fixture, tmp_path):
    root, mano, seq, exp = fixture
    out = tmp_path / "capture"
    assert cli.main(["import", "hocap", str(seq.parent.parent), "--sequence", seq.relative_to(seq.parent.parent)
                     .as_posix(), "--out", str(out), "--mano-dir", str(mano), "--scale", "0.25",
                     "--frames", "0:2", "--object-points", "200"]) == 0
    assert cli.main(["fit", str(out), "--out", str(tmp_path / "fit"), "--preset", "tiny", "--iterations", "4",
                     "--mano-dir", str(mano)]) == 0
