"""The synthesizer's realism ladder: each option changes only the inputs, and does what it says."""
from __future__ import annotations

import dataclasses
import re
from functools import lru_cache

import numpy as np
import pytest
from scipy import ndimage

from dytact_core.errors import ConfigError
from dytact_core.synth import SynthConfig, generate_capture
from dytact_core.synth.generate import REALISM, REALISM_FIELDS, _drifting, _tracked
from dytact_core.synth.mesh_render import SceneMesh, render_background, render_scene
from dytact_core.synth.realism import blemish_radius, grow_or_shrink, miscalibrated, segmentation_errors

TINY = dict(frames=5, views=2, heldout_views=1, width=64, height=64, supersample=1, object_points=200)


@lru_cache(maxsize=None)
def tiny(**options):
    return generate_capture(SynthConfig(**TINY, **options))


def _clean():
    return tiny()


# -- off by default --------------------------------------------------------------------


def test_realism_is_off_by_default_and_leaves_the_capture_unchanged():
    defaults = SynthConfig()
    off = {f.name: f.default for f in dataclasses.fields(SynthConfig) if f.name in REALISM_FIELDS}
    assert off["background"] == "black" and off["masks"] is True and off["mask_error_px"] == 0
    # All options named explicitly off, against the default path, on a capture of another seed.
    a = generate_capture(SynthConfig(**TINY, seed=7))
    b = generate_capture(dataclasses.replace(SynthConfig(**TINY, seed=7), **off))
    assert_same_inputs(a, b)
    assert_same_truth(a, b)
    assert a.backgrounds is None
    # The record holds no realism field while they are off, so a clean capture's capture.json
    # is what it was before they existed; SynthConfig(**record) is still the config.
    assert not set(REALISM_FIELDS) & set(a.meta["config"])
    assert SynthConfig(**a.meta["config"]) == SynthConfig(**TINY, seed=7)
    assert tiny(mask_holes=1).meta["config"]["mask_holes"] == 1
    assert defaults.validate() is None


def test_a_black_background_image_renders_the_same_bytes_as_the_default_colour():
    cap = _clean()
    cam = cap.cameras[0]
    gt = cap.gt
    verts = gt.object_vertices_world(2)
    mesh = SceneMesh(verts, gt.object_faces, verts, albedo=lambda a: np.full((len(a), 3), 0.7),
                     normal=lambda a: a / np.linalg.norm(a, axis=1, keepdims=True), label=3)
    for s in (1, 2):
        img0, lab0 = render_scene([mesh], cam, supersample=s)
        img1, lab1 = render_scene([mesh], cam, supersample=s, background=np.zeros((64 * s, 64 * s, 3)))
        np.testing.assert_array_equal(img0, img1)
        np.testing.assert_array_equal(lab0, lab1)


# -- the ground truth stays exact ------------------------------------------------------

OPTIONS = [
    dict(background="texture"),
    dict(background="texture", background_plate=True),
    dict(masks=False),
    dict(mask_error_px=3),
    dict(mask_holes=2, mask_blobs=2),
    dict(read_noise=3.0),
    dict(jpeg_quality=85),
    dict(exposure_jitter=0.15),
    dict(white_balance_jitter=0.15),
    dict(calib_rot_deg=0.1, calib_transl_mm=0.5),
    dict(tracker_model="drift"),
    dict(tracker_drop_frames=0.5),
    dict(tracker_swap_frames=0.5),
    dict(object_texture="plain"),
    dict(REALISM["rig"]),
    dict(REALISM["rig"], masks=False, background_plate=True),
]
TRACKER_OPTIONS = ("tracker_model", "tracker_drop_frames", "tracker_swap_frames")


def assert_same_truth(a, b, heldout_images: bool = True):
    ga, gb = a.gt, b.gt
    assert ga.tau == gb.tau
    for k in ("object_vertices", "object_faces", "object_poses"):
        np.testing.assert_array_equal(getattr(ga, k), getattr(gb, k))
    assert sorted(ga.hand_vertices) == sorted(gb.hand_vertices)
    for s in ga.hand_vertices:
        np.testing.assert_array_equal(ga.hand_vertices[s], gb.hand_vertices[s])
        np.testing.assert_array_equal(ga.hand_faces[s], gb.hand_faces[s])
        np.testing.assert_array_equal(ga.distance[s], gb.distance[s])
        for k in ("global_orient", "hand_pose", "betas", "transl"):
            np.testing.assert_array_equal(getattr(ga.mano[s], k), getattr(gb.mano[s], k))
    assert [c.to_dict() for c in ga.heldout_cameras] == [c.to_dict() for c in gb.heldout_cameras]
    for t in range(a.num_frames):
        for x, y in zip(ga.heldout_masks[t], gb.heldout_masks[t]):
            np.testing.assert_array_equal(x, y)
        if heldout_images:
            for x, y in zip(ga.heldout_images[t], gb.heldout_images[t]):
                np.testing.assert_array_equal(x, y)
    assert a.stamps_ns.tolist() == b.stamps_ns.tolist()


