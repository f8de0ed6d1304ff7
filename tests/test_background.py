"""Background images behind the fit: estimation from frames, plates, the silhouette band,
compositing in the fit, and the fit's health report."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dytact_core.errors import ConfigError
from dytact_core.fit import FitData, preset
from dytact_core.fit.background import (boundary_weights, estimate_backgrounds, footprint_backgrounds, grow_masks,
                                        plate_backgrounds)
from dytact_core.fit.state import init_state
from dytact_core.fit.window import fit_window
from dytact_core.fit.health import MIN_TRAINING_PSNR, fit_health, training_psnr
from dytact_core.losses import mask_loss
from dytact_core.pipeline import estimate_contacts
from dytact_core.synth import SynthConfig, generate_capture


def _scene(T: int = 7, C: int = 2, H: int = 20, W: int = 24, seed: int = 0):
    """Random static backgrounds with a square foreground that moves across them."""
    rng = np.random.default_rng(seed)
    bg = rng.random((C, H, W, 3), dtype=np.float32)
    images = np.repeat(bg[None], T, axis=0).copy()
    masks = np.zeros((T, C, H, W), dtype=np.float32)
    for t in range(T):
        masks[t, :, 4:10, 2 + 2 * t:8 + 2 * t] = 1.0
    images[masks > 0] = rng.random((int((masks > 0).sum()), 3), dtype=np.float32)
    return images, masks, bg


def _reference_estimate(images, masks, tolerance):
    """Pixel by pixel: the median over the frames where the grown mask leaves the pixel out."""
    grown = grow_masks(masks, tolerance)
    T, C, H, W, _ = images.shape
    med = np.zeros((C, H, W, 3), dtype=np.float32)
    known = np.zeros((C, H, W), dtype=bool)
    for c in range(C):
        for y in range(H):
            for x in range(W):
                free = [t for t in range(T) if not grown[t, c, y, x]]
                if free:
                    known[c, y, x] = True
                    med[c, y, x] = np.median(images[free, c, y, x], axis=0)
    return med, known


@pytest.mark.parametrize("tolerance", [0, 1, 3])
def test_estimate_matches_the_pixel_by_pixel_median(tolerance):
    images, masks, bg = _scene()
    est = estimate_backgrounds(images, masks, tolerance)
    med, known = _reference_estimate(images, masks, tolerance)
    np.testing.assert_array_equal(est.known, known)
    np.testing.assert_allclose(est.images[known], med[known], rtol=0, atol=1e-7)
    assert est.source == "frames"
    # Where any frame showed the background, the estimate is the background itself.
    np.testing.assert_allclose(est.images[known], bg[known], atol=1e-7)
    # Rows the square (rows 4-9) never comes near are background in every frame.
    assert known[:, 0, :].all() and known[:, -1, :].all()


def test_estimate_without_masks_is_the_median_of_all_frames():
    images, _, bg = _scene(T=9)
    est = estimate_backgrounds(images, None, 2)
    np.testing.assert_allclose(est.images, np.median(images, axis=0), atol=1e-7)
    assert est.known.all()
    # The square covers each pixel in at most 3 of 9 frames, so the median is the background.
    np.testing.assert_allclose(est.images, bg, atol=1e-7)


def _scene_with_a_still_object(T: int = 9, C: int = 2, H: int = 20, W: int = 24, seed: int = 1):
    """`_scene`'s moving square plus a square that never moves (an object left standing)."""
    images, masks, bg = _scene(T, C, H, W, seed)
    rng = np.random.default_rng(seed + 1)
    still = np.zeros((C, H, W), dtype=bool)
    still[:, 13:18, 15:21] = True
    images[:, still] = rng.random((int(still.sum()), 3), dtype=np.float32)
    masks = np.maximum(masks, still[None].astype(np.float32))
    return images, masks, bg, still


@pytest.mark.parametrize("margin", [0, 1, 2])
def test_footprint_estimate_matches_the_pixel_by_pixel_median(margin):
    images, masks, bg, still = _scene_with_a_still_object()
    fallback = np.full(bg.shape, 0.5, dtype=np.float32)
    est = footprint_backgrounds(images, masks > 0.5, margin, fallback)
    med, known = _reference_estimate(images, masks, margin)
    assert est.known.all() and est.source == "frames"
    np.testing.assert_allclose(est.images[known], med[known], rtol=0, atol=1e-7)
    np.testing.assert_allclose(est.images[known], bg[known], atol=1e-7)
    # The still square is in every frame: no frame shows what is behind it, so it is
    # filled from the background around it, never left as the square's own colour.
    assert not known[:, still[0]].any()
    hidden = est.images[:, still[0]]
    assert np.isfinite(hidden).all() and hidden.min() >= 0.0 and hidden.max() <= 1.0
    square = images[0][:, still[0]]
    assert np.abs(hidden - square).mean() > 0.1
    # The median of all frames keeps the still square: the failure this estimate avoids.
    np.testing.assert_allclose(estimate_backgrounds(images, None, 0).images[:, still[0]], square, atol=1e-7)


