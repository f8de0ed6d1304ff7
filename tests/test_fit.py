"""Window fitter: configuration, resume-exactness, warm start and the fast end-to-end case."""
from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import torch

from dytact_core.errors import ConfigError, FitError
from dytact_core.fit import FitConfig, fit_window, init_state, load_checkpoint, preset, save_checkpoint
from dytact_core.fit.checkpoint import CHECKPOINT_VERSION
from dytact_core.fit.data import FitData
from dytact_core.fit.window import pose_smoothness
from dytact_core.pipeline import estimate_contacts, windows
from dytact_core.synth import SynthConfig, generate_capture


@pytest.fixture(scope="module")
def tiny_capture():
    return generate_capture(SynthConfig(views=3, heldout_views=1, frames=5, width=64, height=64, seed=3))


def _params(state) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in state.model.state_dict().items()}


def test_config_round_trip_and_overrides():
    cfg = preset("cpu", iterations=7, **{"density.enabled": False, "lr.colors": 0.1})
    assert cfg.iterations == 7 and cfg.density.enabled is False and cfg.lr.colors == 0.1
    back = FitConfig.from_dict(cfg.to_dict())
    assert back == cfg


@pytest.mark.parametrize(
    "change,match",
    [
        ({"iterations": 0}, r"field 'iterations' must be positive, got 0"),
        ({"backend": "opengl"}, r"field 'backend' must be auto\|cpu\|torch\|gsplat, got 'opengl'"),
        ({"density.nope": 1}, r"unknown field 'density.nope'"),
        ({"bogus": 1}, r"unknown field 'bogus'"),
    ],
)
def test_config_errors(change, match):
    with pytest.raises(ConfigError, match=match):
        preset("tiny", **change)


def test_unknown_preset():
    with pytest.raises(ConfigError, match=r"unknown preset 'fast'"):
        preset("fast")


def test_windows_cover_every_frame():
    assert windows(10, 0) == [(0, 10)]
    assert windows(10, 4) == [(0, 4), (4, 8), (8, 10)]
    assert windows(10, 4, 2) == [(0, 4), (2, 6), (4, 8), (6, 10)]
    with pytest.raises(ConfigError, match=r"field 'stride' must be in \[1, window=4\], got 5"):
        windows(10, 4, 5)


# The paper's model (tracked MANO kept, refinement MLP) and the cpu default (pose correction, no MLP).
@pytest.mark.parametrize("pose_refine", [False, True])
def test_resumed_fit_continues_exactly(tiny_capture, tmp_path, pose_refine):
    cfg = preset("tiny", iterations=8, threads=1, window=3, hand_pose_refine=pose_refine, use_refine=not pose_refine,
                 **{"density.refine_start_iter": 2, "density.refine_every": 3})
    data = FitData.from_capture(tiny_capture, cfg)
    straight = fit_window(tiny_capture, (0, 3), init_state(tiny_capture, cfg), data=data, progress=False)

    first = fit_window(tiny_capture, (0, 3), init_state(tiny_capture, cfg), data=data, progress=False, stop_after=5)
    assert first.window_step == 5
    save_checkpoint(first, tmp_path / "ck.pt")
    resumed = load_checkpoint(tmp_path / "ck.pt", tiny_capture)
    resumed = fit_window(tiny_capture, (0, 3), resumed, data=data, progress=False)

    assert resumed.step == straight.step == 8
    a, b = _params(straight), _params(resumed)
    assert a.keys() == b.keys()
    # Densification ran at steps 3 and 6, on both sides of the interruption,
    # so the surfel counts must agree too.
    for k in a:
        assert a[k].shape == b[k].shape, k
        # Same operations in the same order on the same thread count: bitwise equal.
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_warm_start_keeps_previous_window_poses(tiny_capture):
    cfg = preset("tiny", iterations=4, window=2)
    data = FitData.from_capture(tiny_capture, cfg)
    state = fit_window(tiny_capture, (0, 2), init_state(tiny_capture, cfg), data=data, progress=False)
    poses_before = state.model.objects[0].pose_trans.detach().clone()
    state = fit_window(tiny_capture, (2, 4), state, data=data, progress=False)
    poses_after = state.model.objects[0].pose_trans.detach()
    # Frames of the finished window are frozen; new frames started from the last fitted one.
    torch.testing.assert_close(poses_after[:2], poses_before[:2], rtol=0, atol=0)
    assert state.fitted_until == 4 and state.step == 8


