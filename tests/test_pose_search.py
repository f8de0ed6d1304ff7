"""The local object pose search that re-tracking can add (FitConfig.retrack_search)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dytact_core.errors import ConfigError
from dytact_core.fit import preset
from dytact_core.fit.tracking import search_object_pose
from dytact_core.surfels import matrix_to_quat
from dytact_core.surfels.objects import ObjectSurfels


def _object(frames: int = 2) -> ObjectSurfels:
    pts = np.random.default_rng(0).normal(size=(200, 3)) * 0.03 + np.array([0.1, 0.0, 0.4])
    return ObjectSurfels.from_points(pts, None, num_frames=frames, name="o")


def _surfel_error(obj: ObjectSurfels, frame: int, target: torch.Tensor):
    """A stand-in for the image error: how far the frame's surfels are from where `target` puts them."""
    return lambda: float((obj.world(frame)[0] - target).norm(dim=1).mean())


def test_search_walks_a_shifted_pose_back():
    obj = _object()
    truth = obj.world(1)[0].detach().clone()
    with torch.no_grad():
        obj.pose_trans[1] += torch.tensor([0.004, -0.004, 0.0])
    score = _surfel_error(obj, 1, truth)
    before = score()
    kept = search_object_pose(obj, 1, score, step=0.004)
    assert kept >= 2 and score() < 0.1 * before
    np.testing.assert_allclose(obj.pose_trans[1].detach().numpy(), obj.pose_trans[0].detach().numpy(), atol=1e-6)
    # Frame 0 is not touched.
    np.testing.assert_array_equal(obj.pose_trans[0].detach().numpy(), np.zeros(3, dtype=np.float32))


def test_search_turns_about_the_object_centre():
    obj = _object()
    truth = obj.world(1)[0].detach().clone()
    centre = truth.mean(0)
    angle = 0.004 / float((obj.params["means"] - obj.params["means"].mean(0)).norm(dim=1).pow(2).mean().sqrt())
    c, s = np.cos(angle), np.sin(angle)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    with torch.no_grad():
        obj.pose_quats[1] = matrix_to_quat(R)
        obj.pose_trans[1] = centre - R @ centre
    score = _surfel_error(obj, 1, truth)
    before = score()
    assert search_object_pose(obj, 1, score, step=0.004) >= 1
    assert score() < 0.05 * before


def test_search_keeps_a_pose_that_no_move_improves():
    obj = _object()
    truth = obj.world(1)[0].detach().clone()
    q, t = obj.pose_quats[1].detach().clone(), obj.pose_trans[1].detach().clone()
    assert search_object_pose(obj, 1, _surfel_error(obj, 1, truth), step=0.002) == 0
    assert torch.equal(obj.pose_quats[1].detach(), q) and torch.equal(obj.pose_trans[1].detach(), t)


def test_retrack_search_is_checked():
    assert preset("tiny", retrack_search=0.002).retrack_search == 0.002
    with pytest.raises(ConfigError, match="'retrack_search' must be in"):
        preset("tiny", retrack_search=-0.001)


def test_retracking_searches_only_frames_whose_error_jumps(monkeypatch):
    from dataclasses import replace

    from dytact_core.fit import FitData
    from dytact_core.fit.tracking import retrack_objects
    from dytact_core.fit.views import render_views
    from dytact_core.pipeline import estimate_contacts
    from dytact_core.synth import SynthConfig, generate_capture

    capture = generate_capture(SynthConfig(frames=6, views=2, heldout_views=0, width=96, height=96, supersample=1,
                                           object_points=300))
    config = preset("tiny", iterations=10, retrack_search=0.003)
    state = estimate_contacts(capture, config, progress=False).state
    data = FitData.from_capture(capture, config)
    # Targets the model explains (up to a little noise): no frame's error jumps.
    gen = torch.Generator().manual_seed(0)
    for j in range(6):
        render = render_views(state.model, j, data.viewmats, data.Ks, 96, 96)
        data.images[j] = render + 0.002 * torch.randn(render.shape, generator=gen)
    obj = state.model.objects[0]
    poses = obj.pose_trans.detach().clone(), obj.pose_quats.detach().clone()

    def retrack(search: float) -> tuple[torch.Tensor, torch.Tensor]:
        state.config = replace(state.config, retrack_search=search)
        retrack_objects(state, data, 0, 6)
        return obj.pose_trans.detach().clone(), obj.pose_quats.detach().clone()

    def restore(trans: torch.Tensor) -> None:
        with torch.no_grad():
            obj.pose_trans.copy_(trans)
            obj.pose_quats.copy_(poses[1])

    plain = retrack(0.0)
    restore(poses[0])
    searched = retrack(0.003)
    assert torch.equal(plain[0], searched[0]) and torch.equal(plain[1], searched[1])
    # Frame 5 pushed 9 mm off, with the candidate poses out of the way (each frame keeps its own):
    # its error jumps, so it and no other frame is searched, and the search lowers its error.
    import dytact_core.fit.tracking as tracking

    searched_frames = []

    def spy(obj, frame, score, step, **kw):
        searched_frames.append(frame)
        return search_object_pose(obj, frame, score, step, **kw)

    monkeypatch.setattr(tracking, "init_object_pose", lambda *args, **kwargs: None)
    monkeypatch.setattr(tracking, "search_object_pose", spy)
    shifted = poses[0].clone()
    shifted[5] += torch.tensor([0.009, 0.0, 0.0])
    restore(shifted)
    error = tracking._image_error(state.model, data, 5, state.config)
    before = error()
    trans, _ = retrack(0.003)
    assert searched_frames == [5]
    assert error() < before and torch.equal(trans[:5], poses[0][:5])
