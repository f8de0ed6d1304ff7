from __future__ import annotations

import numpy as np
import pytest

from dytact_core.cameras import (
    Camera,
    dome_rig,
    intrinsics,
    load_cameras,
    look_at,
    save_cameras,
)
from dytact_core.errors import CalibrationError


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def test_project_matches_manual_pinhole():
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0.0, 320.0], [0.0, 480.0, 240.0], [0.0, 0.0, 1.0]])
    R = _random_rotation(rng)
    t = np.array([0.1, -0.2, 1.5])
    cam = Camera("c", K, R, t, 640, 480)
    pts = rng.normal(size=(50, 3)) * 0.1
    uv, z = cam.project(pts)
    for p, (u, v), d in zip(pts, uv, z):
        x, y, zz = R @ p + t
        assert d == pytest.approx(zz)
        assert u == pytest.approx(500.0 * x / zz + 320.0)
        assert v == pytest.approx(480.0 * y / zz + 240.0)


def test_unproject_inverts_project():
    rng = np.random.default_rng(1)
    cam = Camera("c", intrinsics(40, 200, 100), _random_rotation(rng), [0, 0, 2.0], 200, 100)
    pts = rng.normal(size=(20, 3)) * 0.2
    uv, z = cam.project(pts)
    np.testing.assert_allclose(cam.unproject(uv, z), pts, atol=1e-12)


def test_points_behind_camera_project_to_nan():
    cam = Camera("c", intrinsics(60, 10, 10), np.eye(3), [0, 0, 0], 10, 10)
    uv, z = cam.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert np.isnan(uv[0]).all() and z[0] < 0
    np.testing.assert_allclose(uv[1], [5.0, 5.0])


def test_look_at_puts_target_at_principal_point_and_up_is_image_up():
    K = intrinsics(45, 64, 48)
    cam = look_at("c", [1.0, 2.0, 0.5], [0.0, 0.0, 0.1], K, 64, 48)
    uv, z = cam.project(np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.3]]))
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-9)
    assert z[0] > 0
    assert uv[1, 1] < uv[0, 1]  # world +z appears higher in the image (smaller v)
    np.testing.assert_allclose(cam.center, [1.0, 2.0, 0.5], atol=1e-12)


def test_dome_rig_cameras_see_target_from_distinct_positions():
    cams = dome_rig(8, 0.6, target=(0.1, 0.0, 0.2), width=96, height=64)
    centers = np.stack([c.center for c in cams])
    np.testing.assert_allclose(np.linalg.norm(centers - [0.1, 0.0, 0.2], axis=1), 0.6)
    assert len({c.name for c in cams}) == 8
    assert (centers[:, 2] > 0.2).all()  # all above the target
    for c in cams:
        uv, _ = c.project(np.array([0.1, 0.0, 0.2]))
        np.testing.assert_allclose(uv, [48.0, 32.0], atol=1e-9)


def test_json_round_trip(tmp_path):
    cams = dome_rig(3, 1.0)
    save_cameras(cams, tmp_path / "cameras.json")
    back = load_cameras(tmp_path / "cameras.json")
    assert [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
        assert (a.width, a.height) == (b.width, b.height)


def test_rejects_non_rotation():
    with pytest.raises(CalibrationError, match=r"field 'R' is not a rotation"):
        Camera("bad", intrinsics(60, 10, 10), np.diag([1.0, 1.0, 2.0]), [0, 0, 0], 10, 10)
    with pytest.raises(CalibrationError, match=r"det = -1"):
        Camera("mirror", intrinsics(60, 10, 10), np.diag([1.0, 1.0, -1.0]), [0, 0, 0], 10, 10)


def test_rejects_negative_focal_length():
    K = intrinsics(60, 10, 10)
    K[0, 0] = -K[0, 0]
    with pytest.raises(CalibrationError, match=r"'cam7'.*non-positive focal length fx=-"):
        Camera("cam7", K, np.eye(3), [0, 0, 0], 10, 10)


@pytest.mark.parametrize("width,height", [(0, 10), (10, 0), (-3, 10), (10.5, 10)])
def test_rejects_bad_size(width, height):
    with pytest.raises(CalibrationError, match=r"must be a positive integer"):
        Camera("c", intrinsics(60, 10, 10), np.eye(3), [0, 0, 0], width, height)


def test_rejects_wrong_shapes_and_nan():
    with pytest.raises(CalibrationError, match=r"field 't' has shape \(2,\)"):
        Camera("c", intrinsics(60, 10, 10), np.eye(3), [0, 0], 10, 10)
    with pytest.raises(CalibrationError, match=r"field 'K' has non-finite"):
        Camera("c", np.full((3, 3), np.nan), np.eye(3), [0, 0, 0], 10, 10)


def test_load_errors_name_the_file_and_entry(tmp_path):
    missing = tmp_path / "nope.json"
    with pytest.raises(CalibrationError, match=r"nope.json: camera file does not exist"):
        load_cameras(missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match=r"bad.json: not valid JSON"):
        load_cameras(bad)
    partial = tmp_path / "partial.json"
    partial.write_text('{"cameras": [{"name": "a", "width": 4}]}')
    with pytest.raises(CalibrationError, match=r"partial.json: cameras\[0\]: camera entry is missing field\(s\)"):
        load_cameras(partial)
    dup = tmp_path / "dup.json"
    save_cameras(dome_rig(2, 1.0, prefix="same", start=0), dup)
    text = dup.read_text().replace("same1", "same0")
    dup.write_text(text)
    with pytest.raises(CalibrationError, match=r"dup.json: camera names are not unique"):
        load_cameras(dup)