def test_footprint_estimate_keeps_the_fallback_of_a_camera_never_seen_uncovered():
    images, masks, bg, _ = _scene_with_a_still_object(C=2)
    feet = masks > 0.5
    feet[:, 1] = True  # camera 1 is covered everywhere in every frame
    fallback = np.random.default_rng(3).random(bg.shape, dtype=np.float32)
    est = footprint_backgrounds(images, feet, 1, fallback)
    np.testing.assert_array_equal(est.images[1], fallback[1])
    with pytest.raises(ConfigError, match="footprints must be"):
        footprint_backgrounds(images, feet[:, :1], 1, fallback)


def test_a_fit_without_masks_or_plates_estimates_its_background_outside_its_footprint():
    capture = generate_capture(_tiny(background="texture", masks=False))
    config = preset("tiny", background_model="images", iterations=4)
    data = FitData.from_capture(capture, config)
    before = data.backgrounds.clone()
    T = capture.num_frames
    fit_window(capture, (0, T), init_state(capture, config), data=data, progress=False)
    assert not torch.equal(data.backgrounds, before)  # re-estimated during the fit
    off = config.override(background_margin=0)
    data_off = FitData.from_capture(capture, off)
    fit_window(capture, (0, T), init_state(capture, off), data=data_off, progress=False)
    assert torch.equal(data_off.backgrounds, before)  # margin 0: the median of all frames throughout


def test_estimate_checks_shapes():
    images, masks, _ = _scene()
    with pytest.raises(ConfigError, match=r"images must be \[T, C, H, W, 3\]"):
        estimate_backgrounds(images[..., 0], masks, 1)
    with pytest.raises(ConfigError, match="masks must be"):
        estimate_backgrounds(images, masks[:, :1], 1)


def test_boundary_weights_skip_a_band_around_the_outline():
    masks = np.zeros((1, 30, 30), dtype=np.float32)
    masks[0, 10:20, 10:20] = 1.0
    w = boundary_weights(masks, 2)[0]
    assert w.dtype == np.float32 and set(np.unique(w)) == {0.0, 1.0}
    # Far inside and far outside count; right at the edge (either side) does not.
    assert w[15, 15] == 1 and w[2, 2] == 1
    assert w[10, 15] == 0 and w[9, 15] == 0 and w[8, 15] == 0 and w[11, 15] == 0
    # A dilation or erosion by up to 2 px changes only pixels the band skips.
    grown = grow_masks(masks, 2)[0]
    assert np.all(w[grown != (masks[0] > 0.5)] == 0)
    np.testing.assert_array_equal(boundary_weights(masks, 0), np.ones_like(masks))


def test_plates_are_resized_to_the_fitting_size():
    plate = np.full((40, 60, 3), 128, dtype=np.uint8)
    out = plate_backgrounds([plate, plate], 30, 20)
    assert out.images.shape == (2, 20, 30, 3) and out.known.all() and out.source == "plate"
    np.testing.assert_allclose(out.images, 128 / 255.0, atol=1e-6)


def test_weighted_mask_loss_by_hand():
    alphas = torch.tensor([[[[0.2], [1.0]], [[0.0], [0.5]]]])  # [1, 2, 2, 1]
    mask = torch.tensor([[[[0.0], [1.0]], [[1.0], [1.0]]]])
    assert float(mask_loss(alphas, mask)) == pytest.approx((0.2 + 0 + 1 + 0.5) / 4)
    weights = torch.tensor([[[[1.0], [1.0]], [[0.0], [1.0]]]])
    assert float(mask_loss(alphas, mask, weights)) == pytest.approx((0.2 + 0 + 0 + 0.5) / 4)
    with pytest.raises(ConfigError, match="weights"):
        mask_loss(alphas, mask, weights[..., :1, :])


def _tiny(**synth) -> SynthConfig:
    return SynthConfig(object="sphere", frames=5, views=2, heldout_views=1, width=64, height=64, supersample=1,
                       object_points=200, **synth)