def assert_same_tracker(a, b):
    for s in a.hands:
        for k in ("global_orient", "hand_pose", "betas", "transl"):
            np.testing.assert_array_equal(getattr(a.hands[s], k), getattr(b.hands[s], k))


def assert_same_inputs(a, b):
    assert_same_tracker(a, b)
    assert [c.to_dict() for c in a.cameras] == [c.to_dict() for c in b.cameras]
    for fa, fb in zip(a.frames, b.frames):
        for x, y in zip(fa.images + (fa.masks or []), fb.images + (fb.masks or [])):
            np.testing.assert_array_equal(x, y)
        assert (fa.masks is None) == (fb.masks is None)
    np.testing.assert_array_equal(a.object_points, b.object_points)
    np.testing.assert_array_equal(a.object_colors, b.object_colors)


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_each_option_changes_only_the_inputs(options):
    clean, real = _clean(), tiny(**options)
    # A plain object is another scene: its held-out views show it plain (their masks are the same).
    assert_same_truth(clean, real, heldout_images="object_texture" not in options)
    if not set(TRACKER_OPTIONS) & set(options):
        assert_same_tracker(clean, real)
    else:
        assert not np.array_equal(clean.hands["right"].transl, real.hands["right"].transl)
    np.testing.assert_array_equal(clean.object_points, real.object_points)
    assert real.meta["config"] == {**clean.meta["config"], **options}
    assert real.meta["phases"] == clean.meta["phases"]
    assert real.meta["contact_fraction"] == clean.meta["contact_fraction"]


# -- background ------------------------------------------------------------------------


