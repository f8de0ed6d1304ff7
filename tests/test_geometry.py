from __future__ import annotations

import numpy as np
import pytest
import trimesh

from dytact_core.errors import ConfigError
from dytact_core.geometry import MeshDistance, closest_point_on_triangles


def _brute_closest(p, a, b, c, n=400):
    """Dense barycentric sampling of the triangle: an obviously correct upper bound."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    pts = a + np.outer(u, b - a) + np.outer(v, c - a)
    return pts[np.argmin(np.linalg.norm(pts - p, axis=1))]


def test_closest_point_matches_dense_sampling_in_every_region():
    rng = np.random.default_rng(0)
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.2, 0.8, 0])
    pts = rng.uniform(-1, 2, size=(60, 3))
    got = closest_point_on_triangles(pts, *(np.repeat(x[None], len(pts), 0) for x in (a, b, c)))
    for p, g in zip(pts, got):
        ref = _brute_closest(p, a, b, c)
        # The sampling grid has spacing 1/400, so the reference distance is
        # within ~2.5e-3 of the true one; ours must never be worse than it.
        assert np.linalg.norm(p - g) <= np.linalg.norm(p - ref) + 1e-12
        assert np.linalg.norm(p - g) >= np.linalg.norm(p - ref) - 3e-3


def test_degenerate_triangle_gives_segment_distance():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[2.0, 0, 0]])
    p = np.array([[0.5, 1.0, 0.0]])
    np.testing.assert_allclose(closest_point_on_triangles(p, a, b, c), [[0.5, 0.0, 0.0]], atol=1e-12)


def _all_faces_distance(mesh, pts):
    """Brute force: the exact triangle distance to every face, then the minimum."""
    tri = mesh.vertices[mesh.faces]
    out = []
    for p in pts:
        q = np.repeat(p[None], len(tri), 0)
        cp = closest_point_on_triangles(q, tri[:, 0], tri[:, 1], tri[:, 2])
        out.append(np.linalg.norm(cp - q, axis=1).min())
    return np.array(out)


@pytest.mark.parametrize("tau", [0.006, 0.015])
def test_mesh_distance_matches_brute_force_and_trimesh_below_threshold(tau):
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = dirs * rng.uniform(0.03, 0.07, size=(500, 1))
    ours = MeshDistance(mesh.vertices, mesh.faces, tau)(pts)
    brute = _all_faces_distance(mesh, pts)
    below = brute < tau
    assert below.sum() > 50 and (~below).sum() > 50
    # The KD-tree only prunes triangles that cannot be within tau: identical minima.
    np.testing.assert_array_equal(ours[below], brute[below])
    assert np.all(np.isinf(ours[~below]))
    # trimesh's candidate search occasionally misses the nearest face (seen: 3e-6 m
    # too far at one of 162 points), so it is only a loose, independent check.
    _, ref, _ = trimesh.proximity.closest_point(mesh, pts)
    np.testing.assert_allclose(ours[below], ref[below], rtol=0, atol=1e-5)
    assert np.all(ours[below] <= ref[below] + 1e-12)


def test_mesh_distance_with_long_triangles_matches_brute_force():
    # A cylinder's caps are fans of 4 cm triangles: the index subdivides them.
    mesh = trimesh.creation.cylinder(radius=0.04, height=0.03, sections=24)
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.05, 0.05, size=(400, 3))
    pts[:, 2] = rng.choice([-1, 1], 400) * rng.uniform(0.012, 0.02, 400)  # near the caps
    md = MeshDistance(mesh.vertices, mesh.faces, 0.006)
    assert len(md.faces) > len(mesh.faces)
    brute = _all_faces_distance(mesh, pts)
    below = brute < 0.006
    assert below.sum() > 50
    np.testing.assert_allclose(md(pts)[below], brute[below], rtol=0, atol=1e-12)
    assert np.all(np.isinf(md(pts)[~below]))


def test_mesh_distance_invariant_under_rigid_motion():
    mesh = trimesh.creation.box(extents=(0.04, 0.03, 0.02))
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.03, 0.03, size=(200, 3))
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    t = np.array([0.3, -0.1, 0.2])
    d0 = MeshDistance(mesh.vertices, mesh.faces, 0.01)(pts)
    d1 = MeshDistance(mesh.vertices @ R.T + t, mesh.faces, 0.01)(pts @ R.T + t)
    np.testing.assert_allclose(d0, d1, atol=1e-12)


def test_empty_and_far_points():
    mesh = trimesh.creation.box(extents=(1, 1, 1))
    md = MeshDistance(mesh.vertices, mesh.faces, 0.01)
    assert md(np.zeros((0, 3))).shape == (0,)
    assert np.isinf(md(np.array([[10.0, 0, 0]]))).all()


def test_bad_mesh_raises():
    with pytest.raises(ConfigError, match=r"faces must be a non-empty \(F, 3\)"):
        MeshDistance(np.zeros((3, 3)), np.zeros((0, 3)), 0.01)
    with pytest.raises(ConfigError, match=r"max_distance must be positive, got 0"):
        MeshDistance(np.eye(3), [[0, 1, 2]], 0)
