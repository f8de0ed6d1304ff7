"""Window fitter: optimise the DyTact model on a window of frames.

A long sequence is fitted window by window, each warm-started from the
state the previous window left (`FitState`): parameters, Adam moments,
density-control state, the step counter and the sampling RNG. A state can
be checkpointed at any step and resumed to continue exactly where it stopped.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from torch import Tensor

from dytact_core.capture import Capture
from dytact_core.errors import ConfigError, FitError
from dytact_core.fit.appearance import estimate_camera_gains, refresh_backgrounds
from dytact_core.fit.checkpoint import save_checkpoint
from dytact_core.fit.config import FitConfig
from dytact_core.fit.data import FitData
from dytact_core.fit.model import DyTactModel, Scene
from dytact_core.fit.progress import _Progress
from dytact_core.fit.state import FitState, _clear_pose_moments, _rebuild_pose_optimizers, _set_threads, init_state
from dytact_core.fit.tracking import _image_error, init_object_pose, retrack_objects
from dytact_core.fit.views import _apply_gains
from dytact_core.losses import (
    combine_losses,
    distortion_loss,
    isotropy_loss,
    mask_loss,
    mesh_vertex_normals,
    normal_consistency_loss,
    penetration_loss,
    photometric_loss,
    position_regularizer,
    scale_regularizer,
    temporal_smoothness,
    visible_from_radii,
)
from dytact_core.render import rasterize
from dytact_core.surfels import slice_info


# -- one window ------------------------------------------------------------------------
def fit_window(
    capture: Capture,
    frame_range: tuple[int, int],
    state: FitState | None = None,
    config: FitConfig | None = None,
    data: FitData | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    checkpoint_path: str | Path | None = None,
    checkpoint_every: int = 0,
) -> FitState:
    """Optimise frames [start, stop) of `capture`, warm-started from `state`.

    Parameters
    ----------
    capture : the capture (training views)
    frame_range : (start, stop) frame indices, 0 <= start < stop <= T
    state : the previous window's state, a resumed checkpoint, or None to start fresh
    config : used when `state` is None (default: the "cpu" preset)
    data : prepared images (:class:`FitData`), to share between windows
    progress : print a progress bar with loss and PSNR to stderr
    stop_after : stop after this many steps of the window (for tests and
        interruption); the returned state resumes where it stopped
    checkpoint_path, checkpoint_every : save the state there every that many
        steps and at the end of the window

    Returns
    -------
    FitState, with `history` extended by one record per logged step.
    """
    if state is None:
        from dytact_core.fit.config import preset

        state = init_state(capture, config or preset("cpu"))
    cfg = state.config
    start, stop = (int(x) for x in frame_range)
    if not 0 <= start < stop <= capture.num_frames:
        raise ConfigError(f"fit_window: frame range [{start}, {stop}) outside the capture's {capture.num_frames} frames")
    if state.model.num_frames > capture.num_frames:
        raise FitError(f"fit_window: state has {state.model.num_frames} frames, the capture only {capture.num_frames}")
    if state.model.extend_frames(capture):
        _rebuild_pose_optimizers(state)
    data = data or FitData.from_capture(capture, cfg)
    if data.images.shape[0] != capture.num_frames:
        raise FitError(f"fit_window: data holds {data.images.shape[0]} frames, the capture {capture.num_frames}")
    if state.window != (start, stop) or state.window_step >= cfg.iterations:
        _begin_window(state, start, stop, data)
        refresh_backgrounds(state, data, stop)
    _set_threads(cfg)
    model = state.model
    frozen = _frozen_poses(model, start, stop)
    total = cfg.iterations
    bar = _Progress(total, f"frames {start}-{stop - 1}", enabled=progress, every=cfg.log_every)
    bar.update(state.window_step, None)
    t0 = time.perf_counter()
    steps_run = 0
    while state.window_step < total:
        if stop_after is not None and steps_run >= stop_after:
            break
        if state.window_step in _retrack_steps(cfg):
            refresh_backgrounds(state, data, stop)
            estimate_camera_gains(state, data, stop)
            retrack_objects(state, data, start, stop)
        record = _train_step(state, data, start, stop)
        state.window_step += 1
        state.step += 1
        steps_run += 1
        _restore_poses(model, frozen)
        if state.window_step % cfg.log_every == 0 or state.window_step == total:
            record.update(step=state.step, window_step=state.window_step, surfels=model.num_surfels())
            state.history.append(record)
            bar.update(state.window_step, record)
        if checkpoint_path and checkpoint_every and state.window_step % checkpoint_every == 0:
            save_checkpoint(state, checkpoint_path)
    state.fit_seconds += time.perf_counter() - t0
    bar.close()
    if checkpoint_path:
        save_checkpoint(state, checkpoint_path)
    return state


def _retrack_steps(cfg: FitConfig) -> set[int]:
    """Window steps before which the object poses are re-tracked (`FitConfig.retrack`)."""
    return {int(round(f * cfg.iterations)) for f in cfg.retrack if 0 < f < 1}


def _begin_window(state: FitState, start: int, stop: int, data: FitData | None = None) -> None:
    """Start a new window: frames never fitted take the previous frame's object pose,
    moved with the hand that holds the object (see `init_object_pose`); with `data`,
    the training images pick between those candidates."""
    refine = state.model.refine
    if refine is not None and stop - start > refine.num_frames:
        raise ConfigError(f"fit_window: window [{start}, {stop}) is longer than the {refine.num_frames} frames "
                          "the model was built for (FitConfig.window)")
    state.model.window_start = start
    cfg = state.config
    for j in range(max(start, state.fitted_until, 1), stop):
        state.model.init_hand_pose_from_previous(j)
        score = None if data is None else _image_error(state.model, data, j, cfg)
        for k, obj in enumerate(state.model.objects):
            init_object_pose(state.model, obj, j, cfg.object_follow_distance, score,
                             track=data.track_pose(j) if data is not None and k == 0 else None)
    state.fitted_until = max(state.fitted_until, stop)
    state.window = (start, stop)
    state.window_step = 0
    # Pose moments from the last window would keep moving its frames' poses.
    _clear_pose_moments(state)



def _frozen_poses(model: DyTactModel, start: int, stop: int) -> list[tuple[Tensor, Tensor, Tensor]]:
    """Copies of the per-frame parameters outside the window, which Adam's momentum must not move."""
    outside = torch.ones(model.num_frames, dtype=torch.bool)
    outside[start:stop] = False
    return [(p, outside, p.detach()[outside].clone()) for p in model.frame_parameters()]