def test_textured_background_is_static_per_camera_and_cluttered():
    clean, real = _clean(), tiny(background="texture", background_plate=True)
    plates = real.backgrounds
    assert len(plates) == 2 and all(p.shape == (64, 64, 3) and p.dtype == np.uint8 for p in plates)
    assert not np.array_equal(plates[0], plates[1])  # each camera sees its own scene
    for c, plate in enumerate(plates):
        # Cluttered: many colours and edges, not a flat colour.
        assert len(np.unique(plate.reshape(-1, 3) // 16, axis=0)) > 40
        assert np.abs(np.diff(plate.astype(float), axis=1)).mean() > 3
        for t in range(real.num_frames):
            # Away from the (exact, clean) foreground the frame is the plate (no noise is on),
            # and on the foreground it is the clean render (supersample 1: no mixed pixels).
            fg = clean.frames[t].masks[c] > 0
            img = real.frames[t].images[c]
            np.testing.assert_array_equal(img[~fg], plate[~fg])
            np.testing.assert_array_equal(img[fg], clean.frames[t].images[c][fg])
            # The masks are still the exact ones.
            np.testing.assert_array_equal(real.frames[t].masks[c], clean.frames[t].masks[c])


def test_plate_is_black_without_a_texture_and_absent_unless_asked():
    assert tiny(background="texture").backgrounds is None
    plates = tiny(background_plate=True).backgrounds
    assert all(not p.any() for p in plates)


def test_edges_are_antialiased_against_the_background():
    cfg = dict(TINY, supersample=2)
    real = generate_capture(SynthConfig(**cfg, background="texture", background_plate=True))
    clean = generate_capture(SynthConfig(**cfg))
    c, t = 0, 2
    fg = clean.frames[t].masks[c] > 0
    edge = fg ^ ndimage.binary_erosion(fg)
    img, plate, obj = (x.astype(int) for x in (real.frames[t].images[c], real.backgrounds[c],
                                              clean.frames[t].images[c]))
    # Pasting the render onto the plate with the binary mask would leave the plate outside the
    # mask and the render inside it: edge pixels mix both instead, on either side of the mask edge.
    ring = ndimage.binary_dilation(fg) & ~fg
    assert (np.abs(img - plate).sum(axis=-1)[ring] > 0).sum() >= 5
    assert (np.abs(img - obj).sum(axis=-1)[edge] > 0).sum() >= 5
    far = ~ndimage.binary_dilation(fg, iterations=2)
    np.testing.assert_array_equal(img[far], plate[far])


def test_render_scene_refuses_a_background_of_the_wrong_size():
    from dytact_core.errors import RenderError

    gt = _clean().gt
    v = gt.object_vertices_world(0)
    mesh = SceneMesh(v, gt.object_faces, v, albedo=lambda a: np.ones((len(a), 3)),
                     normal=lambda a: a, label=1)
    with pytest.raises(RenderError, match=r"field 'background' has shape \(64, 64, 3\), expected .*\(128, 128, 3\)"):
        render_scene([mesh], _clean().cameras[0], supersample=2, background=np.zeros((64, 64, 3)))
    np.testing.assert_array_equal(render_background(np.full((4, 4, 3), 0.5), 2), np.full((2, 2, 3), 128))


# -- masks -----------------------------------------------------------------------------


def test_no_masks_means_none_in_every_frame_and_exact_heldout_masks():
    real = tiny(masks=False)
    assert all(f.masks is None for f in real.frames)
    assert real.gt.heldout_masks is not None and real.gt.heldout_masks[0][0].any()


def _disc_mask(radius: float, size: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    return np.where((yy - 31.5) ** 2 + (xx - 31.5) ** 2 <= radius ** 2, 255, 0).astype(np.uint8)


@pytest.mark.parametrize("r", [1, 2, 3])
def test_dilation_and_erosion_move_a_disc_edge_by_r_pixels(r):
    yy, xx = np.mgrid[0:64, 0:64]
    rho = np.hypot(yy - 31.5, xx - 31.5)
    disc = _disc_mask(12.0)
    grown, shrunk = grow_or_shrink(disc, r), grow_or_shrink(disc, -r)
    ring = (grown > 0) & (disc == 0)
    assert (grown >= disc).all() and (shrunk <= disc).all()
    # The added ring reaches r px beyond the edge (up to a pixel of the disc's digitisation)
    # and no further; erosion removes a ring of the same width.
    assert rho[ring].min() > 12.0 and rho[ring].max() <= 12.0 + r + 1.0
    assert (grown[rho <= 12.0 + r - 1.0] > 0).all()
    removed = (disc > 0) & (shrunk == 0)
    assert rho[removed].max() <= 12.0 and rho[removed].min() >= 12.0 - r - 1.0
    assert (shrunk[rho <= 12.0 - r - 1.0] > 0).all()
    np.testing.assert_array_equal(grow_or_shrink(disc, 0), disc)


def test_mask_error_is_an_erosion_or_dilation_of_one_to_n_pixels_per_mask():
    clean, real = _clean(), tiny(mask_error_px=3)
    grew = shrank = 0
    for fc, fr in zip(clean.frames, real.frames):
        for exact, noisy in zip(fc.masks, fr.masks):
            e, n = exact > 0, noisy > 0
            assert not np.array_equal(e, n)
            if (n >= e).all():
                grew += 1
                gap = ndimage.distance_transform_edt(~e)
                assert gap[n & ~e].max() <= 3.0
            else:
                assert (n <= e).all()
                shrank += 1
                depth = ndimage.distance_transform_edt(e)
                assert depth[e & ~n].max() <= 3.0
    assert grew and shrank  # both kinds in 10 draws


def test_holes_lie_inside_and_blobs_outside_near_the_foreground():
    clean = _clean()
    holes, blobs = tiny(mask_holes=2), tiny(mask_blobs=2)
    r_max = blemish_radius((64, 64))
    for t in range(clean.num_frames):
        for c in range(2):
            e = clean.frames[t].masks[c] > 0
            h, b = holes.frames[t].masks[c] > 0, blobs.frames[t].masks[c] > 0
            assert (h <= e).all() and (b >= e).all()
            assert 0 < (e & ~h).sum() <= 2 * np.pi * r_max ** 2 + 4
            assert 0 < (b & ~e).sum() <= 2 * np.pi * r_max ** 2 + 4
            # A blob is spurious foreground near the hand or object, not touching it.
            gap = ndimage.distance_transform_edt(~e)
            added = b & ~e
            assert gap[added].min() > 1.0 and gap[added].max() <= 4 * r_max + 1
            assert ndimage.label(b)[1] > ndimage.label(e)[1]


def test_segmentation_errors_draw_the_same_number_of_values_for_any_mask():
    empty = np.zeros((32, 32), np.uint8)
    a, b = np.random.default_rng(0), np.random.default_rng(0)
    assert not segmentation_errors(empty, 3, 2, 2, a).any()
    segmentation_errors(_disc_mask(8.0, 32), 3, 2, 2, b)
    assert a.random() == b.random()


# -- validation ------------------------------------------------------------------------


@pytest.mark.parametrize("field,value,match", [
    ("background", "grey", r"field 'background' is 'grey', expected one of \('black', 'texture'\)"),
    ("background_plate", 1, r"field 'background_plate' must be true or false, got 1"),
    ("masks", "no", r"field 'masks' must be true or false, got 'no'"),
    ("mask_error_px", -1, r"field 'mask_error_px' must be an integer >= 0, got -1"),
    ("mask_holes", 1.5, r"field 'mask_holes' must be an integer >= 0, got 1.5"),
    ("mask_blobs", True, r"field 'mask_blobs' must be an integer >= 0, got True"),
    ("read_noise", -1.0, r"field 'read_noise' must be a finite number >= 0, got -1.0"),
    ("read_noise", float("nan"), r"field 'read_noise' must be a finite number >= 0, got nan"),
    ("jpeg_quality", 101, r"field 'jpeg_quality' must be an integer in 0..100 \(0 = off\), got 101"),
    ("jpeg_quality", 85.0, r"field 'jpeg_quality' must be an integer in 0..100 \(0 = off\), got 85.0"),
    ("exposure_jitter", 1.0, r"field 'exposure_jitter' must be a finite number in \[0, 1\), got 1.0"),
    ("white_balance_jitter", -0.1, r"field 'white_balance_jitter' must be a finite number in \[0, 1\)"),
    ("calib_rot_deg", float("inf"), r"field 'calib_rot_deg' must be a finite number >= 0, got inf"),
    ("calib_transl_mm", -0.5, r"field 'calib_transl_mm' must be a finite number >= 0, got -0.5"),
    ("tracker_model", "kalman", r"field 'tracker_model' is 'kalman', expected one of \('bias_jitter', 'drift'\)"),
    ("tracker_drift_frames", 0, r"field 'tracker_drift_frames' must be a finite number > 0, got 0"),
    ("tracker_drop_frames", 1.5, r"field 'tracker_drop_frames' must be a finite number in \[0, 1\], got 1.5"),
    ("tracker_swap_frames", "some", r"field 'tracker_swap_frames' must be a finite number in \[0, 1\]"),
    ("object_texture", "wood", r"field 'object_texture' is 'wood', expected one of \('checker', 'plain'\)"),
])
def test_bad_realism_fields_are_refused(field, value, match):
    with pytest.raises(ConfigError, match=match):
        SynthConfig(**{field: value}).validate()


# -- camera response -------------------------------------------------------------------


def _mid(img):
    """Pixels whose every channel is far from 0 and 255 (no clipping)."""
    return np.all((img > 20) & (img < 235), axis=-1)


def test_read_noise_has_the_stated_std_and_plates_get_their_own_draw():
    base = tiny(background="texture", background_plate=True)
    real = tiny(background="texture", background_plate=True, read_noise=3.0)
    diffs = []
    for fb, fr in zip(base.frames, real.frames):
        for a, b in zip(fb.images, fr.images):
            ok = _mid(a)
            diffs.append((b.astype(float) - a)[ok])
    d = np.concatenate(diffs)
    assert abs(d.mean()) < 0.1 and 2.8 < d.std() < 3.2
    # The plate is noisy too, with its own noise: frame minus plate away from the foreground
    # is the difference of two independent draws (std 3 sqrt 2).
    fg = base.frames[0].masks[0] > 0
    ok = ~ndimage.binary_dilation(fg, iterations=2) & _mid(base.backgrounds[0])
    np.testing.assert_array_equal(base.frames[0].images[0][ok], base.backgrounds[0][ok])
    rd = real.frames[0].images[0][ok].astype(float) - real.backgrounds[0][ok]
    assert 3.6 < rd.std() < 4.9
    np.testing.assert_array_equal(real.gt.heldout_images[0][0], base.gt.heldout_images[0][0])


def test_jpeg_compresses_the_training_images_only():
    import cv2

    clean, real = _clean(), tiny(jpeg_quality=60)
    img = clean.frames[1].images[0]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 60])
    np.testing.assert_array_equal(real.frames[1].images[0], cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    assert not np.array_equal(real.frames[1].images[0], img)
    np.testing.assert_array_equal(real.frames[1].masks[0], clean.frames[1].masks[0])


@pytest.mark.parametrize("field", ["exposure_jitter", "white_balance_jitter"])
def test_exposure_and_white_balance_are_per_camera_gains_within_the_jitter(field):
    clean, real = _clean(), tiny(**{field: 0.15})
    gains = []
    for c in range(2):
        ok = [_mid(fc.images[c]) & _mid(fr.images[c]) for fc, fr in zip(clean.frames, real.frames)]
        a = np.concatenate([f.images[c][m] for f, m in zip(clean.frames, ok)]).astype(float)
        b = np.concatenate([f.images[c][m] for f, m in zip(real.frames, ok)])
        g = (a * b).sum(axis=0) / (a * a).sum(axis=0)  # least-squares gain per channel
        # One gain per camera and channel explains every frame to the rounding.
        assert np.abs(b - a * g).max() <= 1.0 + 1e-9
        gains.append(g)
    gains = np.array(gains)
    assert np.all((gains > 0.85 - 0.01) & (gains < 1.15 + 0.01))
    assert not np.allclose(gains[0], gains[1], atol=1e-3)
    if field == "exposure_jitter":
        np.testing.assert_allclose(gains, gains[:, :1].repeat(3, axis=1), atol=0.01)  # grey: same in R, G, B
    else:
        assert np.ptp(gains, axis=1).max() > 0.02


# -- calibration -----------------------------------------------------------------------


def test_calibration_error_moves_cameras_by_the_stated_amount():
    from scipy.spatial.transform import Rotation

    from dytact_core.cameras import dome_rig

    cams = dome_rig(400, 0.8, width=32, height=32)
    moved = miscalibrated(cams, 0.1, 0.5, np.random.default_rng(3))
    angle = np.array([np.degrees(Rotation.from_matrix(m.R @ c.R.T).magnitude()) for c, m in zip(cams, moved)])
    shift = np.array([np.linalg.norm(m.center - c.center) * 1e3 for c, m in zip(cams, moved)])
    assert 0.09 < np.sqrt((angle ** 2).mean()) < 0.11 and 0.45 < np.sqrt((shift ** 2).mean()) < 0.55
    assert all(np.array_equal(c.K, m.K) and (c.width, c.height) == (m.width, m.height) for c, m in zip(cams, moved))


def test_calibration_error_changes_the_cameras_not_the_images():
    clean, real = _clean(), tiny(calib_rot_deg=0.1, calib_transl_mm=0.5)
    for a, b in zip(clean.cameras, real.cameras):
        assert a.name == b.name and not np.array_equal(a.R, b.R) and not np.array_equal(a.center, b.center)
        assert np.linalg.norm(a.center - b.center) < 0.005
    for fa, fb in zip(clean.frames, real.frames):
        for x, y in zip(fa.images + fa.masks, fb.images + fb.masks):
            np.testing.assert_array_equal(x, y)


# -- tracker ---------------------------------------------------------------------------


def _still_hand(T: int):
    from dytact_core.capture import ManoSequence

    return ManoSequence("right", np.zeros((T, 3)), np.zeros((T, 45)), np.zeros((T, 10)), np.zeros((T, 3)))


def test_drift_has_the_same_std_as_bias_jitter_but_is_smooth():
    T = 400
    cfg = SynthConfig(noise_rot_deg=3.0, noise_transl_mm=3.0)
    jitter = _tracked(_still_hand(T), cfg, np.random.default_rng(0))
    drift = _drifting(_still_hand(T), cfg, np.random.default_rng(0))
    for seq in (jitter, drift):
        pose = seq.hand_pose.reshape(T, 15, 3)
        angle = np.degrees(np.linalg.norm(pose, axis=-1))
        assert 2.4 < np.sqrt((angle ** 2).mean()) < 3.6
        assert 2.0 < seq.transl.std() * 1e3 < 4.0
    step = {k: np.abs(np.diff(s.transl, axis=0)).mean() for k, s in (("jitter", jitter), ("drift", drift))}
    assert step["drift"] < 0.3 * step["jitter"]
    pose_step = {k: np.abs(np.diff(s.hand_pose, axis=0)).mean() for k, s in (("jitter", jitter), ("drift", drift))}
    assert pose_step["drift"] < 0.3 * pose_step["jitter"]


def test_dropped_frames_repeat_the_previous_frame():
    clean, real = _clean(), tiny(tracker_drop_frames=0.5)
    a, b = clean.hands["right"], real.hands["right"]
    held = [t for t in range(1, 5) if np.array_equal(b.hand_pose[t], b.hand_pose[t - 1])]
    assert len(held) == 2  # round(0.5 * 4)
    np.testing.assert_array_equal(b.hand_pose[0], a.hand_pose[0])
    for t in range(5):
        if t not in held:
            np.testing.assert_array_equal(b.transl[t], a.transl[t])


def test_swapped_frames_exchange_adjacent_pairs():
    clean, real = _clean(), tiny(tracker_swap_frames=0.5)
    a, b = clean.hands["right"].transl, real.hands["right"].transl
    swapped = [t for t in range(4) if np.array_equal(b[t], a[t + 1]) and np.array_equal(b[t + 1], a[t])]
    assert len(swapped) == 2 and swapped[1] - swapped[0] >= 2
    same = [t for t in range(5) if np.array_equal(a[t], b[t])]
    assert len(same) == 1


# -- plain objects ---------------------------------------------------------------------


def test_plain_object_has_one_colour_and_low_image_variance():
    checker, plain = _clean(), tiny(object_texture="plain")
    assert plain.object_colors.astype(float).std(axis=0).max() < 4
    assert checker.object_colors.astype(float).std(axis=0).max() > 40
    # Where the two captures differ is the visible object; plain, it varies by its shading only.
    ratios = []
    for fc, fp in zip(checker.frames, plain.frames):
        for a, b in zip(fc.images, fp.images):
            obj = np.any(a != b, axis=-1) & ~ndimage.binary_dilation(np.all(a == b, axis=-1))
            if obj.sum() > 20:
                ratios.append(b[obj].astype(float).std(axis=0).mean() / a[obj].astype(float).std(axis=0).mean())
    assert ratios and np.median(ratios) < 0.5


# -- preset and command line -----------------------------------------------------------


def test_rig_preset_combines_the_options_and_fields_override_it():
    rig = SynthConfig.preset("rig", frames=7, mask_error_px=1)
    assert rig.background == "texture" and rig.jpeg_quality == 85 and rig.tracker_model == "drift"
    assert rig.read_noise == 3.0 and rig.exposure_jitter == rig.white_balance_jitter == 0.15
    assert rig.calib_rot_deg == 0.1 and rig.calib_transl_mm == 0.5
    assert rig.mask_error_px == 1 and rig.frames == 7
    assert SynthConfig.preset("clean") == SynthConfig()
    with pytest.raises(ConfigError, match=r"field 'realism' is 'lab', expected one of \('clean', 'rig'\)"):
        SynthConfig.preset("lab")


def test_cli_takes_a_realism_preset_and_field_settings(tmp_path, capsys):
    from dytact_core.capture import load_capture
    from dytact_nodes.cli import main

    out = tmp_path / "cap"
    rc = main(["synth", "--out", str(out), "--views", "2", "--heldout-views", "1", "--frames", "5",
               "--resolution", "32", "--realism", "rig", "--set", "masks=false", "--set", "background_plate=yes",
               "--set", "supersample=1", "--set", "object_points=100"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "realism: background=texture, background_plate=True, masks=False, mask_error_px=3" in text
    cap = load_capture(out)
    assert cap.frames[0].masks is None and len(cap.backgrounds) == 2
    assert cap.meta["config"]["jpeg_quality"] == 85 and cap.meta["config"]["supersample"] == 1


@pytest.mark.parametrize("args,match", [
    (["--set", "colour=red"], r"--set 'colour=red': expected KEY=VALUE with KEY one of \["),
    (["--set", "jpeg_quality=high"], r"field 'jpeg_quality' must be an integer, got 'high'"),
    (["--set", "jpeg_quality=101"], r"field 'jpeg_quality' must be an integer in 0..100"),
    (["--set", "masks=maybe"], r"field 'masks' must be true or false"),
    (["--realism", "lab"], r"field 'realism' is 'lab'"),
])
def test_cli_reports_bad_realism_settings_in_one_line(tmp_path, capsys, args, match):
    from dytact_nodes.cli import main

    rc = main(["synth", "--out", str(tmp_path / "x"), *args])
    assert rc == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and re.search(match, err)