class _RunsCode:
    """A pickle payload that calls os.system when a full unpickler loads it."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_checkpoint_errors(tiny_capture, tmp_path):
    with pytest.raises(FitError, match=r"missing.pt: checkpoint does not exist"):
        load_checkpoint(tmp_path / "missing.pt", tiny_capture)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(FitError, match=r"bad.pt: not a readable checkpoint"):
        load_checkpoint(bad, tiny_capture)
    # A pickle torch's restricted unpickler cannot parse is unreadable, not run.
    marker = tmp_path / "marker"
    framed = tmp_path / "framed.pt"
    framed.write_bytes(pickle.dumps({"config": _RunsCode(marker)}, protocol=4))
    with pytest.raises(FitError, match=r"framed.pt: not a readable checkpoint \(UnpicklingError"):
        load_checkpoint(framed, tiny_capture)
    assert not marker.exists()


@pytest.mark.parametrize("writer", ["torch", "pickle"])
def test_checkpoint_that_runs_code_is_refused(tiny_capture, tmp_path, writer):
    marker = tmp_path / "marker"
    evil = tmp_path / "checkpoint.pt"
    payload = {"version": CHECKPOINT_VERSION, "config": _RunsCode(marker)}
    if writer == "torch":
        torch.save(payload, evil)
    else:
        evil.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(FitError, match=r"checkpoint.pt: refused: the checkpoint holds something other than "
                                       r"tensors and plain values \(.*GLOBAL posix.system.*\); "
                                       r"loading it could run code"):
        load_checkpoint(evil, tiny_capture)
    assert not marker.exists()


def test_checkpoint_missing_fields_and_old_version(tiny_capture, tmp_path):
    partial = tmp_path / "partial.pt"
    torch.save({"version": CHECKPOINT_VERSION, "config": {}}, partial)
    with pytest.raises(FitError, match=r"partial.pt: checkpoint lacks field\(s\) \['model', "):
        load_checkpoint(partial, tiny_capture)
    old = tmp_path / "old.pt"
    torch.save({"version": 2}, old)  # before the camera gains
    with pytest.raises(FitError, match=rf"old.pt: field 'version' is 2, expected {CHECKPOINT_VERSION}"):
        load_checkpoint(old, tiny_capture)
    # A config field this version does not know (a checkpoint from another version).
    unknown = tmp_path / "unknown.pt"
    torch.save({"version": CHECKPOINT_VERSION, **{k: {} for k in ("model", "optimizers", "strategy_states", "counters")},
                "config": {**preset("tiny").to_dict(), "retired_option": 1}, "generator": torch.zeros(1),
                "torch_rng": torch.zeros(1), "numpy_rng": [], "python_rng": [], "history": []}, unknown)
    with pytest.raises(FitError, match=r"unknown.pt: field 'config': FitConfig: unknown field\(s\) \['retired_option'\]"):
        load_checkpoint(unknown, tiny_capture)


def test_fit_window_rejects_bad_range(tiny_capture):
    with pytest.raises(ConfigError, match=r"frame range \[3, 9\) outside the capture's 5 frames"):
        fit_window(tiny_capture, (3, 9), config=preset("tiny"), progress=False)


def test_end_to_end_tiny_capture_gives_contacts(tiny_capture):
    """The fast end-to-end case: synthesize, fit, read contacts."""
    cfg = preset("tiny", iterations=15, window=3, stride=2)
    result = estimate_contacts(tiny_capture, cfg, progress=False)
    assert len(result.instant) == tiny_capture.num_frames
    np.testing.assert_array_equal(result.stamps_ns, tiny_capture.stamps_ns)
    for j, per_side in enumerate(result.instant):
        for side, contact in per_side.items():
            assert contact.stamp_ns == int(tiny_capture.stamps_ns[j])
            assert np.all(contact.distance < cfg.tau)
    acc = result.accumulated["right"]
    assert acc.num_frames == tiny_capture.num_frames
    # The synthetic hand grasps the object: some frames must show contact.
    gt_frames = tiny_capture.gt.contact["right"].any(axis=1)
    assert gt_frames.any()
    assert acc.per_vertex.max() > 0
    history = result.state.history
    assert history[-1]["psnr"] > history[0]["psnr"]


def _rigid(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q, rng.normal(size=3) * 0.02


def test_object_pose_follows_the_holding_hand(tiny_capture):
    from dytact_core.fit.tracking import init_object_pose

    state = init_state(tiny_capture, preset("tiny", hand_pose_refine=False))  # vertices set below
    model, obj = state.model, state.model.objects[0]
    surfels = obj.world(0)[0].detach()
    V = model.hand_vertices("right", 0).shape[0]
    R, t = _rigid(0)
    with torch.no_grad():
        verts = model.vertices_right
        verts[0] = surfels[torch.arange(V) % surfels.shape[0]]  # a hand lying on the object
        verts[1] = verts[0] @ torch.from_numpy(R).float().T + torch.from_numpy(t).float()
    init_object_pose(model, obj, 1, follow_distance=0.01)
    expected = np.eye(4)
    expected[:3, :3], expected[:3, 3] = R, t  # frame 0's pose is the identity
    np.testing.assert_allclose(obj.pose_matrix(1).detach().numpy(), expected, atol=1e-5)


def test_object_pose_is_copied_when_no_hand_is_near(tiny_capture):
    from dytact_core.fit.tracking import init_object_pose

    state = init_state(tiny_capture, preset("tiny", hand_pose_refine=False))  # vertices set below
    model, obj = state.model, state.model.objects[0]
    with torch.no_grad():
        model.vertices_right[0] += 1.0  # a metre away
        obj.pose_trans[0] = torch.tensor([0.01, 0.0, 0.0])
    init_object_pose(model, obj, 1, follow_distance=0.01)
    torch.testing.assert_close(obj.pose_matrix(1), obj.pose_matrix(0))


@pytest.mark.parametrize("truth", ["stays", "carried"])
def test_training_images_choose_between_copy_and_follow(tiny_capture, truth):
    """A hand lying all around the object moves rigidly: the hold test alone would
    carry the object along. Images of the object left behind keep it copied;
    images of it carried pick the follow pose."""
    from dytact_core.fit.tracking import _image_error, init_object_pose
    from dytact_core.fit.views import render_views

    cfg = preset("tiny", hand_pose_refine=False)  # the hand's vertices are set below
    state = init_state(tiny_capture, cfg)
    model, obj = state.model, state.model.objects[0]
    data = FitData.from_capture(tiny_capture, cfg)
    surfels = obj.world(0)[0].detach()
    V = model.hand_vertices("right", 0).shape[0]
    R, t = _rigid(2)
    carried = np.eye(4)
    carried[:3, :3], carried[:3, 3] = R, t
    with torch.no_grad():
        verts = model.vertices_right
        verts[0] = surfels[torch.arange(V) % surfels.shape[0]]
        verts[1] = verts[0] @ torch.from_numpy(R).float().T + torch.from_numpy(t).float()
        if truth == "carried":
            init_object_pose(model, obj, 1, follow_distance=0.01)  # no images: the hold test follows
        else:
            obj.init_pose_from_previous(1)
        expected = obj.pose_matrix(1).detach().clone()
        data.images[1] = render_views(model, 1, data.viewmats, data.Ks, data.width, data.height)
        obj.pose_trans[1] += 0.05  # whatever frame 1 held before is overwritten
    init_object_pose(model, obj, 1, 0.01, score=_image_error(model, data, 1, cfg))
    torch.testing.assert_close(obj.pose_matrix(1), expected, atol=1e-5, rtol=0)
    if truth == "carried":
        np.testing.assert_allclose(expected.numpy(), carried, atol=1e-5)


def test_object_pose_is_copied_when_the_hand_only_touches_one_side(tiny_capture):
    from dytact_core.fit.tracking import init_object_pose

    state = init_state(tiny_capture, preset("tiny", hand_pose_refine=False))  # vertices set below
    model, obj = state.model, state.model.objects[0]
    surfels = obj.world(0)[0].detach()
    one_side = surfels[surfels[:, 0] > surfels[:, 0].mean() + 1.5 * surfels[:, 0].std()]  # a small cap
    V = model.hand_vertices("right", 0).shape[0]
    R, t = _rigid(1)
    with torch.no_grad():
        verts = model.vertices_right
        verts[0] = one_side[torch.arange(V) % one_side.shape[0]]
        verts[1] = verts[0] @ torch.from_numpy(R).float().T + torch.from_numpy(t).float()
    init_object_pose(model, obj, 1, follow_distance=0.01)
    torch.testing.assert_close(obj.pose_matrix(1), obj.pose_matrix(0))


def test_hand_pose_correction_poses_the_hand_through_lbs(tiny_capture):
    """Zero corrections give exactly the tracked meshes; a correction gives the hand
    model posed at the tracked parameters plus it."""
    from dytact_core.hands import load_hand_model

    state = init_state(tiny_capture, preset("tiny", hand_pose_refine=True))
    model = state.model
    for j in range(tiny_capture.num_frames):
        torch.testing.assert_close(model.hand_vertices("right", j), model.vertices_right[j], atol=0, rtol=0)
    rng = np.random.default_rng(4)
    d_rot, d_t = rng.normal(scale=0.05, size=48), rng.normal(scale=0.003, size=3)
    with torch.no_grad():
        model.pose_delta["right"][2] = torch.from_numpy(d_rot).float()
        model.transl_delta["right"][2] = torch.from_numpy(d_t).float()
    mano = tiny_capture.hands["right"]
    hand = load_hand_model("right")
    ref = hand(torch.tensor(mano.global_orient[2:3] + d_rot[:3]).float(), torch.tensor(mano.hand_pose[2:3] + d_rot[3:]).float(),
               torch.tensor(mano.betas[2:3]).float(), torch.tensor(mano.transl[2:3] + d_t).float()).vertices[0]
    torch.testing.assert_close(model.hand_vertices("right", 2), ref, atol=1e-6, rtol=0)
    assert (model.hand_vertices("right", 2) - model.vertices_right[2]).norm(dim=1).mean() > 1e-3


def test_window_fit_moves_its_hand_corrections_and_freezes_the_rest(tiny_capture):
    cfg = preset("tiny", iterations=12, hand_pose_refine=True)
    state = init_state(tiny_capture, cfg)
    data = FitData.from_capture(tiny_capture, cfg)
    fit_window(tiny_capture, (0, 2), state, data=data, progress=False)
    first = state.model.pose_delta["right"].detach().clone()
    assert first[:2].abs().sum() > 0, "photometric gradients never reached the pose correction"
    assert torch.all(first[2:] == 0)
    fit_window(tiny_capture, (2, 4), state, data=data, progress=False)
    after = state.model.pose_delta["right"].detach()
    torch.testing.assert_close(after[:2], first[:2], atol=0, rtol=0)  # finished frames stay put
    # New frames start from the last finished frame's correction, then move on their own.
    assert not torch.equal(after[2], first[1]) and not torch.equal(after[3], first[1])
    assert torch.all(after[4:] == 0)


def test_shape_correction_and_geometric_priors_take_part_in_the_fit(tiny_capture):
    cfg = preset("tiny", iterations=10, hand_pose_refine=True, hand_shape_refine=True, threads=1,
                 **{"losses.penetration": 1.0, "losses.pose_smooth": 1.0, "losses.root_smooth": 1.0})
    state = init_state(tiny_capture, cfg)
    model = state.model
    hand = model.hand_models["right"]
    mano = tiny_capture.hands["right"]
    # A shape correction poses the hand model at tracked betas + the correction.
    with torch.no_grad():
        model.shape_delta["right"][:] = torch.linspace(-0.5, 0.5, 10)
    ref = hand(*(torch.tensor(getattr(mano, k)[1:2]).float() for k in ("global_orient", "hand_pose")),
               torch.tensor(mano.betas[1:2]).float() + torch.linspace(-0.5, 0.5, 10),
               torch.tensor(mano.transl[1:2]).float()).vertices[0]
    torch.testing.assert_close(model.hand_vertices("right", 1), ref, atol=1e-6, rtol=0)
    before = model.shape_delta["right"].detach().clone()
    fit_window(tiny_capture, (0, 3), state, data=FitData.from_capture(tiny_capture, cfg), progress=False)
    assert not torch.equal(model.shape_delta["right"].detach(), before), "the shape correction never moved"
    logged = state.history[-1]
    assert "penetration" in logged and "pose_smooth" in logged and "root_smooth" in logged
    # Without the pose correction the tracked MANO is used as it is, shape included.
    assert init_state(tiny_capture, preset("tiny", hand_pose_refine=False)).model.shape_delta is None


def test_pose_smoothness_splits_the_joints_from_the_root(tiny_capture):
    model = init_state(tiny_capture, preset("tiny", hand_pose_refine=True)).model
    d, t = model.pose_delta["right"], model.transl_delta["right"]
    with torch.no_grad():
        d[1, 5] = 0.2  # a finger joint of frame 1 only
        joints, root = pose_smoothness(model, 0, 3)
    # Frames 0-1 and 1-2 differ by 0.2 on one joint: mean squared difference 0.04.
    assert float(joints) == pytest.approx(0.04) and float(root) == 0.0
    with torch.no_grad():
        d.zero_()
        d[1, 0] = 0.1  # the wrist's rotation
        t[2, 1] = 0.002  # and 2 mm of translation, counted in centimetres
        joints, root = pose_smoothness(model, 0, 3)
        single = pose_smoothness(model, 0, 1)[1]
    assert float(joints) == 0.0
    assert float(root) == pytest.approx(((0.1 ** 2) + (0.1 ** 2 + 0.2 ** 2)) / 2)
    # A one-frame window has nothing to compare.
    assert float(single) == 0.0
    # The smoothness is differentiable in the corrections, which the fit needs.
    joints, root = pose_smoothness(model, 0, 3)
    root.backward()
    assert t.grad is not None and t.grad[2, 1] > 0


@pytest.mark.parametrize("truth", ["current", "copied"])
def test_retracking_keeps_a_good_pose_and_replaces_a_bad_one(tiny_capture, truth):
    """Images rendered at frame 1's true pose: re-tracking keeps that pose when the
    frame already holds it, and takes the previous frame's pose when that is the
    truth and the frame drifted 3 cm away."""
    from dytact_core.fit.tracking import retrack_objects
    from dytact_core.fit.views import render_views

    cfg = preset("tiny", hand_pose_refine=False)
    state = init_state(tiny_capture, cfg)
    model, obj = state.model, state.model.objects[0]
    data = FitData.from_capture(tiny_capture, cfg)
    with torch.no_grad():
        model.vertices_right[:] += 1.0  # hands a metre away: only copy and current compete
        obj.pose_trans[1] = torch.tensor([0.0, 0.02, 0.0]) if truth == "current" else obj.pose_trans[0]
        expected = obj.pose_matrix(1).detach().clone()
        data.images[1] = render_views(model, 1, data.viewmats, data.Ks, data.width, data.height)
        if truth == "copied":
            obj.pose_trans[1] += torch.tensor([0.03, 0.0, 0.0])
    retrack_objects(state, data, 1, 2)
    torch.testing.assert_close(obj.pose_matrix(1), expected, atol=1e-6, rtol=0)


def test_silhouette_term_needs_masks(tiny_capture):
    """The mask term is part of the loss when the capture has masks, and left out without them."""
    import dataclasses

    cfg = preset("tiny", iterations=2, log_every=1, threads=1, retrack=())
    assert cfg.losses.mask > 0
    with_masks = fit_window(tiny_capture, (0, 2), init_state(tiny_capture, cfg), progress=False)
    assert all(r["mask"] > 0 for r in with_masks.history)
    bare = dataclasses.replace(tiny_capture, frames=[dataclasses.replace(f, masks=None) for f in tiny_capture.frames])
    without = fit_window(bare, (0, 2), init_state(bare, cfg), progress=False)
    assert all("mask" not in r for r in without.history)


def test_paper_preset_runs_a_few_steps(tiny_capture):
    # The GPU preset (8 x 256 refinement MLP, 5 surfels per face) must not rot on CPU-only CI.
    cfg = preset("paper", iterations=3, log_every=1, threads=1)
    state = fit_window(tiny_capture, (0, tiny_capture.num_frames), config=cfg, progress=False)
    assert state.window_step == 3 and len(state.history) == 3
    assert all(np.isfinite(r["loss"]) for r in state.history)
    assert state.model.refine is not None and state.model.num_surfels() >= 5 * state.model.hands["right"].num_faces


@pytest.mark.parametrize("convention", [None, "gsplat"])
def test_fit_renders_with_the_configured_convention(tiny_capture, monkeypatch, convention):
    import dytact_core.fit.views as views
    import dytact_core.fit.window as window
    from dytact_core.render import rasterize

    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs.get("convention"))
        return rasterize(*args, **kwargs)

    for module in (window, views):  # the training step; the pose scores and estimates
        monkeypatch.setattr(module, "rasterize", spy)
    cfg = preset("tiny", iterations=2, threads=1, convention=convention, retrack=())
    fit_window(tiny_capture, (0, 2), init_state(tiny_capture, cfg), progress=False)
    assert seen and set(seen) == {convention}


def test_cycled_frame_order_visits_every_frame_once_per_round():
    from dytact_core.fit.window import _cycled_frame

    rounds = [[_cycled_frame(7, r * 5 + k, 5) for k in range(5)] for r in range(4)]
    assert all(sorted(r) == [0, 1, 2, 3, 4] for r in rounds)
    assert len({tuple(r) for r in rounds}) > 1  # a fresh order each round
    assert [_cycled_frame(7, s, 5) for s in range(20)] == [x for r in rounds for x in r]  # no hidden state


@pytest.mark.parametrize("order", ["cycle", "random"])
def test_fit_samples_frames_by_the_configured_order(tiny_capture, order):
    cfg = preset("tiny", iterations=8, log_every=1, threads=1, frame_order=order, retrack=())
    state = fit_window(tiny_capture, (1, 5), init_state(tiny_capture, cfg), progress=False)
    frames = [r["frame"] for r in state.history]
    assert all(1 <= f < 5 for f in frames)
    if order == "cycle":
        assert sorted(frames[:4]) == sorted(frames[4:]) == [1, 2, 3, 4]


def test_coarse_steps_render_at_the_coarse_scale(tiny_capture, monkeypatch):
    import dytact_core.fit.views as views
    import dytact_core.fit.window as window
    from dytact_core.render import rasterize

    sizes = []

    def spy(*args, **kwargs):
        sizes.append((args[7], args[8]))  # width, height
        return rasterize(*args, **kwargs)

    for module in (window, views):  # the training step; the pose scores and estimates
        monkeypatch.setattr(module, "rasterize", spy)
    cfg = preset("tiny", iterations=5, threads=1, coarse_steps=2, coarse_scale=0.5, retrack=())
    data = FitData.from_capture(tiny_capture, cfg)
    assert (data.coarse.width, data.coarse.height) == (32, 32) and data.coarse.coarse is None
    # The coarse images are the capture resized to the coarse size, like any image_scale.
    plain = FitData.from_capture(tiny_capture, preset("tiny", image_scale=0.5))
    torch.testing.assert_close(data.coarse.images, plain.images, rtol=0, atol=0)
    torch.testing.assert_close(data.coarse.Ks, plain.Ks, rtol=0, atol=0)
    fit_window(tiny_capture, (0, 2), init_state(tiny_capture, cfg), data=data, progress=False)
    assert sizes == [(32, 32)] * 2 + [(64, 64)] * 3
    with pytest.raises(ConfigError, match=r"field 'coarse_scale' must be in \(0, 1\], got 1.5"):
        preset("tiny", coarse_scale=1.5)


def _with_true_track(capture, valid):
    """`capture` carrying its ground-truth object poses as a dataset's track (valid where `valid`)."""
    import dataclasses

    poses = np.array(capture.gt.object_poses, dtype=np.float64)
    poses[~valid] = np.eye(4)
    return dataclasses.replace(capture, object_poses=poses, object_pose_valid=valid)