@torch.no_grad()
def _restore_poses(model: DyTactModel, frozen) -> None:
    for p, outside, saved in frozen:
        p[outside] = saved


def _train_step(state: FitState, data: FitData, start: int, stop: int) -> dict:
    cfg, model = state.config, state.model
    gen = state.generator
    # -- schedule: one frame of the window and a subset of its cameras ----------------
    if cfg.frame_order == "cycle":
        frame = start + _cycled_frame(cfg.seed, state.window_step, stop - start)
    else:
        frame = start + int(torch.randint(stop - start, (1,), generator=gen))
    if data.coarse is not None and state.window_step < cfg.coarse_steps:
        data = data.coarse
    C = data.viewmats.shape[0]
    k = cfg.cameras_per_step or C
    cams = torch.randperm(C, generator=gen)[: min(k, C)].sort().values

    # -- forward ----------------------------------------------------------------------
    scene = model.scene(frame)
    viewmats, Ks = data.viewmats[cams].to(cfg.device), data.Ks[cams].to(cfg.device)
    gains = model.camera_gains(cams)
    solid = cfg.background if data.backgrounds is None and gains is None else (0.0, 0.0, 0.0)
    out = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                    viewmats, Ks, data.width, data.height,
                    background=torch.tensor(solid, dtype=torch.float32, device=cfg.device), backend=cfg.backend,
                    convention=cfg.convention)
    colors = data.composite(_apply_gains(out, gains, cfg.background, data.backgrounds is not None), out.alphas, cams)
    target = data.images[frame, cams].to(cfg.device)

    # -- losses -----------------------------------------------------------------------
    hand_masks, object_masks = _contact_masks(state, scene)
    terms = {
        "rgb": photometric_loss(colors, target, lambda_dssim=cfg.losses.lambda_dssim),
        "distortion": distortion_loss(out.distortion),
        "normal": normal_consistency_loss(out.normals, out.depth_expected, out.alphas, Ks),
    }
    if cfg.losses.mask > 0 and data.masks is not None:
        weights = None if data.mask_weights is None else data.mask_weights[frame, cams].to(cfg.device)
        terms["mask"] = mask_loss(out.alphas, data.masks[frame, cams].to(cfg.device), weights)
    visible = visible_from_radii(out.radii)
    pos, scl = [], []
    for g in scene.groups:
        if g.kind == "hand":
            p = model.hands[g.name.removeprefix("hand_")].params
            vis = visible[g.start:g.stop]
            pos.append(position_regularizer(p["means"], vis, cfg.losses.position_threshold))
            scl.append(scale_regularizer(p["scales"], vis, cfg.losses.scale_threshold))
    iso_mask = torch.cat([hand_masks.get(g.name, object_masks.get(g.name)) for g in scene.groups])
    if pos:
        terms["position"] = torch.stack(pos).mean()
        terms["scale"] = torch.stack(scl).mean()
    terms["isotropy"] = isotropy_loss(scene.scales, iso_mask, cfg.losses.isotropy_ratio)
    if cfg.losses.penetration > 0:
        terms["penetration"] = _penetration(model, scene, cfg)
    if model.pose_delta is not None and (cfg.losses.pose_smooth > 0 or cfg.losses.root_smooth > 0):
        joints, root = pose_smoothness(model, start, stop)
        if cfg.losses.pose_smooth > 0:
            terms["pose_smooth"] = joints
        if cfg.losses.root_smooth > 0:
            terms["root_smooth"] = root
    # Warm-up runs on the global step: geometry terms stay on after the first window.
    loss, logged = combine_losses(terms, cfg.losses, state.step + 1, cfg.iterations)
    if not torch.isfinite(loss):
        raise FitError(f"fit_window: loss is {float(loss)} at step {state.step} (frame {frame}); terms {logged}")

    # -- backward ---------------------------------------------------------------------
    info = {"means2d": out.means2d, "radii": out.radii, "width": data.width, "height": data.height,
            "n_cameras": int(cams.numel())}
    for name, strat in state.strategies.items():
        strat.step_pre_backward(model.group_params()[name], state.optimizers[name],
                                state.strategy_states[name], state.step, info)
    loss.backward()

    # -- densify ----------------------------------------------------------------------
    counts = {"cloned": 0, "split": 0, "pruned": 0}
    group_info = {g.name: slice_info(info, g.start, g.stop) for g in scene.groups}
    # Each group's gradient slice was taken above, so resizing one group does not
    # disturb another's. Optimiser steps come after, on the resized tensors.
    params_by_group = model.group_params()
    for g in scene.groups:
        gi = group_info[g.name]
        if g.kind == "hand":
            gi["face_scales"] = scene.face_scales[g.name]
        mask = hand_masks.get(g.name, object_masks.get(g.name))
        c = state.strategies[g.name].step_post_backward(
            params_by_group[g.name], state.optimizers[g.name], state.strategy_states[g.name],
            state.step + 1, gi, contact_mask=mask,
        )
        for key in counts:
            counts[key] += c[key]

    # -- optimizer step, zero grads ---------------------------------------------------
    for opts in state.optimizers.values():
        for opt in opts.values():
            opt.step()
            opt.zero_grad(set_to_none=True)

    # -- log --------------------------------------------------------------------------
    with torch.no_grad():
        mse = float(((colors.detach().clamp(0, 1) - target) ** 2).mean())
    record = {"frame": frame, "loss": float(loss.detach()), "psnr": _psnr(mse), **logged, **counts,
              "contact_surfels": int(iso_mask.sum())}
    return record


