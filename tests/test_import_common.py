"""Importer conventions: MANO PCA, cameras, quaternions, lens undistortion, resizing, mesh sampling."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dytact_core.cameras import Camera
from dytact_core.errors import ConfigError, HandModelError
from dytact_core.hands import build_procedural_hand
from dytact_core.hands.mano import read_mano_pickle
from dytact_core.importers.common import (
    axis_angle_to_pca,
    camera_name,
    intrinsics_matrix,
    invert_rigid,
    longest_run,
    mano_components,
    opencv_matrix,
    opengl_to_opencv,
    parse_frames,
    pca_to_axis_angle,
    quat_wxyz_to_matrix,
    quat_xyzw_to_matrix,
    resize_camera,
    shift_mano_frame,
    target_size,
    undistort,
)

from test_import_support import hand_vertices, write_mano_dir


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    return write_mano_dir(tmp_path_factory.mktemp("mano"))


def test_pca_to_axis_angle_adds_the_mean_only_for_mean_hand_data():
    rng = np.random.default_rng(0)
    comps = np.linalg.qr(rng.normal(size=(45, 45)))[0]
    mean = rng.normal(size=45)
    pca = rng.normal(size=(4, 6))
    # flat_hand_mean=False (DexYCB): aa = pca @ comps[:n] + hands_mean
    np.testing.assert_allclose(pca_to_axis_angle(pca, comps, mean), pca @ comps[:6] + mean, atol=1e-15)
    # flat_hand_mean=True (HO-Cap, MANUS): the mean is zero
    np.testing.assert_allclose(pca_to_axis_angle(pca, comps, None), pca @ comps[:6], atol=1e-15)
    # the first row of the components is the first coefficient's direction
    one = np.zeros((1, 45))
    one[0, 0] = 1.0
    np.testing.assert_array_equal(pca_to_axis_angle(one, comps, None)[0], comps[0])
    aa = rng.normal(size=(3, 45))
    np.testing.assert_allclose(pca_to_axis_angle(axis_angle_to_pca(aa, comps, mean), comps, mean), aa, atol=1e-12)
    with pytest.raises(HandModelError, match="hands_components has shape"):
        pca_to_axis_angle(rng.normal(size=(2, 46)), comps, None)


def test_exported_mano_pickle_has_pca_and_loads_restricted(mano_dir):
    raw = read_mano_pickle(mano_dir / "MANO_RIGHT.pkl")  # the restricted unpickler
    data = build_procedural_hand("right")
    assert raw["hands_components"].shape == (45, 45)
    np.testing.assert_array_equal(raw["hands_components"], data.hands_components)
    np.testing.assert_array_equal(raw["hands_mean"], data.hands_mean)
    comps, mean, path = mano_components("left", mano_dir, "test")
    assert path.name == "MANO_LEFT.pkl" and comps.shape == (45, 45)


def test_missing_mano_files_say_they_are_needed(tmp_path, monkeypatch):
    monkeypatch.delenv("DYTACT_MANO_DIR", raising=False)
    with pytest.raises(HandModelError, match=r"official MANO model files are needed.*--mano-dir"):
        mano_components("right", None, "DexYCB x")
    with pytest.raises(HandModelError, match=r"MANO_RIGHT\.pkl: MANO model file does not exist"):
        mano_components("right", tmp_path, "DexYCB x")


def test_camera_to_world_inverts_to_world_to_camera():
    R = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    t = np.array([0.1, -0.4, 1.2])
    Rw, tw = invert_rigid(R, t)
    X = np.array([0.2, 0.3, -0.1])
    np.testing.assert_allclose(Rw @ (R @ X + t) + tw, X, atol=1e-15)
    # the camera centre is the camera-to-world translation
    cam = Camera(name="c", K=np.eye(3), R=Rw, t=tw, width=4, height=4)
    np.testing.assert_allclose(cam.center, t, atol=1e-15)


def test_quaternion_orders():
    s = np.sqrt(0.5)
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(quat_xyzw_to_matrix(np.array([0.0, 0.0, s, s])), Rz90, atol=1e-15)
    np.testing.assert_allclose(quat_wxyz_to_matrix(np.array([s, 0.0, 0.0, s])), Rz90, atol=1e-15)
    # read in the wrong order, the same numbers are another rotation
    assert np.abs(quat_wxyz_to_matrix(np.array([0.0, 0.0, s, s])) - Rz90).max() > 0.5
    q = Rotation.random(5, random_state=1).as_quat()
    np.testing.assert_allclose(quat_wxyz_to_matrix(q[:, [3, 0, 1, 2]]), quat_xyzw_to_matrix(q), atol=1e-15)


def test_opengl_camera_becomes_opencv():
    # An OpenGL camera at the origin with identity pose looks down world -z with y up.
    R_cv = opengl_to_opencv(np.eye(3))
    np.testing.assert_array_equal(R_cv[:, 2], [0, 0, -1])  # OpenCV z (forward) = world -z
    np.testing.assert_array_equal(R_cv[:, 1], [0, -1, 0])  # OpenCV y (down) = world -y
    R, t = invert_rigid(R_cv, np.zeros(3))
    cam = Camera(name="c", K=intrinsics_matrix(100, 100, 49.5, 49.5), R=R, t=t, width=100, height=100)
    uv, depth = cam.project(np.array([[0.0, 0.1, -1.0]]))  # in front, above the axis
    assert depth[0] == pytest.approx(1.0) and uv[0, 1] < 50  # above: a smaller row


def test_pixel_centre_conventions():
    # cv2 / librealsense put pixel centres at integers: ppx 319.5 is the middle of a 640-wide image.
    K = intrinsics_matrix(600.0, 601.0, 319.5, 239.5)
    assert K[0, 2] == 320.0 and K[1, 2] == 240.0
    np.testing.assert_array_equal(opencv_matrix(K)[:2, 2], [319.5, 239.5])
    cam = Camera(name="c", K=K, R=np.eye(3), t=np.zeros(3), width=640, height=480)
    half = resize_camera(cam, 320, 240)
    assert half.K[0, 2] == 160.0 and half.K[0, 0] == 300.0


def test_undistortion_gives_the_pinhole_view():
    import cv2

    w, h = 160, 120
    K = intrinsics_matrix(120.0, 120.0, 79.5, 59.5)
    dist = np.array([-0.25, 0.08, 0.002, -0.001])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ideal = (127 + 100 * np.sin(xx / 7.0) * np.cos(yy / 9.0)).astype(np.float32)
    # The distorted view: each distorted pixel shows the ideal image where its ray lands.
    pts = np.stack([xx.ravel(), yy.ravel()], axis=1)[:, None]
    und = cv2.undistortPoints(pts, opencv_matrix(K), dist, P=opencv_matrix(K)).reshape(h, w, 2)
    distorted = cv2.remap(ideal, und[..., 0].astype(np.float32), und[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    image = np.repeat(np.clip(distorted + 0.5, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    back = undistort(image, K, dist)[..., 0].astype(np.float64)
    inner = (slice(20, h - 20), slice(25, w - 25))
    err = np.abs(back[inner] - ideal[inner])
    assert err.mean() < 2.0, err.mean()
    before = np.abs(image[..., 0].astype(np.float64)[inner] - ideal[inner]).mean()
    assert before > 5 * err.mean()
    mask = np.where(image[..., 0] > 127, 255, 0).astype(np.uint8)
    assert set(np.unique(undistort(mask, K, dist, mask=True))) <= {0, 255}
    assert undistort(image, K, np.zeros(4)) is image


def test_scale_and_resolution():
    assert target_size(640, 480, 0.25, None) == (160, 120)
    assert target_size(640, 480, None, (320, 200)) == (320, 200)
    assert target_size(640, 480, None, None) == (640, 480)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="--scale"):
            target_size(640, 480, bad, None)
    with pytest.raises(ConfigError, match="not both"):
        target_size(640, 480, 0.5, (10, 10))


def test_frames_and_names():
    assert parse_frames("2:5", 10, "x") == [2, 3, 4]
    assert parse_frames(":3", 10, "x") == [0, 1, 2] and parse_frames("8:", 10, "x") == [8, 9]
    assert parse_frames(None, 10, "x") is None
    for bad in ("3", "a:b", "5:5"):
        with pytest.raises(ConfigError, match="--frames"):
            parse_frames(bad, 10, "x")
    assert longest_run(np.array([0, 1, 1, 0, 1, 1, 1, 0], bool)) == [4, 5, 6]
    assert camera_name("836212060125") == "cam_836212060125"
    assert camera_name("brics-odroid-001_cam0") == "brics_odroid_001_cam0"


def test_moving_the_world_moves_the_posed_hand(mano_dir):
    rng = np.random.default_rng(2)
    go, pose, betas, tr = rng.normal(0, 0.5, (2, 3)), rng.normal(0, 0.3, (2, 45)), rng.normal(0, 1, (2, 10)), \
        rng.normal(0, 0.1, (2, 3))
    R = Rotation.from_rotvec([0.4, 1.1, -0.3]).as_matrix()
    t = np.array([0.3, -0.1, 0.8])
    import torch

    from dytact_core.hands import load_hand_model

    root = load_hand_model("right", "mano", mano_dir=mano_dir, dtype=torch.float64).rest_joints(
        torch.as_tensor(betas))[:, 0].numpy()
    go2, tr2 = shift_mano_frame(R, t, go, tr, root)
    v = hand_vertices(mano_dir, "right", go, pose, betas, tr)
    v2 = hand_vertices(mano_dir, "right", go2, pose, betas, tr2)
    np.testing.assert_allclose(v2, v @ R.T + t, atol=1e-12)


def test_cli_formats_are_the_importers_and_register_light():
    import subprocess
    import sys

    from dytact_core.importers import FORMATS
    from dytact_core.importers.cli import _HELP

    assert tuple(_HELP) == FORMATS
    code = ("import argparse, sys; from dytact_core.importers import cli; "
            "cli.register(argparse.ArgumentParser().add_subparsers()); "
            "print(sorted(m for m in ('scipy', 'torch', 'cv2', 'trimesh') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