def _pose_error_mm(model, capture, frame):
    """Distance between where the fitted pose and the true pose move the object's frame-0 centroid."""
    gt = capture.gt
    c = gt.object_vertices.mean(0)
    at0 = gt.object_poses[0][:3, :3] @ c + gt.object_poses[0][:3, 3]
    fitted = model.objects[0].pose_matrix(frame).detach().double().numpy()
    true = gt.object_poses[frame][:3, :3] @ c + gt.object_poses[frame][:3, 3]
    return float(np.linalg.norm(fitted[:3, :3] @ at0 + fitted[:3, 3] - true)) * 1e3


@pytest.fixture(scope="module")
def moving_capture():
    """A handover: the box moves by 110 mm at frame 3."""
    return generate_capture(SynthConfig(object="box", scenario="handover", views=3, heldout_views=1, frames=8,
                                        width=64, height=64, seed=2))


def test_object_track_starts_the_object_poses(moving_capture, monkeypatch):
    from dytact_core.fit import tracking, window
    from dytact_core.fit.window import _begin_window

    T = moving_capture.num_frames
    valid = np.ones(T, bool)
    valid[5] = False  # a frame the dataset did not annotate: the usual candidates decide
    cap = _with_true_track(moving_capture, valid)
    cfg = preset("tiny", threads=1)
    # The track comes with the prepared data; an untrained model's renders cannot judge the
    # annotation, so a window's first choice takes it as it is.
    state = init_state(cap, cfg)
    data = FitData.from_capture(cap, cfg)
    _begin_window(state, 0, T, data)
    assert max(_pose_error_mm(state.model, cap, j) for j in range(T) if valid[j]) < 1e-3  # float32 poses
    # Re-tracking weighs it against the fitted pose: a pose moved off the track is put back.
    # The candidates are judged by a perfect judge (the true pose error) here: this tiny
    # model's renders at 32 x 32 cannot tell a pose 20 mm off (2 pixels) from the true one.
    from dytact_core.fit.tracking import retrack_objects

    for module in (tracking, window):  # re-tracking's scores; a window's first choice below
        monkeypatch.setattr(module, "_image_error", lambda model, data, frame, config: (
            lambda: _pose_error_mm(model, cap, frame)))
    with torch.no_grad():
        state.model.objects[0].pose_trans[3] += torch.tensor([0.02, 0.0, 0.0]).to(state.model.objects[0].pose_trans)
    retrack_objects(state, data, 0, T)
    assert _pose_error_mm(state.model, cap, 3) < 1e-3
    # Without the track, the same start is millimetres off where the box moves.
    off = cfg.override(use_object_track=False)
    state = init_state(cap, off)
    _begin_window(state, 0, T, FitData.from_capture(cap, off))
    assert max(_pose_error_mm(state.model, cap, j) for j in range(T)) > 1.0


def test_object_track_round_trips_and_is_checked(tiny_capture, tmp_path):
    from dytact_core.capture import load_capture, save_capture
    from dytact_core.errors import CaptureError

    valid = np.ones(tiny_capture.num_frames, bool)
    valid[1] = False
    cap = _with_true_track(tiny_capture, valid)
    back = load_capture(save_capture(cap, tmp_path / "c"))
    np.testing.assert_array_equal(back.object_poses, cap.object_poses)
    np.testing.assert_array_equal(back.object_pose_valid, valid)
    assert back.subset(frames=[0, 2]).object_poses.shape == (2, 4, 4)
    bad = cap.object_poses.copy()
    bad[3, :3, :3] *= 2.0
    import dataclasses

    with pytest.raises(CaptureError, match=r"object_track.npz: field 'poses' at frame 3 is not a rigid transform"):
        dataclasses.replace(cap, object_poses=bad).validate()