def _cycled_frame(seed: int, step: int, frames: int) -> int:
    """The frame of window step `step` when every frame is visited once per cycle of
    `frames` steps, in an order drawn afresh for each cycle (from the seed and the cycle)."""
    cycle, k = divmod(step, frames)
    order = torch.randperm(frames, generator=torch.Generator().manual_seed(seed * 1_000_003 + cycle))
    return int(order[k])


# Translation corrections are compared with rotation corrections (radians) in
# centimetres: 1 cm of drift weighs like 1 rad of joint rotation.
_TRANSL_UNIT = 0.01


def pose_smoothness(model: DyTactModel, start: int, stop: int) -> tuple[Tensor, Tensor]:
    """Temporal smoothness of the hand pose corrections over frames [start, stop), averaged
    over the hands: of the finger joints' rotations, and of the root (wrist rotation and
    translation, the translation in _TRANSL_UNIT). The losses weigh them apart
    (LossWeights.pose_smooth, root_smooth)."""
    joints, root = [], []
    for s in model.sides:
        d = model.pose_delta[s][start:stop]
        joints.append(temporal_smoothness(d[:, 3:]))
        root.append(temporal_smoothness(torch.cat([d[:, :3], model.transl_delta[s][start:stop] / _TRANSL_UNIT], 1)))
    return torch.stack(joints).mean(), torch.stack(root).mean()


def _penetration(model: DyTactModel, scene: Scene, cfg: FitConfig) -> Tensor:
    """Depth of the object surfels inside each hand's posed mesh, in units of tau
    (each surfel's depth times its opacity with `LossWeights.penetration_opacity`)."""
    groups = [slice(g.start, g.stop) for g in scene.groups if g.kind == "object"]
    objects = torch.cat([scene.means[sl] for sl in groups])
    weights = torch.cat([scene.opacities[sl] for sl in groups]) if cfg.losses.penetration_opacity else None
    parts = []
    for side in model.sides:
        verts = scene.hand_vertices[f"hand_{side}"]
        normals = mesh_vertex_normals(verts, model.hands[side].faces)
        parts.append(penetration_loss(objects, verts, normals, cfg.losses.penetration_radius, cfg.tau,
                                      cfg.losses.penetration_margin, weights))
    return torch.stack(parts).mean()


def _contact_masks(state: FitState, scene: Scene) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Surfels inside contact voxels, per group (empty masks when contact guidance is off)."""
    hands = [g for g in scene.groups if g.kind == "hand"]
    objects = [g for g in scene.groups if g.kind == "object"]
    strat = next(iter(state.strategies.values()))
    m = scene.means.detach()
    hm, om = strat.contact_masks([m[g.start:g.stop] for g in hands], [m[g.start:g.stop] for g in objects])
    return {g.name: x for g, x in zip(hands, hm)}, {g.name: x for g, x in zip(objects, om)}


def _psnr(mse: float) -> float:
    return float("inf") if mse <= 0 else -10.0 * math.log10(mse)
