"""The contact diagnosis: its oracle readouts agree with the benchmark's definitions."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from dytact_core.diagnose import (ERROR_REGIONS, TrueDepths, decomposition, format_decomposition, format_error_regions,
                                  heldout_error_regions, model_frames, oracle_maps, surfel_statistics, visible_mask)
from dytact_core.errors import CaptureError, ConfigError
from dytact_core.evaluate import mano_baseline
from dytact_core.fit import init_state, preset
from dytact_core.fit.views import render_views
from dytact_core.synth.mesh_render import rasterize_mesh
from dytact_core.synth import SynthConfig, generate_capture


@pytest.fixture(scope="module")
def capture():
    return generate_capture(SynthConfig(views=3, heldout_views=1, frames=5, width=64, height=64, seed=3))


@pytest.fixture(scope="module")
def model(capture):
    return init_state(capture, preset("tiny")).model


def test_baseline_readout_is_the_benchmark_baseline(capture, model):
    maps = oracle_maps(capture, model, preset("tiny"))
    expected = mano_baseline(capture)
    for side, per_frame in maps["MANO baseline"].items():
        np.testing.assert_allclose(per_frame.sum(axis=0), expected[side], rtol=1e-12, atol=1e-12)


def test_true_hand_against_true_object_would_be_perfect(capture, model):
    # The "true hand vs fitted object" readout with the object surfels replaced by
    # dense samples of the true object reproduces the ground-truth maps closely.
    surfels = model_frames(model, range(capture.num_frames))
    gt = capture.gt
    import trimesh

    from dytact_core.pipeline import ObjectSurface

    mesh = trimesh.Trimesh(gt.object_vertices, gt.object_faces, process=False)
    dense = np.asarray(trimesh.sample.sample_surface_even(mesh, 40000, seed=0)[0])
    for j, fs in enumerate(surfels):
        pose = gt.object_poses[j]
        world = dense @ pose[:3, :3].T + pose[:3, 3]
        surfels[j] = replace(fs, objects=world, object_opacities=np.ones(len(world)),
                             surface=ObjectSurface(world, None, None))
    maps = oracle_maps(capture, model, preset("tiny"), surfels)
    for side, per_frame in maps["true hand vs fitted object"].items():
        truth = gt.contact_value[side]
        # The readout averages c over face samples, the truth is per vertex: close, not equal.
        assert np.abs(per_frame - truth).mean() < 0.02
        assert ((per_frame >= 0.5) == (truth >= 0.5)).mean() > 0.97


def test_visible_mask_sees_the_front_and_not_the_inside(capture):
    gt = capture.gt
    cam = capture.cameras[0]
    pose = gt.object_poses[0]
    centre = gt.object_vertices.mean(axis=0) @ pose[:3, :3].T + pose[:3, 3]
    # A point between the camera and the scene is in front of everything.
    in_front = centre + 0.5 * (cam.center - centre)
    seen = visible_mask(capture, np.stack([in_front, centre]), 0)
    assert seen.tolist() == [True, False]


@pytest.mark.parametrize("hand_readout,oracle", [("mesh", "fitted mesh vs fitted object"),
                                                 ("surfels", "fitted surfels vs fitted object")])
def test_the_pipeline_readout_is_the_diagnosis_readout(capture, model, hand_readout, oracle):
    # Two codes for one rule: the pipeline's accumulator over the readout points,
    # and the diagnosis's per-frame maps (mesh_contact_map for the mesh).
    from dytact_core.pipeline import model_contacts

    cfg = preset("tiny", hand_readout=hand_readout, vertex_values="corners" if hand_readout == "mesh" else "faces")
    instant, acc = model_contacts(model, range(capture.num_frames), capture.stamps_ns, cfg.tau, config=cfg)
    maps = oracle_maps(capture, model, cfg, readouts=(oracle, "DyTact"))
    for side, a in acc.items():
        expected = maps[oracle][side].sum(axis=0)
        assert expected.max() > 0  # the tracked hand touches the object at the start
        # The pipeline reads float32 positions, the diagnosis float64 copies of them.
        np.testing.assert_allclose(a.result().per_vertex, expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(maps["DyTact"][side], maps[oracle][side])
    n_points = 6 * model.hands["right"].num_faces if hand_readout == "mesh" else model.hands["right"].num_surfels
    assert all(c["right"].surfel_index.max() < n_points for c in instant if len(c["right"]))


def test_face_samples_are_corners_and_edge_midpoints(capture, model):
    from dytact_core.contact import face_samples

    verts = model.scene(0).hand_vertices["hand_right"].detach().double()
    faces = model.hands["right"].faces
    pts, normals, fid = face_samples(verts, faces)
    # One face at a time, by hand.
    expected = []
    for a, b, c in faces.tolist():
        va, vb, vc = (verts[i].numpy() for i in (a, b, c))
        expected += [va, vb, vc, (va + vb) / 2, (vb + vc) / 2, (vc + va) / 2]
    np.testing.assert_allclose(pts, np.array(expected), atol=1e-15)
    assert fid.tolist() == np.repeat(np.arange(len(faces)), 6).tolist()
    tri = verts[faces]
    expected = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    torch.testing.assert_close(torch.from_numpy(normals[::6]), expected / expected.norm(dim=-1, keepdim=True))


def test_cached_true_depths_give_the_same_statistics(capture, model):
    depths = TrueDepths(capture)
    first = surfel_statistics(capture, model, frames=[0, 3], depths=depths)
    assert sorted(depths._frames) == [0, 3]
    again = surfel_statistics(capture, model, frames=[0, 3], depths=depths)  # from the cache
    fresh = surfel_statistics(capture, model, frames=[0, 3])
    assert first == again == fresh


def test_decomposition_runs_and_formats(capture, model):
    result = decomposition(capture, model, preset("tiny"), rendered=False, stats_frames=[0, 4])
    assert set(result["readouts"]) >= {"MANO baseline", "DyTact"}
    assert len(result["per_frame"]["DyTact"]) == capture.num_frames
    assert 0.0 < result["surfels"]["hand opacity median"] < 1.0
    assert "| DyTact |" in format_decomposition(result)


def test_diagnosis_needs_ground_truth(capture, model):
    bare = capture.__class__(**{**capture.__dict__, "gt": None})
    with pytest.raises(CaptureError, match=r"needs ground truth \(gt.npz\)"):
        oracle_maps(bare, model, preset("tiny"))


def test_heldout_error_regions_split_the_whole_error(capture, model):
    frames = [0, 2]
    result = heldout_error_regions(capture, model, frames=frames)
    regions = result["regions"]
    assert list(regions) == list(ERROR_REGIONS)
    assert sum(r["pixels"] for r in regions.values()) == pytest.approx(1.0)
    assert sum(r["error"] for r in regions.values()) == pytest.approx(1.0)
    # The pooled PSNR, computed here directly from the renders and masked targets.
    gt = capture.gt
    cams = gt.heldout_cameras
    viewmats = torch.from_numpy(np.stack([c.viewmat for c in cams])).float()
    Ks = torch.from_numpy(np.stack([c.K for c in cams])).float()
    errors, near_anything = [], []
    for j in frames:
        renders = render_views(model, j, viewmats, Ks, cams[0].width, cams[0].height).numpy()
        pose = gt.object_poses[j]
        meshes = [(gt.object_vertices @ pose[:3, :3].T + pose[:3, 3], gt.object_faces)]
        meshes += [(gt.hand_vertices[s][j], gt.hand_faces[s]) for s in gt.hand_vertices]
        for c, cam in enumerate(cams):
            target = gt.heldout_images[j][c] / 255.0 * (gt.heldout_masks[j][c][..., None] > 127)
            errors.append((renders[c] - target) ** 2)
            covered = np.any([np.isfinite(rasterize_mesh(v, f, cam).depth) for v, f in meshes], axis=0)
            # background: farther than the outline band (2 pixels) from anything the true scene covers
            ys, xs = np.nonzero(covered)
            far = np.ones(covered.shape, dtype=bool)
            for y, x in zip(ys, xs):
                far[max(0, y - 2):y + 3, max(0, x - 2):x + 3] = False
            near_anything.append(~far)
    assert result["psnr"] == pytest.approx(-10 * np.log10(np.mean(errors)), abs=1e-6)
    assert regions["background"]["pixels"] == pytest.approx(1.0 - np.mean(near_anything), abs=1e-9)
    for r in regions.values():
        assert r["psnr_without"] >= result["psnr"] - 1e-9
    table = format_error_regions(result)
    assert "| hand outline |" in table and f"{result['psnr']:.2f} dB" in table
    with pytest.raises(ConfigError, match="band must be >= 1"):
        heldout_error_regions(capture, model, frames=frames, band=0)


def test_mesh_error_rows_measure_the_tracker_and_the_correction(capture, model):
    stats = surfel_statistics(capture, model, frames=[0, 3])
    # Before any step the corrections are zero: the corrected mesh is the tracked one.
    assert stats["fitted mesh to true hand mm mean"] == pytest.approx(stats["tracked mesh to true hand mm mean"])
    # The tracked mesh against the truth, vertex by vertex, recomputed here.
    assert len(model.sides) == 1
    side = model.sides[0]
    errs = [np.linalg.norm(getattr(model, f"vertices_{side}")[j].double().numpy() - capture.gt.hand_vertices[side][j],
                           axis=-1) for j in (0, 3)]
    assert stats["tracked mesh to true hand mm mean"] == pytest.approx(1e3 * np.mean(np.concatenate(errs)))
    assert stats["tracked mesh to true hand mm mean"] > 1.0  # the synthetic tracker's noise is millimetres
    # A correction that moves the hand by 5 mm along x moves every vertex by 5 mm.
    moved = init_state(capture, preset("tiny")).model
    with torch.no_grad():
        moved.transl_delta[side][:] = torch.tensor([0.005, 0.0, 0.0])
    shifted = surfel_statistics(capture, moved, frames=[0, 3])
    truth_shift = [np.linalg.norm(getattr(model, f"vertices_{side}")[j].double().numpy() + [0.005, 0, 0]
                                  - capture.gt.hand_vertices[side][j], axis=-1) for j in (0, 3)]
    assert shifted["fitted mesh to true hand mm mean"] == pytest.approx(1e3 * np.mean(np.concatenate(truth_shift)),
                                                                        rel=1e-4)
    assert 0 < shifted["fitted mesh to true hand mm mean, visible"]


def test_an_exact_tracker_has_no_mesh_error():
    exact = generate_capture(SynthConfig(views=3, heldout_views=1, frames=5, width=64, height=64, seed=3,
                                         noise_rot_deg=0.0, noise_transl_mm=0.0, noise_betas=0.0))
    stats = surfel_statistics(exact, init_state(exact, preset("tiny")).model, frames=[0])
    # Only the true hand's detail and soft tissue, which the template cannot express, remain.
    assert stats["tracked mesh to true hand mm mean"] < 0.5
