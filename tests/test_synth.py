"""Synthetic captures: ground truth checked independently, plausibility, determinism, CLI."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dytact_core.capture import load_capture, save_capture
from dytact_core.errors import ConfigError
from dytact_core.synth import SynthConfig, generate_capture
from dytact_core.synth.generate import plan_scene
from dytact_core.synth.shapes import make_object

from folder_hash import tree_hash

SMALL = dict(views=3, heldout_views=1, width=48, height=40)


@lru_cache(maxsize=None)
def small_capture(obj: str, scenario: str, frames: int = 7, seed: int = 0):
    return generate_capture(SynthConfig(object=obj, scenario=scenario, frames=frames, seed=seed, **SMALL))


CASES = [("sphere", "grasp"), ("box", "grasp"), ("cylinder", "grasp"), ("mug", "handover")]


def _world_mesh(cap, t):
    gt = cap.gt
    return trimesh.Trimesh(gt.object_vertices_world(t), gt.object_faces, process=False)


@pytest.mark.parametrize("obj,scenario", CASES)
def test_contact_labels_agree_with_trimesh(obj, scenario):
    cap = small_capture(obj, scenario)
    gt = cap.gt
    tol = make_object(obj).mesh_tolerance
    tri = gt.object_vertices[gt.object_faces]
    # Every point of a face lies within its largest vertex distance from the centroid,
    # so d_mesh >= d(nearest mesh vertex) - 2 * reach: a cheap, independent far-field bound.
    reach = np.linalg.norm(tri - tri.mean(axis=1, keepdims=True), axis=-1).max()
    for side, dist in gt.distance.items():
        for t in range(cap.num_frames):
            mesh = _world_mesh(cap, t)
            d_vert, _ = cKDTree(mesh.vertices).query(gt.hand_vertices[side][t])
            far = d_vert - 2 * reach > gt.tau + tol
            assert np.all(dist[t][far] > gt.tau)
            verts = gt.hand_vertices[side][t][~far]
            dist_t = dist[t][~far]
            if not len(verts):
                continue
            _, d_mesh, _ = trimesh.proximity.closest_point(mesh, verts)
            # GT distances are to the exact analytic surface; trimesh measures to the
            # tessellated mesh, whose faces lie within the shape's tessellation bound
            # (tol, < 0.1 mm) of that surface, so the two differ by at most tol.
            np.testing.assert_array_less(np.abs(dist_t - d_mesh), tol + 1e-9)
            # Labels then agree everywhere outside the band |d - tau| <= tol.
            clear = np.abs(d_mesh - gt.tau) > tol + 1e-9
            np.testing.assert_array_equal((dist_t < gt.tau)[clear], (d_mesh < gt.tau)[clear])


@pytest.mark.parametrize("obj,scenario", CASES)
def test_no_hand_vertex_inside_the_object(obj, scenario):
    cap = small_capture(obj, scenario)
    gt = cap.gt
    for side, verts in gt.hand_vertices.items():
        for t in range(cap.num_frames):
            mesh = _world_mesh(cap, t)
            inside = np.zeros(len(verts[t]), dtype=bool)
            for part in mesh.split(only_watertight=False):
                inside |= part.contains(verts[t])
            # Flattened skin lies on the exact surface, which may sit up to tol
            # outside the inscribed mesh but never deeper inside it.
            if inside.any():
                _, d_mesh, _ = trimesh.proximity.closest_point(mesh, verts[t][inside])
                assert d_mesh.max() <= make_object(obj).mesh_tolerance + 1e-9


@pytest.mark.parametrize("obj,scenario", CASES)
def test_contact_fraction_is_plausible(obj, scenario):
    cap = small_capture(obj, scenario)
    gt = cap.gt
    for side, expected in cap.meta["in_contact"].items():
        frac = (gt.distance[side] < gt.tau).mean(axis=1)
        expected = np.array(expected)
        assert expected.any() and not expected.all()
        assert np.all(frac[expected] > 0), (side, frac, expected)
        assert np.all(frac[~expected] == 0), (side, frac, expected)
        np.testing.assert_allclose(cap.meta["contact_fraction"][side], frac, atol=1e-6)


def test_contact_forms_patches_and_touches_every_finger():
    cap = small_capture("sphere", "grasp")
    gt = cap.gt
    hold = [t for t, p in enumerate(cap.meta["phases"]) if p == "hold"]
    d = gt.distance["right"][hold[0]]
    flattened = d < 1e-9  # skin pressed flat onto the surface
    assert flattened.sum() >= 15
    # Each flattened vertex has flattened or in-contact neighbours: patches, not isolated points.
    faces = gt.hand_faces["right"]
    touching = d < gt.tau
    neighbour_hits = np.zeros(len(d), dtype=int)
    for a, b in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
        np.add.at(neighbour_hits, faces[:, a], touching[faces[:, b]])
    assert np.all(neighbour_hits[flattened] >= 2)
    from dytact_core.hands import load_hand_model

    dominant = np.argmax(load_hand_model("right").weights.numpy(), axis=1)
    for chain in ((1, 2, 3), (4, 5, 6), (7, 8, 9), (10, 11, 12), (14, 15)):  # every digit (thumb: distal)
        assert touching[np.isin(dominant, chain)].any(), chain


def test_object_moves_rigidly_with_the_hand_while_held():
    cap = small_capture("box", "grasp", frames=9)
    gt = cap.gt
    mano = gt.mano["right"]
    import torch

    from dytact_core.hands import load_hand_model

    model = load_hand_model("right", dtype=torch.float64)
    J0 = model.rest_joints(torch.as_tensor(mano.betas[:1])).numpy()[0, 0]
    grasped = [t for t, p in enumerate(cap.meta["phases"]) if p == "hold"]
    rel = []
    for t in grasped:
        H = np.eye(4)
        H[:3, :3] = Rotation.from_rotvec(mano.global_orient[t]).as_matrix()
        H[:3, 3] = J0 + mano.transl[t] - H[:3, :3] @ J0  # MANO rotates about J0
        rel.append(np.linalg.inv(H) @ gt.object_poses[t])
    for r in rel[1:]:
        np.testing.assert_allclose(r, rel[0], atol=1e-12)
    # And the object does move while held, and is still while untouched.
    assert len(grasped) >= 2
    assert np.abs(gt.object_poses[grasped[0]] - gt.object_poses[grasped[1]]).max() > 1e-3
    apart = [t for t, p in enumerate(cap.meta["phases"]) if p == "approach"]
    for t in apart:
        np.testing.assert_array_equal(gt.object_poses[t], gt.object_poses[0])


def test_true_hand_reproduces_from_gt_mano_and_differs_from_template():
    from dytact_core.synth.generate import _subject, true_hand_vertices

    cap = small_capture("sphere", "grasp")
    gt = cap.gt
    mano = gt.mano["right"]
    shape = make_object("sphere")
    hand = _subject("right", mano.betas[0])
    np.testing.assert_allclose(true_hand_vertices(hand, mano, shape, gt.object_poses), gt.hand_vertices["right"],
                               atol=1e-12)
    template, _ = hand.evaluator(mano.global_orient, mano.hand_pose, mano.betas, mano.transl)
    gap = np.linalg.norm(gt.hand_vertices["right"] - template, axis=-1)
    assert gap[0].max() > 1e-3  # fingertip pads / knuckles: > 1 mm the template cannot express
    # Tracked input has different betas (shifted) and a noisy pose.
    tracked = cap.hands["right"]
    assert np.abs(tracked.betas - mano.betas).max() > 0.05
    assert np.abs(tracked.hand_pose - mano.hand_pose).max() > 1e-3


@pytest.mark.parametrize("obj,scenario", [("sphere", "grasp"), ("mug", "handover")])
def test_soft_tissue_compresses_only_a_few_millimetres(obj, scenario):
    from dytact_core.synth.generate import _subject
    from dytact_core.synth.true_hand import apply_detail

    cap = small_capture(obj, scenario)
    gt = cap.gt
    shape = make_object(obj)
    for side, mano in gt.mano.items():
        hand = _subject(side, mano.betas[0])
        verts, _ = hand.evaluator(mano.global_orient, mano.hand_pose, mano.betas, mano.transl)
        verts = apply_detail(verts, hand.evaluator.faces, hand.offsets)
        for t, pose in enumerate(gt.object_poses):
            depth = -shape.signed_distance((verts[t] - pose[:3, 3]) @ pose[:3, :3])[0].min()
            # The grasp search bounds the press: 2.5 mm fingers, 1.5 mm palm, 3.5 mm thenar.
            assert depth <= 3.5e-3 + 1e-6


def test_tracker_noise_has_the_configured_size():
    cfg = SynthConfig(frames=6, views=1, heldout_views=0, width=32, height=32, noise_rot_deg=4.0,
                      noise_transl_mm=5.0, noise_betas=0.0)
    cap = generate_capture(cfg)
    true, tracked = cap.gt.mano["right"], cap.hands["right"]
    T = cap.num_frames
    rt = Rotation.from_rotvec(true.hand_pose.reshape(-1, 3))
    rn = Rotation.from_rotvec(tracked.hand_pose.reshape(-1, 3))
    angle = np.degrees((rn * rt.inv()).magnitude())
    # The noise angle is |N(0, sigma)|: its RMS over 90 joints-frames is sigma within sampling error.
    assert 0.6 * 4.0 < np.sqrt(np.mean(angle**2)) < 1.4 * 4.0
    dt = (tracked.transl - true.transl) * 1e3
    assert 0.4 * 5.0 < dt.std() * np.sqrt(T / (T - 1)) < 1.8 * 5.0
    np.testing.assert_array_equal(tracked.betas, true.betas)
    quiet = generate_capture(SynthConfig(frames=6, views=1, heldout_views=0, width=32, height=32,
                                         noise_rot_deg=0.0, noise_transl_mm=0.0, noise_betas=0.0))
    np.testing.assert_allclose(quiet.hands["right"].hand_pose, quiet.gt.mano["right"].hand_pose, atol=1e-12)
    np.testing.assert_array_equal(quiet.hands["right"].transl, quiet.gt.mano["right"].transl)


def test_object_initialization_is_a_noisy_surface_sample():
    cap = small_capture("cylinder", "grasp")
    shape = make_object("cylinder")
    pose = cap.gt.object_poses[0]
    local = (cap.object_points - pose[:3, 3]) @ pose[:3, :3]
    d = shape.signed_distance(local)[0]
    assert len(d) == 2000 and cap.object_colors.shape == (2000, 3)
    assert 0.5e-3 < d.std() < 1.5e-3  # 1 mm noise
    assert np.abs(d).max() < 6e-3


def test_accumulated_contact_matches_definition():
    cap = small_capture("sphere", "grasp")
    gt = cap.gt
    d = gt.distance["right"]
    # Slow reference, one vertex and frame at a time, for the vertices that touch at some point.
    for v in np.nonzero((d < gt.tau).any(axis=0))[0]:
        ref = sum(1 - min(d[t, v], gt.tau) / gt.tau for t in range(len(d)))
        assert gt.accumulated["right"][v] == pytest.approx(ref, abs=1e-12)
        assert gt.contact_frames["right"][v] == sum(d[t, v] < gt.tau for t in range(len(d)))
    assert gt.accumulated["right"].max() > 1.0


def test_default_rig_resolves_the_hand_finely_enough():
    cfg = SynthConfig()
    scene = plan_scene(cfg, np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(3)[0]))
    assert scene.footprint.max() <= 1.5
    assert len(scene.cameras) == 8 and len(scene.heldout) == 2
    # Every hand vertex and the object stay inside every training and held-out view.
    for cam in scene.cameras + scene.heldout:
        for verts in scene.true_vertices.values():
            uv, z = cam.project(verts.reshape(-1, 3))
            assert np.all(z > 0)
            assert np.all((uv >= 0) & (uv <= [cam.width, cam.height]))


def test_masks_and_images_show_the_scene():
    cap = small_capture("mug", "handover")
    for fr in cap.frames:
        for img, mask in zip(fr.images, fr.masks):
            fg = mask > 0
            assert 0.02 < fg.mean() < 0.9
            assert img[~fg].max() <= 140  # background is black; only anti-aliased edges bleed in
            assert img[fg].mean() > 40
    names = {c.name for c in cap.cameras}
    assert not names & {c.name for c in cap.gt.heldout_cameras}
    assert len(cap.gt.heldout_images) == cap.num_frames


def test_same_seed_gives_identical_bytes(tmp_path):
    cfg = SynthConfig(frames=5, views=2, heldout_views=1, width=32, height=32, object="box", seed=3)
    save_capture(generate_capture(cfg), tmp_path / "a")
    save_capture(generate_capture(cfg), tmp_path / "b")
    assert tree_hash(tmp_path / "a") == tree_hash(tmp_path / "b")
    other = SynthConfig(frames=5, views=2, heldout_views=1, width=32, height=32, object="box", seed=4)
    save_capture(generate_capture(other), tmp_path / "c")
    assert tree_hash(tmp_path / "a") != tree_hash(tmp_path / "c")
    back = load_capture(tmp_path / "a")
    np.testing.assert_array_equal(back.gt.distance["right"], generate_capture(cfg).gt.distance["right"])


@pytest.mark.parametrize("field,value,match", [
    ("views", 0, "field 'views' must be an integer >= 1, got 0"),
    ("frames", 3, "field 'frames' must be an integer >= 5, got 3"),
    ("object", "teapot", "field 'object' is 'teapot'"),
    ("scenario", "juggle", "field 'scenario' is 'juggle'"),
    ("noise_rot_deg", -1.0, "field 'noise_rot_deg' must be a finite number >= 0, got -1.0"),
    ("tau", 0.0, "field 'tau' must be a finite number > 0, got 0.0"),
    ("seed", -2, "field 'seed' must be a non-negative integer, got -2"),
    ("width", 64, "fields 'width' and 'height' must both be set or both be None"),
    ("dome_radius", 0.1, "field 'dome_radius' is 0.1 m, too close"),
])
def test_bad_config_is_rejected(field, value, match):
    kwargs = dict(frames=5, views=1, heldout_views=0)
    kwargs[field] = value
    cfg = SynthConfig(**kwargs)
    with pytest.raises(ConfigError, match=match):
        generate_capture(cfg)


def test_handover_needs_seven_frames():
    cfg = SynthConfig(frames=6, views=1, heldout_views=0, scenario="handover")
    with pytest.raises(ConfigError, match="field 'frames' is 6; the scenario needs at least 7"):
        generate_capture(cfg)


def test_cli_writes_capture_summary_and_contact_sheet(tmp_path, capsys):
    from dytact_nodes.cli import main

    out = tmp_path / "cap"
    rc = main(["synth", "--out", str(out), "--views", "2", "--heldout-views", "1", "--frames", "5",
               "--resolution", "40x32", "--object", "box", "--seed", "1"])
    assert rc == 0
    text = capsys.readouterr().out
    for needle in ("frames 5", "views 2 training + 1 held out", "resolution 40x32", "mm per pixel at the hand",
                   "size on disk", "to synthesize", "approach", "hold"):
        assert needle in text
    cap = load_capture(out)
    assert cap.num_frames == 5 and cap.cameras[0].width == 40
    import cv2

    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape == (2 * 32, 2 * 40, 3)  # 3 views tiled 2 x 2


def test_cli_reports_bad_options_cleanly(tmp_path, capsys):
    from dytact_nodes.cli import main

    rc = main(["synth", "--out", str(tmp_path / "x"), "--object", "teapot"])
    assert rc == 2
    assert "error: synth: field 'object' is 'teapot'" in capsys.readouterr().err
