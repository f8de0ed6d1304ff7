from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from dytact_core.contact import (
    AccumulatedContact,
    ContactAccumulator,
    InstantContact,
    contact_values,
    face_samples,
    frame_maps,
    instant_contacts,
    nearest_bruteforce,
    nearest_kdtree,
    surface_distance_bruteforce,
    surface_distance_kdtree,
)
from dytact_core.errors import ConfigError


def _clouds(p: int = 700, m: int = 900, seed: int = 0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(p, 3)) * 0.03, rng.normal(size=(m, 3)) * 0.03 + 0.01


def _assert_same_nearest(query, reference, result_a, result_b):
    """Same distances; indices equal except at exact ties, where both are nearest."""
    (da, ia), (db, ib) = result_a, result_b
    # Both are sqrt of the same float64 sum of squares: equal up to the last bit or two.
    np.testing.assert_allclose(da, db, rtol=1e-14, atol=0)
    differ = ia != ib
    if differ.any():
        alt = np.linalg.norm(query[differ] - reference[ib[differ]], axis=1)
        np.testing.assert_allclose(alt, da[differ], rtol=1e-14, atol=0)


@pytest.mark.parametrize("chunk", [1, 64, 4096])
def test_kdtree_matches_bruteforce(chunk):
    q, r = _clouds()
    kd = nearest_kdtree(q, r)
    brute = nearest_bruteforce(q, r, chunk=chunk)
    _assert_same_nearest(q, r, kd, brute)
    assert np.array_equal(kd[1], brute[1])  # random float64 points: no ties
    ref = np.linalg.norm(q[:, None] - r[None], axis=-1)
    np.testing.assert_allclose(kd[0], ref.min(axis=1), rtol=1e-14)


def test_ties_are_both_nearest():
    # Query at the origin, references at +-1 on each axis: six ties.
    r = np.concatenate([np.eye(3), -np.eye(3)])
    q = np.zeros((1, 3))
    kd, brute = nearest_kdtree(q, r), nearest_bruteforce(q, r)
    _assert_same_nearest(q, r, kd, brute)
    assert brute[1][0] == 0 and kd[0][0] == 1.0


def test_grid_points_with_many_ties():
    g = np.stack(np.meshgrid(*[np.arange(5.0) * 0.002] * 3, indexing="ij"), -1).reshape(-1, 3)
    q = g[::7] + 0.001
    _assert_same_nearest(q, g, nearest_kdtree(q, g), nearest_bruteforce(q, g))


def test_rigid_and_permutation_invariance():
    q, r = _clouds(200, 300, seed=1)
    d0, i0 = nearest_kdtree(q, r)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(2).random(3))[:3, :3]
    shift = np.array([0.5, -1.0, 2.0])
    d1, i1 = nearest_kdtree(q @ rot.T + shift, r @ rot.T + shift)
    np.testing.assert_allclose(d1, d0, rtol=1e-9)
    assert np.array_equal(i1, i0)
    pq, pr = np.random.default_rng(3).permutation(200), np.random.default_rng(4).permutation(300)
    d2, i2 = nearest_kdtree(q[pq], r[pr])
    np.testing.assert_array_equal(d2, d0[pq])
    assert np.array_equal(pr[i2], i0[pq])


def test_empty_hand_set():
    d, i = nearest_kdtree(np.zeros((0, 3)), np.ones((5, 3)))
    assert d.shape == (0,) and i.shape == (0,)
    contact, values = instant_contacts(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.ones((5, 3)), "left", 7)
    assert len(contact) == 0 and values.shape == (0,) and contact.stamp_ns == 7


def test_empty_object_set():
    for search in (nearest_kdtree, nearest_bruteforce):
        d, i = search(np.zeros((3, 3)), np.zeros((0, 3)))
        assert np.all(np.isinf(d)) and np.all(i == -1)
    contact, values = instant_contacts(np.zeros((3, 3)), np.eye(3), [0, 1, 2], np.zeros((0, 3)), "right", 0)
    assert len(contact) == 0 and np.all(values == 0)


def test_single_point():
    d, i = nearest_kdtree(np.zeros((1, 3)), np.array([[0.0, 0.003, 0.0]]))
    assert i.tolist() == [0] and d[0] == pytest.approx(0.003)
    contact, values = instant_contacts(np.zeros((1, 3)), [[0.0, 0.0, 1.0]], [4], [[0.0, 0.003, 0.0]], "right", 5)
    assert len(contact) == 1 and contact.face_id.tolist() == [4]
    assert values[0] == pytest.approx(0.25) and contact.value[0] == pytest.approx(0.25)


