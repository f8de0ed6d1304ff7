"""True-hand detail, soft tissue and the grasp search of the synthesizer."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import trimesh

from dytact_core.synth.generate import _subject
from dytact_core.synth.scenario import OPEN_CLOSURE, GraspPlanner, split_frames, table_pose
from dytact_core.synth.shapes import make_object
from dytact_core.synth.true_hand import hand_frame, press_against, skin_albedo, vertex_normals
from dytact_core.errors import ConfigError

BETAS = np.array([0.8, -0.5, 0.4, 0.0, 0.3, 0.1, 0.5, 0.4, 0.1, 0.6])


@lru_cache(maxsize=None)
def subject(side="right"):
    return _subject(side, BETAS)


def test_vertex_normals_match_a_face_loop():
    m = trimesh.creation.icosphere(2)
    v = m.vertices * [1.0, 0.7, 1.3]
    ref = np.zeros_like(v)
    for a, b, c in m.faces:  # slow reference: add each face's area-weighted normal to its corners
        n = np.cross(v[b] - v[a], v[c] - v[a])
        ref[[a, b, c]] += n
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(vertex_normals(v, m.faces), ref, atol=1e-12)
    batch = vertex_normals(np.stack([v, 2 * v]), m.faces)
    np.testing.assert_allclose(batch[1], ref, atol=1e-12)


def test_detail_is_smooth_local_and_beyond_the_template():
    h = subject()
    off = h.offsets
    assert 1.0e-3 < off.max() < 3.0e-3 and off.min() >= 0
    rest, joints = h.evaluator.rest(BETAS)
    dominant = np.argmax(h.evaluator.weights, axis=1)
    # Pads sit on the fingertips and knuckles; the palm centre is untouched.
    tips = np.isin(dominant, (3, 6, 9, 12, 15))
    assert off[tips].max() > 1.2e-3
    palm_centre = 0.5 * (joints[0] + joints[[1, 4, 7, 10]].mean(axis=0))
    near_palm = np.linalg.norm(rest - palm_centre, axis=1) < 0.015
    assert off[near_palm].max() < 2e-4
    # Smooth: neighbouring vertices differ by a fraction of the bump height.
    edges = h.evaluator.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert np.abs(off[edges[:, 0]] - off[edges[:, 1]]).max() < 0.6 * off.max()


def test_left_hand_is_the_mirror():
    right, left = subject("right"), subject("left")
    np.testing.assert_allclose(left.offsets, right.offsets, atol=1e-12)
    _, jr = right.evaluator.rest(BETAS)
    _, jl = left.evaluator.rest(BETAS)
    fr, fl = hand_frame(jr, "right"), hand_frame(jl, "left")
    np.testing.assert_allclose(fl.palmar, fr.palmar * [-1, 1, 1], atol=1e-12)
    np.testing.assert_allclose(fr.palmar, [0, -1, 0], atol=0.1)  # the procedural palm faces -y


def test_press_against_leaves_outside_points_bit_exact():
    shape = make_object("cylinder")
    pose = table_pose(shape)
    rng = np.random.default_rng(0)
    pts = pose[:3, 3] + rng.normal(0, 0.04, (500, 3))
    out = press_against(pts, shape, pose)
    d_before = shape.signed_distance(pts - pose[:3, 3])[0]
    d_after = shape.signed_distance(out - pose[:3, 3])[0]
    np.testing.assert_array_equal(out[d_before >= 0], pts[d_before >= 0])
    np.testing.assert_allclose(d_after[d_before < 0], 0.0, atol=1e-12)


@pytest.mark.parametrize("obj", ["sphere", "mug"])
def test_grasp_search_stops_at_first_press(obj):
    h = subject()
    shape = make_object(obj)
    pose = table_pose(shape)
    planner = GraspPlanner(h.evaluator, BETAS, h.offsets, shape)
    g = planner.plan(pose, np.array([0.0, 0.35, -1.0]), np.array([0.0, 1.0, 0.0]))
    a = np.array([0.0, 0.35, -1.0]) / np.linalg.norm([0.0, 0.35, -1.0])

    def min_sdf(b, closure, mask=None):
        v = planner.true_vertices(g.R, b, closure)[0]
        v = v if mask is None else v[mask]
        return shape.signed_distance(v - pose[:3, 3])[0].min()

    open_c = np.full(5, OPEN_CLOSURE)
    # Palm: pressed by palm_squeeze at the grasp; 1 mm further back it is clear of that depth.
    assert min_sdf(g.b, open_c) == pytest.approx(-planner.palm_squeeze, abs=1e-7)
    assert min_sdf(g.b - 1e-3 * a, open_c) > -planner.palm_squeeze
    def gap(closure, c):  # how far chain c is from its stopping press (0 at the stop)
        g = min_sdf(g_b, closure, planner.chain_vertices[c]) + planner.finger_squeeze
        if c == 4:
            g = min(g, min_sdf(g_b, closure, planner.thenar_vertices) + planner.thenar_squeeze)
        return g

    g_b = g.b
    touching = 0
    for c in range(5):
        if g.closure[c] == 0.6 and gap(g.closure, c) > 0:
            continue  # missed the object: curled loosely, not pressing
        touching += 1
        assert gap(g.closure, c) == pytest.approx(0.0, abs=2e-6)
        less = g.closure.copy()
        less[c] -= 0.01
        assert gap(less, c) > 0
    assert touching >= 4


def test_skin_texture_varies_and_follows_the_canonical_surface():
    h = subject()
    a = skin_albedo(h.attributes)
    assert a.shape == (len(h.attributes), 3) and 0 <= a.min() and a.max() <= 1
    assert a[:, 0].std() > 0.02
    np.testing.assert_array_equal(skin_albedo(h.attributes), a)  # a function of the attributes only


def test_split_frames():
    assert split_frames(16, [4, 3, 5, 2, 2], list("abcde")) == [4, 3, 5, 2, 2]
    counts = split_frames(7, [4, 3, 5, 2, 2], list("abcde"))
    assert sum(counts) == 7 and min(counts) == 1
    with pytest.raises(ConfigError, match="field 'frames' is 4; the scenario needs at least 5"):
        split_frames(4, [4, 3, 5, 2, 2], list("abcde"))
