from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from dytact_core.errors import CaptureError, ConfigError
from dytact_core.surfels import ObjectSurfels, init_surfel_geometry, matrix_to_quat, quat_to_matrix, surfel_normals


def _sphere_points(n: int = 400, radius: float = 0.04) -> np.ndarray:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return np.asarray(trimesh.sample.sample_surface_even(mesh, n, seed=0)[0])


def test_scale_is_mean_distance_to_three_neighbours():
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [10.0, 10, 10]])
    log_scales, _ = init_surfel_geometry(pts)
    # Point 0's three nearest others are at 1, 2 and 3.
    np.testing.assert_allclose(np.exp(log_scales[0]), [2.0, 2.0])
    ref = cKDTree(pts).query(pts, k=4)[0][:, 1:].mean(axis=1)
    np.testing.assert_allclose(np.exp(log_scales[:, 0]), ref)


def test_normals_follow_the_surface():
    pts = _sphere_points()
    _, quats = init_surfel_geometry(pts)
    normals = surfel_normals(torch.from_numpy(quats)).numpy()
    radial = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    cos = np.abs((normals * radial).sum(axis=1))
    # 8 neighbours on a sphere of 400 points span ~15 degrees: normals within ~10 degrees.
    assert np.median(cos) > 0.99 and cos.min() > 0.9


def test_plane_points_get_plane_normal():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-1, 1, (50, 2)), np.zeros((50, 1))], axis=1)
    _, quats = init_surfel_geometry(pts)
    normals = surfel_normals(torch.from_numpy(quats)).numpy()
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-9)


def test_world_applies_pose_and_pose_copy():
    pts = _sphere_points(50)
    colors = np.full((50, 3), 200, dtype=np.uint8)
    pose = np.eye(4)
    angle = 0.7
    pose[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    pose[:3, 3] = [0.1, 0.2, 0.3]
    obj = ObjectSurfels.from_points(pts, colors, num_frames=3, initial_pose=pose)
    means, quats, scales = obj.world(1)
    expected = torch.from_numpy(pts @ pose[:3, :3].T + pose[:3, 3]).float()
    torch.testing.assert_close(means, expected)
    canon_rot = quat_to_matrix(obj.params["quats"].detach())
    torch.testing.assert_close(quat_to_matrix(quats), torch.from_numpy(pose[:3, :3]).float() @ canon_rot)
    torch.testing.assert_close(scales, torch.exp(obj.params["scales"]))
    torch.testing.assert_close(obj.colors(), torch.full((50, 3), 200 / 255))
    torch.testing.assert_close(obj.opacities(), torch.full((50,), 0.1))
    torch.testing.assert_close(obj.pose_matrix(2), torch.from_numpy(pose).float())
    with torch.no_grad():
        obj.pose_trans[1] += 1.0
        obj.pose_quats[1] = matrix_to_quat(torch.eye(3))
    obj.init_pose_from_previous(2)
    torch.testing.assert_close(obj.pose_trans[2], obj.pose_trans[1])
    torch.testing.assert_close(obj.pose_quats[2], obj.pose_quats[1])


def test_world_gradients_reach_pose_and_surfels():
    obj = ObjectSurfels.from_points(_sphere_points(20), num_frames=2)
    means, quats, scales = obj.world(1)
    (means.sum() + quats[:, 1].sum() + scales.sum()).backward()
    assert obj.pose_trans.grad[1].abs().sum() > 0 and obj.pose_trans.grad[0].abs().sum() == 0
    assert obj.pose_quats.grad[1].abs().sum() > 0
    for key in ("means", "quats", "scales"):
        assert obj.params[key].grad.abs().sum() > 0


def test_several_objects_are_independent():
    a = ObjectSurfels.from_points(_sphere_points(20), num_frames=2, name="a")
    b = ObjectSurfels.from_points(_sphere_points(30) + 1.0, num_frames=2, name="b")
    with torch.no_grad():
        a.pose_trans[0] += 1.0
    assert b.world(0)[0].shape == (30, 3)
    torch.testing.assert_close(b.world(0)[0], b.params["means"])


def test_object_errors():
    with pytest.raises(CaptureError, match="has 3 points, need at least 4"):
        ObjectSurfels.from_points(np.zeros((3, 3)))
    with pytest.raises(CaptureError, match=r"must be \[M, 3\]"):
        ObjectSurfels.from_points(np.zeros((5, 2)))
    with pytest.raises(CaptureError, match="non-finite"):
        ObjectSurfels.from_points(np.full((5, 3), np.nan))
    with pytest.raises(CaptureError, match="object_colors"):
        ObjectSurfels.from_points(_sphere_points(10), colors=np.zeros((9, 3), np.uint8))
    with pytest.raises(CaptureError, match="initial_pose"):
        ObjectSurfels.from_points(_sphere_points(10), num_frames=2, initial_pose=np.eye(3))
    obj = ObjectSurfels.from_points(_sphere_points(10), num_frames=2)
    with pytest.raises(ConfigError, match="frame 0 has no previous"):
        obj.init_pose_from_previous(0)
    with pytest.raises(ConfigError, match=r"frame 5 outside \[0, 2\)"):
        obj.world(5)


def test_object_constructor_errors():
    means, quats, scales, colors = torch.zeros(4, 3), torch.zeros(4, 4), torch.zeros(4, 2), torch.zeros(4, 3)
    with pytest.raises(ConfigError, match=r"expected means \[N, 3\], quats \[N, 4\]"):
        ObjectSurfels(means, quats[:3], scales, colors, num_frames=1)
    with pytest.raises(ConfigError, match="'num_frames' must be >= 1"):
        ObjectSurfels(means, quats, scales, colors, num_frames=0)
    with pytest.raises(ConfigError, match="'init_opacity' must be in"):
        ObjectSurfels(means, quats, scales, colors, num_frames=1, init_opacity=0.0)
    with pytest.raises(ConfigError, match=r"expected pose_quats \[2, 4\]"):
        ObjectSurfels(means, quats, scales, colors, num_frames=2, pose_quats=torch.zeros(3, 4))