def test_far_apart_sets_have_no_contact():
    q, r = _clouds(50, 50)
    contact, values = instant_contacts(q, q, np.zeros(50), r + 10.0, "left", 0)
    assert len(contact) == 0 and np.all(values == 0)


def test_contact_value_by_hand():
    np.testing.assert_allclose(contact_values([0.0, 0.001, 0.004, 0.01, np.inf]), [1.0, 0.75, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(contact_values([0.001], tau=0.002), [0.5])


def test_instant_contacts_selects_close_surfels_and_methods_agree():
    # Distances to the object surfel: 1 mm, 3 mm, 11 mm, 4.5 mm.
    hand = np.array([[0.0, 0, 0], [0.0, 0, 0.002], [0.0, 0, 0.01], [0.0, 0, 0.0035]])
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    obj = np.array([[0.0, 0.0, -0.001]])
    for method in ("kdtree", "bruteforce"):
        contact, values = instant_contacts(hand, normals, [3, 1, 2, 0], obj, "right", 123, method=method)
        assert contact.surfel_index.tolist() == [0, 1]
        assert contact.face_id.tolist() == [3, 1]
        np.testing.assert_allclose(contact.distance, [0.001, 0.003])
        np.testing.assert_allclose(values, [0.75, 0.25, 0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(contact.positions, hand[:2])


def test_instant_contact_round_trip():
    contact, _ = instant_contacts(np.zeros((2, 3)), np.eye(3)[:2], [1, 2], np.zeros((1, 3)), "left", 10**18)
    back = InstantContact.from_dict(json.loads(json.dumps(contact.to_dict())))
    for name in ("positions", "normals", "distance", "value", "face_id", "surfel_index"):
        np.testing.assert_array_equal(getattr(back, name), getattr(contact, name))
    assert back.side == "left" and back.stamp_ns == 10**18


def test_frame_maps_by_hand():
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    face_ids = np.array([0, 0, 1])
    values = np.array([1.0, 0.5, 0.2])
    per_face, per_vertex = frame_maps(face_ids, values, faces, 5)
    np.testing.assert_allclose(per_face, [0.75, 0.2])
    # v0: surfels 0, 1; v1, v2: all three; v3: surfel 2; v4: none.
    np.testing.assert_allclose(per_vertex, [0.75, 1.7 / 3, 1.7 / 3, 0.2, 0.0])
    per_face, per_vertex = frame_maps(face_ids, values, faces, 5, reduce="max")
    np.testing.assert_allclose(per_face, [1.0, 0.2])
    np.testing.assert_allclose(per_vertex, [1.0, 1.0, 1.0, 0.2, 0.0])


def test_corner_maps_take_each_vertex_value_at_the_vertex():
    rng = np.random.default_rng(3)
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.01)
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    points, _, face_ids = face_samples(verts, faces)
    obj = rng.normal(size=(50, 3)) * 0.01 + np.array([0.012, 0.0, 0.0])
    values = contact_values(nearest_bruteforce(points, obj)[0], 0.004)
    per_face, per_vertex = frame_maps(face_ids, values, faces, len(verts), reduce="corners")
    # The slow reference: each vertex's own contact value, and each face's mean over its six samples.
    at_vertex = contact_values(np.array([np.linalg.norm(obj - v, axis=1).min() for v in verts]), 0.004)
    np.testing.assert_allclose(per_vertex, at_vertex, rtol=0, atol=1e-12)
    np.testing.assert_allclose(per_face, [values[6 * f:6 * f + 6].mean() for f in range(len(faces))])
    assert 0 < (per_vertex > 0).sum() < len(verts)
    # The face-mean rule spreads the same contact over more vertices.
    spread = frame_maps(face_ids, values, faces, len(verts))[1]
    assert (spread > 0).sum() > (per_vertex > 0).sum()
    acc = ContactAccumulator(faces, len(verts), "right", reduce="corners")
    acc.add(face_ids, values)
    acc.add(face_ids, values)
    np.testing.assert_allclose(acc.result().per_vertex, 2 * at_vertex, atol=1e-12)


def test_corner_maps_need_face_samples():
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    with pytest.raises(ConfigError, match="reduce 'corners' needs the 6 face samples of each of the 2 faces"):
        frame_maps([0, 0, 1], [1.0, 0.5, 0.2], faces, 4, reduce="corners")
    with pytest.raises(ConfigError, match="reduce 'corners' needs"):
        frame_maps(np.repeat([1, 0], 6), np.zeros(12), faces, 4, reduce="corners")


def test_accumulator_sums_frames_and_round_trips():
    faces = torch.tensor([[0, 1, 2], [1, 2, 3]])
    acc = ContactAccumulator(faces, 4, "right")
    acc.add(torch.tensor([0, 1]), torch.tensor([1.0, 0.0]))
    acc.add([0, 1], [0.0, 0.5])
    acc.add([0, 1], [0.0, 0.0])
    res = acc.result()
    assert res.num_frames == 3
    np.testing.assert_allclose(res.per_face, [1.0, 0.5])
    np.testing.assert_allclose(res.per_vertex, [1.0, 0.75, 0.75, 0.5])
    assert res.frames_in_contact.tolist() == [1, 2, 2, 1]
    back = AccumulatedContact.from_dict(json.loads(json.dumps(res.to_dict())))
    np.testing.assert_array_equal(back.per_vertex, res.per_vertex)
    assert back.num_frames == 3 and back.side == "right"


def test_accumulation_is_invariant_to_surfel_order():
    rng = np.random.default_rng(0)
    faces = trimesh.creation.icosphere(subdivisions=1).faces
    face_ids = rng.integers(0, len(faces), 300)
    values = rng.random(300) * (rng.random(300) < 0.3)
    perm = rng.permutation(300)
    a = frame_maps(face_ids, values, faces, 42)
    b = frame_maps(face_ids[perm], values[perm], faces, 42)
    np.testing.assert_allclose(a[0], b[0], rtol=1e-12)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-12)


def test_contact_errors():
    with pytest.raises(ConfigError, match=r"query must be \[P, 3\]"):
        nearest_kdtree(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ConfigError, match="non-finite"):
        nearest_bruteforce(np.full((1, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ConfigError, match="chunk must be >= 1"):
        nearest_bruteforce(np.zeros((1, 3)), np.zeros((3, 3)), chunk=0)
    with pytest.raises(ConfigError, match="tau must be positive"):
        contact_values([0.1], tau=0.0)
    with pytest.raises(ConfigError, match="side must be"):
        instant_contacts(np.zeros((1, 3)), np.zeros((1, 3)), [0], np.zeros((1, 3)), "both", 0)
    with pytest.raises(ConfigError, match="method must be"):
        instant_contacts(np.zeros((1, 3)), np.zeros((1, 3)), [0], np.zeros((1, 3)), "left", 0, method="octree")
    with pytest.raises(ConfigError, match=r"face_ids must be \[1\]"):
        instant_contacts(np.zeros((1, 3)), np.zeros((1, 3)), [0, 1], np.zeros((1, 3)), "left", 0)
    with pytest.raises(ConfigError, match="outside 1 faces"):
        frame_maps([3], [1.0], [[0, 1, 2]], 3)
    with pytest.raises(ConfigError, match="num_vertices is 2"):
        frame_maps([0], [1.0], [[0, 1, 2]], 2)
    with pytest.raises(ConfigError, match="reduce must be"):
        ContactAccumulator([[0, 1, 2]], 3, "left", reduce="sum")
    with pytest.raises(ConfigError, match="missing field"):
        AccumulatedContact.from_dict({"side": "left"})


def test_more_contact_errors():
    with pytest.raises(ConfigError, match="InstantContact.from_dict: missing field"):
        InstantContact.from_dict({"side": "left"})
    with pytest.raises(ConfigError, match="hand_normals has 1 rows, hand_means has 2"):
        instant_contacts(np.zeros((2, 3)), np.zeros((1, 3)), [0, 0], np.zeros((1, 3)), "left", 0)
    with pytest.raises(ConfigError, match=r"frame_maps: faces must be \[F, 3\]"):
        frame_maps([0], [1.0], [0, 1, 2], 3)
    with pytest.raises(ConfigError, match="frame_maps: reduce must be"):
        frame_maps([0], [1.0], [[0, 1, 2]], 3, reduce="sum")
    with pytest.raises(ConfigError, match="ContactAccumulator: side must be"):
        ContactAccumulator([[0, 1, 2]], 3, "both")
    with pytest.raises(ConfigError, match=r"ContactAccumulator: faces must be \[F, 3\]"):
        ContactAccumulator([0, 1, 2], 3, "left")


# -- distance to the object surfels' disks -----------------------------------------
def _disks(m: int = 600, seed: int = 1):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(m, 3)) * 0.03
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    radii = rng.uniform(0.0, 0.002, size=m)
    return centres, normals, radii


def test_surface_distance_kdtree_with_every_neighbour_matches_bruteforce():
    query, _ = _clouds(p=300)
    centres, normals, radii = _disks()
    fast = surface_distance_kdtree(query, centres, normals, radii, k=len(centres))
    slow = surface_distance_bruteforce(query, centres, normals, radii, chunk=37)
    # The same float64 formula on the same pairs; only the order of the min differs.
    np.testing.assert_allclose(fast, slow, rtol=1e-12, atol=0)


def test_surface_distance_kdtree_default_k_matches_bruteforce_on_small_disks():
    # Disks much smaller than their spacing: the nearest disk is among the 8 nearest centres.
    query, _ = _clouds(p=300)
    centres, normals, _ = _disks()
    radii = np.full(len(centres), 1e-4)
    np.testing.assert_allclose(surface_distance_kdtree(query, centres, normals, radii),
                               surface_distance_bruteforce(query, centres, normals, radii), rtol=1e-12, atol=0)


def test_surface_distance_by_hand():
    # One disk of radius 2 mm in the z = 0 plane at the origin.
    centres, normals, radii = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.array([0.002])
    query = np.array([[0.001, 0.0, 0.0],      # on the disk
                      [0.001, 0.0, -0.003],   # 3 mm below it
                      [0.005, 0.0, 0.0],      # 3 mm beyond its rim, in its plane
                      [0.0, 0.006, 0.004]])   # 4 mm beyond the rim, 4 mm above
    expected = [0.0, 0.003, 0.003, np.hypot(0.004, 0.004)]
    for fn in (surface_distance_kdtree, surface_distance_bruteforce):
        np.testing.assert_allclose(fn(query, centres, normals, radii), expected, atol=1e-15)


def test_surface_distance_with_zero_radii_is_the_centre_distance():
    query, ref = _clouds(p=200, m=300)
    normals = np.tile([0.0, 1.0, 0.0], (len(ref), 1))
    np.testing.assert_allclose(surface_distance_bruteforce(query, ref, normals, np.zeros(len(ref))),
                               nearest_kdtree(query, ref)[0], rtol=1e-12)


def test_surface_distance_empty_and_errors():
    centres, normals, radii = _disks(m=5)
    assert np.all(np.isinf(surface_distance_kdtree(np.zeros((3, 3)), np.zeros((0, 3)), np.zeros((0, 3)),
                                                   np.zeros(0))))
    assert surface_distance_bruteforce(np.zeros((0, 3)), centres, normals, radii).shape == (0,)
    with pytest.raises(ConfigError, match=r"normals must match centres"):
        surface_distance_kdtree(np.zeros((1, 3)), centres, normals[:2], radii)
    with pytest.raises(ConfigError, match=r"radii must be finite and >= 0"):
        surface_distance_kdtree(np.zeros((1, 3)), centres, normals, -radii)
    with pytest.raises(ConfigError, match=r"k must be >= 1, got 0"):
        surface_distance_kdtree(np.zeros((1, 3)), centres, normals, radii, k=0)
    with pytest.raises(ConfigError, match=r"give both object_normals and object_radii"):
        instant_contacts(np.zeros((1, 3)), np.zeros((1, 3)), [0], centres, "right", 0, object_normals=normals)


def test_instant_contacts_on_disks_reach_between_centres():
    # Two disks of radius 3 mm, 6 mm apart: a hand point midway, 1 mm above their
    # plane, is 3.2 mm from either centre but 1 mm from the surface they cover.
    centres = np.array([[-0.003, 0.0, 0.0], [0.003, 0.0, 0.0]])
    normals = np.tile([0.0, 0.0, 1.0], (2, 1))
    hand = np.array([[0.0, 0.0, 0.001]])
    _, by_centre = instant_contacts(hand, normals[:1], [0], centres, "left", 0)
    for method in ("kdtree", "bruteforce"):
        contact, by_disk = instant_contacts(hand, normals[:1], [0], centres, "left", 0, method=method,
                                            object_normals=normals, object_radii=[0.003, 0.003])
        np.testing.assert_allclose(contact.distance, [0.001])
        np.testing.assert_allclose(by_disk, [0.75])
    np.testing.assert_allclose(by_centre, [1 - np.hypot(0.003, 0.001) / 0.004])
