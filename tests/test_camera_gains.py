"""Per-camera colour gains (FitConfig.camera_gains): how renders use them, their
normalisation, checkpoints, and that a fit learns a camera's exposure."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from dytact_core.fit import FitData, fit_window, init_state, load_checkpoint, preset, save_checkpoint
from dytact_core.fit.views import render_views
from dytact_core.render import rasterize
from dytact_core.synth import SynthConfig, generate_capture


@pytest.fixture(scope="module")
def capture():
    return generate_capture(SynthConfig(object="sphere", frames=5, views=3, heldout_views=1, width=64, height=64,
                                        supersample=1, object_points=200, seed=2))


def _reference(model, frame, data, gains, background, backgrounds):
    """By hand: the scene rendered over black, its colours scaled per camera, then the
    background (solid or per camera) behind it with weight 1 - alpha."""
    scene = model.scene(frame)
    out = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, data.viewmats, data.Ks,
                    data.width, data.height, background=torch.zeros(3))
    C = data.viewmats.shape[0]
    images = []
    for c in range(C):
        behind = backgrounds[c] if backgrounds is not None else torch.tensor(background).expand(data.height,
                                                                                               data.width, 3)
        images.append(out.colors[c] * gains[c] + (1.0 - out.alphas[c]) * behind)
    return torch.stack(images).clamp(0, 1)


@pytest.mark.parametrize("behind", ["solid", "images"])
def test_render_views_scales_the_scene_and_not_the_background(capture, behind):
    config = preset("tiny", camera_gains=True)
    model = init_state(capture, config).model
    data = FitData.from_capture(capture, config)
    gains = torch.tensor([[1.3, 1.0, 0.7], [0.8, 0.9, 1.1], [1.0, 1.2, 1.0]])
    background = (0.2, 0.4, 0.6)
    backgrounds = torch.rand(3, data.height, data.width, 3, generator=torch.Generator().manual_seed(0)) \
        if behind == "images" else None
    with torch.no_grad():
        got = render_views(model, 1, data.viewmats, data.Ks, data.width, data.height, background,
                           backgrounds=backgrounds, gains=gains)
        want = _reference(model, 1, data, gains, background, backgrounds)
        plain = render_views(model, 1, data.viewmats, data.Ks, data.width, data.height, background,
                             backgrounds=backgrounds, gains=torch.ones(3, 3))
        no_gains = render_views(model, 1, data.viewmats, data.Ks, data.width, data.height, background,
                                backgrounds=backgrounds)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    torch.testing.assert_close(plain, no_gains, atol=1e-5, rtol=0)  # gain 1 is no gain
    assert float((got - no_gains).abs().max()) > 0.05


def test_gains_have_a_geometric_mean_of_one(capture):
    model = init_state(capture, preset("tiny", camera_gains=True)).model
    assert model.log_gains.shape == (3, 3)
    with torch.no_grad():
        model.log_gains.copy_(torch.tensor([[0.3, -0.1, 0.0], [0.5, 0.2, 0.1], [-0.2, 0.4, 0.2]]))
    g = model.camera_gains(torch.arange(3))
    torch.testing.assert_close(g.log().mean(0), torch.zeros(3), atol=1e-6, rtol=0)
    # Shifting every camera's log gain alike changes nothing: only the differences count.
    with torch.no_grad():
        model.log_gains += 0.7
    torch.testing.assert_close(model.camera_gains(torch.arange(3)), g, atol=1e-6, rtol=0)
    assert init_state(capture, preset("tiny")).model.camera_gains(torch.arange(3)) is None  # off by default


def test_estimated_gains_recover_the_cameras_exposures(capture):
    """Images made from the model's own renders times known per-camera gains: the
    estimate gives those gains back, normalised to a geometric mean of 1."""
    from dytact_core.fit.appearance import GAIN_MIN_ALPHA, estimate_camera_gains

    config = preset("tiny", camera_gains=True)
    state = init_state(capture, config)
    data = FitData.from_capture(capture, config)
    true = torch.tensor([[0.8, 0.9, 1.0], [1.25, 1.1, 0.95], [1.0, 1.0, 1.2]])
    with torch.no_grad():
        for j in range(capture.num_frames):
            scene = state.model.scene(j)
            out = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                            data.viewmats, data.Ks, data.width, data.height, background=torch.zeros(3))
            data.images[j] = out.colors * true[:, None, None, :]
            assert (out.alphas >= GAIN_MIN_ALPHA).sum() > 50  # enough solid pixels to measure
    estimate_camera_gains(state, data, capture.num_frames)
    want = true / true.log().mean(0).exp()
    torch.testing.assert_close(state.model.camera_gains(torch.arange(3)), want, atol=1e-4, rtol=0)
    # Off: nothing to estimate, nothing changes.
    off = init_state(capture, preset("tiny"))
    estimate_camera_gains(off, data, capture.num_frames)
    assert off.model.log_gains is None


def test_a_fit_finds_which_camera_is_brighter(capture, tmp_path):
    """Camera 1's images 25% brighter, camera 0's 20% darker: the fit's gains say so,
    they are not trained by the optimiser, and they survive a checkpoint."""
    bright = copy.deepcopy(capture)
    for fr in bright.frames:
        fr.images[0] = np.clip(fr.images[0].astype(np.float32) * 0.8, 0, 255).astype(np.uint8)
        fr.images[1] = np.clip(fr.images[1].astype(np.float32) * 1.25, 0, 255).astype(np.uint8)
    config = preset("tiny", iterations=30, camera_gains=True)
    state = fit_window(bright, (0, bright.num_frames), init_state(bright, config), progress=False)
    assert not state.model.log_gains.requires_grad and "camera_gains" not in state.optimizers
    g = state.model.camera_gains(torch.arange(3)).detach()
    ratio = (g[1] / g[0]).mean()
    assert float(ratio) > 1.3, g  # true ratio 1.25 / 0.8 = 1.56
    assert float(g[1].mean()) > 1.0 > float(g[0].mean())
    path = save_checkpoint(state, tmp_path / "ckpt.pt")
    back = load_checkpoint(path, bright)
    torch.testing.assert_close(back.model.camera_gains(torch.arange(3)), g)
    assert math.isfinite(float(g.sum()))
