"""DexYCB importer: a synthetic capture in DexYCB's layout, a hand-made fixture, bad inputs, end to end."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from dytact_core.capture import load_capture
from dytact_core.errors import CaptureError, HandModelError
from dytact_core.importers import ImportOptions, import_capture, load_object_track, read_source
from dytact_nodes import cli

from test_import_support import SERIALS, hand_vertices, write_dexycb, write_mano_dir


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("dexycb")
    mano = write_mano_dir(root / "mano")
    seq, expected = write_dexycb(root / "data", mano)
    return root, mano, seq, expected


def _read(seq, mano, **kw):
    return read_source("dexycb", seq, ImportOptions(mano_dir=mano, object_points=400, **kw))


def test_import_gives_back_cameras_hands_object_and_images(fixture):
    root, mano, seq, exp = fixture
    imp = _read(seq, mano)
    cap = imp.capture
    assert cap.camera_names == [f"cam_{s}" for s in SERIALS]
    for got, want in zip(cap.cameras, exp.cameras):
        np.testing.assert_allclose(got.K, want.K, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.R, want.R, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.t, want.t, rtol=0, atol=1e-9)
        assert (got.width, got.height) == (want.width, want.height) == (640, 480)
    np.testing.assert_allclose(cap.cameras[0].R, np.eye(3), atol=1e-12)  # the world is the master camera
    h = cap.hands["right"]
    got_v = hand_vertices(mano, "right", h.global_orient, h.hand_pose, h.betas, h.transl)
    want_v = hand_vertices(mano, "right", exp.global_orient, exp.hand_pose, exp.betas, exp.transl)
    np.testing.assert_allclose(got_v, want_v, rtol=0, atol=1e-6)
    np.testing.assert_allclose(imp.track.poses, exp.object_poses, rtol=0, atol=1e-6)
    assert imp.track.valid.all()
    # object_init.ply: on the mesh at the first frame's pose, with the texture's colour
    pts_local = (cap.object_points - exp.object_poses[0, :3, 3]) @ exp.object_poses[0, :3, :3]
    radius = np.linalg.norm(imp.track.vertices, axis=1).max()
    assert np.linalg.norm(pts_local, axis=1).max() <= radius + 1e-6
    assert (cap.object_colors == [200, 120, 40]).all()
    for t in range(cap.num_frames):
        for c in range(cap.num_cameras):
            small = cv2.resize(cap.frames[t].images[c], (160, 120), interpolation=cv2.INTER_AREA)
            err = np.abs(small.astype(int) - exp.images[t][c].astype(int))
            assert err.mean() < 2.0, err.mean()  # JPEG error
            big_mask = cv2.resize(exp.masks[t][c], (640, 480), interpolation=cv2.INTER_NEAREST)
            np.testing.assert_array_equal(cap.frames[t].masks[c], big_mask)
    assert cap.meta["lens"]["undistorted"] is False and cap.meta["source"]["object"] == "005_tomato_soup_can"


def test_scale_downsamples_images_and_intrinsics(fixture):
    root, mano, seq, exp = fixture
    cap = _read(seq, mano, scale=0.25, frames="1:3", cameras=[SERIALS[2], "0"]).capture
    assert cap.num_frames == 2 and cap.camera_names == [f"cam_{SERIALS[2]}", f"cam_{SERIALS[0]}"]
    assert cap.meta["source"]["frames"] == [1, 2]
    from test_import_support import synthetic_capture

    synth = synthetic_capture()
    for got, c in zip(cap.cameras, (2, 0)):
        np.testing.assert_allclose(got.K, synth.cameras[c].K, rtol=0, atol=1e-9)
        err = np.abs(cap.frames[0].images[[2, 0].index(c)].astype(int) - exp.images[1][c].astype(int))
        assert err.mean() < 2.0


def test_saved_capture_loads_with_its_object_track(fixture, tmp_path):
    root, mano, seq, exp = fixture
    out = tmp_path / "cap"
    imp = import_capture("dexycb", seq, out, ImportOptions(mano_dir=mano, scale=0.25, object_points=200))
    cap = load_capture(out)
    np.testing.assert_array_equal(cap.hands["right"].hand_pose, imp.capture.hands["right"].hand_pose)
    track = load_object_track(out)
    np.testing.assert_array_equal(track.poses, imp.track.poses)
    assert cap.meta["inputs"]["object_track"] == "object_track.npz"


# --- a hand-made fixture: numbers written out from the toolkit's code, not from the writer above ----
_META = """\
serials:
- '836212060125'
- '839512060362'
num_frames: 3
ycb_ids:
- 14
ycb_grasp_ind: 0
mano_sides:
- right
mano_calib:
- 20200709-subject-01
extrinsics: '20200702_151821'
"""
# 3x4 camera-to-world rows (sequence_loader.py: view(3, 4); R = T[:, :3], t = T[:, 3]); the
# second camera sits at (0.5, 0, 0.5) looking along world +x.
_EXTR = """\
extrinsics:
  '836212060125': [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
  '839512060362': [0.0, 0.0, 1.0, 0.5, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.5]
  apriltag: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
master: '836212060125'
"""
_INTR = "color: {fx: 600.0, fy: 601.0, ppx: 319.5, ppy: 239.5}\n"
# One quad, x and y in [0, 1], u = x and v = y; texture: top row red, bottom row blue.
_OBJ = """\
mtllib textured_simple.mtl
usemtl m
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 2/2 3/3
f 1/1 3/3 4/4
"""


@pytest.fixture
def handmade(tmp_path):
    root = tmp_path / "DexYCB"
    seq = root / "20200709-subject-01" / "20200709_141754"
    seq.mkdir(parents=True)
    (seq / "meta.yml").write_text(_META)
    (root / "calibration" / "extrinsics_20200702_151821").mkdir(parents=True)
    (root / "calibration" / "extrinsics_20200702_151821" / "extrinsics.yml").write_text(_EXTR)
    (root / "calibration" / "intrinsics").mkdir()
    for s in ("836212060125", "839512060362"):
        (root / "calibration" / "intrinsics" / f"{s}_640x480.yml").write_text(_INTR)
        (seq / s).mkdir()
        for t in range(3):
            cv2.imwrite(str(seq / s / f"color_{t:06d}.jpg"), np.full((480, 640, 3), 90, np.uint8))
    (root / "calibration" / "mano_20200709-subject-01").mkdir()
    (root / "calibration" / "mano_20200709-subject-01" / "mano.yml").write_text(
        "betas: [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.2]\n")
    pose_m = np.zeros((3, 1, 51), np.float32)  # frame 0: no annotation (all zero)
    pose_m[1:, 0, 0:3] = [0.0, 0.0, 0.5]  # global axis-angle
    pose_m[1:, 0, 3] = 1.0  # first PCA coefficient
    pose_m[1:, 0, 48:51] = [0.1, 0.2, 0.3]  # translation (m)
    s = np.sqrt(0.5)
    pose_y = np.array([[[0, 0, 0, 1, 0, 0, 0]], [[0, 0, s, s, 0.01, 0.02, 0.03]],
                       [[0, 0, 0, 1, 0, 0, 0]]], np.float32)  # x, y, z, w, tx, ty, tz
    np.savez(seq / "pose.npz", pose_m=pose_m, pose_y=pose_y)
    model = root / "models" / "025_mug"  # dex_ycb.py: ycb id 14 is 025_mug
    model.mkdir(parents=True)
    (model / "textured_simple.obj").write_text(_OBJ)
    (model / "textured_simple.mtl").write_text("newmtl m\nmap_Kd tex.png\n")
    tex = np.zeros((2, 2, 3), np.uint8)
    tex[0] = (0, 0, 255)  # top row red (BGR)
    tex[1] = (255, 0, 0)  # bottom row blue
    cv2.imwrite(str(model / "tex.png"), tex)
    return root


def test_handmade_fixture(handmade, tmp_path):
    mano = write_mano_dir(tmp_path / "mano")
    imp = read_source("dexycb", handmade, ImportOptions(sequence="20200709-subject-01/20200709_141754",
                                                        mano_dir=mano, object_points=500, scale=0.05))
    cap = imp.capture
    assert cap.meta["source"]["frames"] == [1, 2]  # frame 0 has no hand annotation
    cam0, cam1 = cap.cameras
    assert (cam0.width, cam0.height) == (32, 24)
    # ppx 319.5 (pixel centres at integers) is the image middle: 320 at 640 px, 16 at 32 px.
    np.testing.assert_allclose(cam0.K, [[30.0, 0, 16.0], [0, 30.05, 12.0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(cam1.R, [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(cam1.t, [0.5, 0.0, -0.5], atol=1e-15)
    np.testing.assert_allclose(cam1.center, [0.5, 0.0, 0.5], atol=1e-15)
    uv, z = cam1.project(np.array([[1.5, 0.0, 0.5]]))  # 1 m along the camera's axis
    np.testing.assert_allclose(uv[0], [16.0, 12.0], atol=1e-12)
    assert z[0] == pytest.approx(1.0)
    h = cap.hands["right"]
    from dytact_core.hands.mano import load_mano_data

    data = load_mano_data(mano / "MANO_RIGHT.pkl", "right")
    # manopth: full pose = hands_mean + coeffs @ hands_components[:45]
    np.testing.assert_allclose(h.hand_pose, np.tile(data.hands_components[0] + data.hands_mean, (2, 1)), atol=1e-7)
    np.testing.assert_allclose(h.global_orient, [[0, 0, 0.5]] * 2, atol=1e-7)
    np.testing.assert_allclose(h.transl, [[0.1, 0.2, 0.3]] * 2, atol=1e-7)
    np.testing.assert_allclose(h.betas[0], [0.1, 0, 0, 0, 0, 0, 0, 0, 0, -0.2], atol=1e-12)
    Rz90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(imp.track.poses[0, :3, :3], Rz90, atol=1e-7)
    np.testing.assert_allclose(imp.track.poses[0, :3, 3], [0.01, 0.02, 0.03], atol=1e-7)
    assert imp.track.valid.tolist() == [True, False]
    local = (cap.object_points - [0.01, 0.02, 0.03]) @ Rz90  # back in the quad's frame
    assert np.abs(local[:, 2]).max() < 1e-7 and local[:, :2].min() >= -1e-9 and local[:, :2].max() <= 1 + 1e-9
    top = local[:, 1] > 0.5  # v > 0.5: the texture's top row
    assert (cap.object_colors[top] == [255, 0, 0]).all() and (cap.object_colors[~top] == [0, 0, 255]).all()
    assert cap.meta["has_masks"] is False and cap.frames[0].masks is None


# --- bad inputs -------------------------------------------------------------------------------
def _copy(fixture, tmp_path) -> Path:
    root, mano, seq, exp = fixture
    dst = tmp_path / "data"
    shutil.copytree(root / "data", dst)
    return dst / seq.relative_to(root / "data")


def test_unknown_camera_serial(fixture):
    root, mano, seq, exp = fixture
    with pytest.raises(CaptureError, match=r"meta\.yml: camera '123' is not in the sequence"):
        _read(seq, mano, cameras=["123"])


def test_serial_missing_from_the_extrinsics(fixture, tmp_path):
    seq = _copy(fixture, tmp_path)
    path = seq.parent.parent / "calibration" / "extrinsics_20200702_151821" / "extrinsics.yml"
    data = yaml.safe_load(path.read_text())
    del data["extrinsics"][SERIALS[1]]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CaptureError, match=rf"extrinsics\.yml: serial '{SERIALS[1]}' is missing"):
        _read(seq, fixture[1])


def test_serial_folder_missing(fixture, tmp_path):
    seq = _copy(fixture, tmp_path)
    shutil.rmtree(seq / SERIALS[2])
    with pytest.raises(CaptureError, match=rf"{SERIALS[2]}: camera folder is missing"):
        _read(seq, fixture[1])


def test_all_zero_pose_m(fixture, tmp_path):
    seq = _copy(fixture, tmp_path)
    z = dict(np.load(seq / "pose.npz"))
    z["pose_m"][:] = 0
    np.savez(seq / "pose.npz", **z)
    with pytest.raises(CaptureError, match=r"pose\.npz: field 'pose_m' is all zero: no frame has a hand"):
        _read(seq, fixture[1])
    z["pose_m"][2:] = 1.0
    np.savez(seq / "pose.npz", **z)
    with pytest.raises(CaptureError, match=r"all zero \(no hand annotation\) at frame\(s\) \[0, 1\].*2:5"):
        _read(seq, fixture[1], frames="0:5")


def test_missing_mano_file(fixture, tmp_path, monkeypatch):
    root, mano, seq, exp = fixture
    monkeypatch.delenv("DYTACT_MANO_DIR", raising=False)
    with pytest.raises(HandModelError, match="MANO model files are needed"):
        read_source("dexycb", seq, ImportOptions())
    with pytest.raises(HandModelError, match=r"MANO_RIGHT\.pkl: MANO model file does not exist"):
        _read(seq, tmp_path)


def test_unknown_layouts(fixture, tmp_path):
    seq = _copy(fixture, tmp_path)
    meta = yaml.safe_load((seq / "meta.yml").read_text())
    z = dict(np.load(seq / "pose.npz"))
    np.savez(seq / "pose.npz", pose_m=z["pose_m"][..., :48], pose_y=z["pose_y"])
    with pytest.raises(CaptureError, match=r"field 'pose_m' has shape \(5, 1, 48\).*unknown layout version"):
        _read(seq, fixture[1])
    np.savez(seq / "pose.npz", pose_m=z["pose_m"])
    with pytest.raises(CaptureError, match=r"field 'pose_y' is missing.*unknown layout version"):
        _read(seq, fixture[1])
    del meta["mano_calib"]
    (seq / "meta.yml").write_text(yaml.safe_dump(meta))
    with pytest.raises(CaptureError, match=r"meta\.yml: field 'mano_calib' is missing.*unknown DexYCB"):
        _read(seq, fixture[1])
    with pytest.raises(CaptureError, match="no meta.yml here"):
        _read(seq.parent, fixture[1])


def test_cli_errors_are_one_line(fixture, tmp_path, capsys, monkeypatch):
    root, mano, seq, exp = fixture
    monkeypatch.delenv("DYTACT_MANO_DIR", raising=False)
    assert cli.main(["import", "dexycb", str(seq), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "MANO model files are needed" in err and "Traceback" not in err
    assert cli.main(["import", "dexycb", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "DexYCB folder does not exist" in capsys.readouterr().err


def test_import_fit_and_bag_end_to_end(fixture, tmp_path, capsys):
    root, mano, seq, exp = fixture
    cap_dir, fit_dir = tmp_path / "capture", tmp_path / "fit"
    assert cli.main(["import", "dexycb", str(seq), "--out", str(cap_dir), "--mano-dir", str(mano),
                     "--scale", "0.125", "--frames", "0:3", "--object-points", "300"]) == 0
    assert (cap_dir / "object_track.npz").is_file()
    assert cli.main(["fit", str(cap_dir), "--out", str(fit_dir), "--preset", "tiny", "--iterations", "6",
                     "--mano-dir", str(mano)]) == 0
    assert (fit_dir / "contacts.npz").is_file()
    assert cli.main(["bag", "from-capture", str(cap_dir), str(tmp_path / "capture.mcap")]) == 0
    assert (tmp_path / "capture.mcap").stat().st_size > 0