def test_fit_data_uses_the_plates_and_the_whole_image():
    capture = generate_capture(_tiny(background="texture", background_plate=True))
    data = FitData.from_capture(capture, preset("tiny", background_model="images", mask_tolerance=1))
    assert data.background_source == "plate" and data.foreground == "masks and plate"
    np.testing.assert_allclose(data.backgrounds.numpy(), np.stack(capture.backgrounds) / 255.0, atol=1e-6)
    # The targets are the captured images, background included: nothing is masked away.
    np.testing.assert_allclose(data.images[3, 1].numpy(), capture.frames[3].images[1] / 255.0, atol=1e-6)
    assert data.mask_weights is not None and float(data.mask_weights.min()) == 0.0
    solid = FitData.from_capture(capture, preset("tiny", background_model="solid", mask_tolerance=0))
    assert solid.backgrounds is None and solid.foreground == "masks" and solid.mask_weights is None
    # A render over black put in front of the background: alpha 0 shows the plate, alpha 1 the render.
    colors, alphas = torch.zeros(2, 64, 64, 3), torch.zeros(2, 64, 64, 1)
    alphas[:, :32] = 1.0
    out = data.composite(colors, alphas, torch.tensor([0, 1]))
    np.testing.assert_allclose(out[:, 32:].numpy(), data.backgrounds[:, 32:].numpy())
    assert float(out[:, :32].abs().max()) == 0.0


def test_without_masks_or_plates_the_background_comes_from_the_frames():
    capture = generate_capture(_tiny(background="texture", masks=False))
    config = preset("tiny", background_model="images")
    data = FitData.from_capture(capture, config)
    assert data.masks is None and data.background_source == "frames" and data.foreground == "frames"
    result = estimate_contacts(capture, config.override(iterations=3), progress=False)
    assert any(w.startswith("the fit ran without foreground information (no masks, no background plates): the "
                            "background was estimated from the frames") for w in result.health["warnings"])
    assert FitData.from_capture(capture, preset("tiny", background_model="solid")).foreground == "none"


def test_health_warns_about_a_fit_without_foreground_information():
    capture = generate_capture(_tiny(background="texture", masks=False))
    result = estimate_contacts(capture, preset("tiny", iterations=10, background_model="solid"), progress=False)
    health = result.health
    assert health["foreground"] == "none" and health["background"] == "solid"
    assert any("without foreground information" in w for w in health["warnings"])
    # Surfels in front of black cannot explain a cluttered background.
    assert health["training_psnr"] < MIN_TRAINING_PSNR
    assert any("training-view PSNR" in w for w in health["warnings"])
    assert set(health["hand_offset_mm"]) == {"right"} and health["hand_offset_mm"]["right"] >= 0


def test_training_psnr_is_the_psnr_of_the_pooled_views():
    capture = generate_capture(_tiny())
    config = preset("tiny", iterations=5, background_model="solid")
    result = estimate_contacts(capture, config, progress=False)
    data = FitData.from_capture(capture, config)
    from dytact_core.fit.views import render_views

    se = []
    for j in range(capture.num_frames):
        r = render_views(result.state.model, j, data.viewmats, data.Ks, 64, 64)
        se.append(((r - data.images[j]) ** 2).double().numpy())
    want = -10 * np.log10(np.mean(se))
    assert training_psnr(result.state.model, data, range(5), config) == pytest.approx(want, rel=1e-5)
    health = fit_health(result.state.model, data, range(5), config)
    assert health["training_psnr"] == pytest.approx(result.health["training_psnr"])
    assert health["foreground"] == "masks"


def test_health_names_a_frame_whose_object_pose_went_astray():
    from dytact_core.fit.views import render_views

    capture = generate_capture(_tiny())
    config = preset("tiny", iterations=10, background_model="solid")
    result = estimate_contacts(capture, config, progress=False)
    data = FitData.from_capture(capture, config)
    model = result.state.model
    # Targets the model explains up to a little noise (about 40 dB), so one frame's error stands out.
    gen = torch.Generator().manual_seed(0)
    for j in range(5):
        render = render_views(model, j, data.viewmats, data.Ks, 64, 64)
        data.images[j] = render + 0.01 * torch.randn(render.shape, generator=gen)
    before = fit_health(model, data, range(5), config)
    assert min(before["frame_psnr"]) > 35 and not any("frames [" in w for w in before["warnings"])
    with torch.no_grad():
        model.objects[0].pose_trans[3] += torch.tensor([0.02, 0.0, 0.0])
    after = fit_health(model, data, range(5), config)
    assert after["frame_psnr"][3] < before["frame_psnr"][3] - 3
    assert after["frame_psnr"][:3] == before["frame_psnr"][:3]
    assert any(w.startswith("frames [3] render more than 3 dB worse") for w in after["warnings"]), after["warnings"]
