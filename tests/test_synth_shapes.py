"""Exact object distances against trimesh's mesh queries and finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from dytact_core.errors import ConfigError
from dytact_core.synth.shapes import OBJECT_NAMES, cylinder_sdf, make_object, sample_surface


def _points_around(shape, n, rng):
    return rng.uniform(-1, 1, size=(n, 3)) * np.array([0.07, 0.07, shape.half_height + 0.03])


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_mesh_is_closed_outward_and_inscribed(name):
    shape = make_object(name)
    mesh = trimesh.Trimesh(shape.vertices, shape.faces, process=False)
    assert mesh.is_winding_consistent and mesh.volume > 0
    pts, _ = sample_surface(shape, 4000, np.random.default_rng(0))
    for p in (shape.vertices, pts):
        d = shape.signed_distance(p)[0]
        assert d.max() < (1e-12 if shape.inscribed else shape.mesh_tolerance)
        deep = d < -shape.mesh_tolerance
        if name == "mug":
            # The handle's mesh continues inside the body, hidden by the union.
            assert np.all(cylinder_sdf(p[deep], 0.037, 0.045)[0] < 0)
        else:
            assert not deep.any()
    np.testing.assert_allclose(shape.signed_distance(shape.vertices)[0][:10], 0.0, atol=1e-12)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_distance_outside_matches_trimesh(name):
    shape = make_object(name)
    mesh = trimesh.Trimesh(shape.vertices, shape.faces, process=False)
    rng = np.random.default_rng(1)
    pts = _points_around(shape, 3000, rng)
    sd, _ = shape.signed_distance(pts)
    out = sd > 2 * shape.mesh_tolerance
    assert out.sum() > 500
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[out])
    # An inscribed mesh is farther from outside points than the exact surface;
    # any mesh differs from it by at most its tessellation error.
    assert np.all(dist >= sd[out] - (1e-12 if shape.inscribed else shape.mesh_tolerance))
    assert np.all(dist <= sd[out] + shape.mesh_tolerance)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_sign_matches_trimesh_contains(name):
    shape = make_object(name)
    rng = np.random.default_rng(2)
    pts = _points_around(shape, 2000, rng)
    sd, _ = shape.signed_distance(pts)
    clear = np.abs(sd) > 2 * shape.mesh_tolerance  # away from the tessellation band
    # The mug is two overlapping closed meshes: a point is inside if inside either.
    body = trimesh.Trimesh(shape.vertices, shape.faces, process=False).split(only_watertight=False)
    inside = np.zeros(len(pts), dtype=bool)
    for part in body:
        inside |= part.contains(pts)
    np.testing.assert_array_equal(sd[clear] < 0, inside[clear])


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_gradient_is_unit_and_matches_finite_differences(name):
    shape = make_object(name)
    rng = np.random.default_rng(3)
    pts = _points_around(shape, 400, rng)
    sd, g = shape.signed_distance(pts)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)
    h = 1e-7
    fd = np.stack([(shape.signed_distance(pts + h * e)[0] - shape.signed_distance(pts - h * e)[0]) / (2 * h)
                   for e in np.eye(3)], axis=1)
    # The SDF has kinks (medial axis, box edges); compare where it is smooth.
    smooth = np.linalg.norm(fd, axis=1) > 1 - 1e-6
    assert smooth.mean() > 0.9
    np.testing.assert_allclose(fd[smooth], g[smooth], atol=1e-5)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_push_out_lands_on_the_surface(name):
    shape = make_object(name)
    rng = np.random.default_rng(4)
    pts = _points_around(shape, 2000, rng)
    sd, _ = shape.signed_distance(pts)
    moved = shape.push_out(pts)
    sd_new, _ = shape.signed_distance(moved)
    inside = sd < 0
    np.testing.assert_allclose(sd_new[inside], 0.0, atol=1e-12)
    np.testing.assert_array_equal(moved[~inside], pts[~inside])
    if name != "mug":  # exact SDF: the move is the shortest one, |sdf|
        np.testing.assert_allclose(np.linalg.norm(moved - pts, axis=1)[inside], -sd[inside], atol=1e-12)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_albedo_is_patterned(name):
    shape = make_object(name)
    pts, _ = sample_surface(shape, 2000, np.random.default_rng(5))
    a = shape.albedo(pts)
    assert a.shape == (2000, 3) and a.min() >= 0 and a.max() <= 1
    assert np.ptp(a, axis=0).max() > 0.3  # two contrasting colours, not a flat fill


def test_unknown_object_is_rejected():
    with pytest.raises(ConfigError, match="field 'object' is 'teapot'"):
        make_object("teapot")
