"""The synthesizer's realism ladder: each option changes only the inputs, and does what it says."""
from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np
import pytest
from scipy import ndimage

from dytact_core.errors import ConfigError
from dytact_core.synth import SynthConfig, generate_capture
from dytact_core.synth.generate import REALISM_FIELDS
from dytact_core.synth.mesh_render import SceneMesh, render_background, render_scene
from dytact_core.synth.realism import blemish_radius, grow_or_shrink, segmentation_errors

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
]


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
    assert_same_truth(clean, real)
    assert_same_tracker(clean, real)
    np.testing.assert_array_equal(clean.object_points, real.object_points)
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
])
def test_bad_realism_fields_are_refused(field, value, match):
    with pytest.raises(ConfigError, match=match):
        SynthConfig(**{field: value}).validate()
