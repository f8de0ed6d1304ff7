"""Window fitter: optimise the DyTact model on a window of frames.

A long sequence is fitted window by window, each warm-started from the
state the previous window left (`FitState`): parameters, Adam moments,
density-control state, the step counter and the sampling RNG. A state can
be checkpointed at any step and resumed to continue exactly where it stopped.
"""
from __future__ import annotations

import io
import math
import pickle
import random
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from dytact_core.capture import Capture
from dytact_core.errors import ConfigError, FitError
from dytact_core.fit.background import (boundary_weights, estimate_backgrounds, footprint_backgrounds,
                                        plate_backgrounds)
from dytact_core.fit.config import FitConfig
from dytact_core.fit.model import DyTactModel, Scene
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
from dytact_core.surfels import BindingStrategy, ContactGuidedStrategy, DefaultStrategy, matrix_to_quat, slice_info
from dytact_core.surfels.rotations import normalize_quat, quat_to_matrix

# 2: numpy's RNG state is stored as a tensor, so checkpoints load with weights_only.
# 3: the per-camera colour gains (FitConfig.camera_gains).
CHECKPOINT_VERSION = 3


# -- the fitting data: images as tensors, cameras as matrices -------------------------
@dataclass
class FitData:
    """A capture's training views prepared for fitting (resized, float, masked).

    images : [T, C, H, W, 3] float32 in [0, 1], the targets. With
        `backgrounds`, the captured images (masked only where the background
        is unknown); without, the background set to the config's colour where
        a mask says background; masks : [T, C, H, W, 1] or None;
    mask_weights : [T, C, H, W, 1] the silhouette term's per-pixel weights
        (0 within FitConfig.mask_tolerance of a mask's boundary), or None: all 1
    backgrounds : [C, H, W, 3] what each camera sees behind the scene (a
        render is composited over it), or None: the config's solid colour
    background_source : "plate", "frames" or "solid"
    viewmats : [C, 4, 4]; Ks : [C, 3, 3] (scaled with the images).
    object_track : [T, 4, 4] float64 motion of the first object from frame 0
        to each frame, from the capture's ``object_poses``, NaN where the
        capture has none (None: no track, or ``use_object_track`` off)
    """

    images: Tensor
    masks: Tensor | None
    viewmats: Tensor
    Ks: Tensor
    width: int
    height: int
    stamps_ns: np.ndarray
    object_track: np.ndarray | None = None
    coarse: "FitData | None" = None
    mask_weights: Tensor | None = None
    backgrounds: Tensor | None = None
    background_source: str = "solid"

    @property
    def foreground(self) -> str:
        """What told the fit the foreground from the background: "masks", "plate",
        "masks and plate", "frames" (a background estimated from the frames alone) or "none"."""
        masks = self.masks is not None
        if self.background_source == "plate":
            return "masks and plate" if masks else "plate"
        if masks:
            return "masks"
        return "frames" if self.background_source == "frames" else "none"

    def composite(self, colors: Tensor, alphas: Tensor, cams: Tensor) -> Tensor:
        """Renders made over black ([K, H, W, 3], alphas [K, H, W, 1]) put in front of
        cameras `cams`' backgrounds (unchanged without backgrounds)."""
        if self.backgrounds is None:
            return colors
        return colors + (1.0 - alphas) * self.backgrounds[cams].to(colors)

    def track_pose(self, frame: int) -> np.ndarray | None:
        """The first object's pose at `frame` relative to frame 0 from the capture's track, or None."""
        if self.object_track is None or frame >= len(self.object_track) or np.isnan(self.object_track[frame, 0, 0]):
            return None
        return self.object_track[frame]

    @classmethod
    def from_capture(cls, capture: Capture, config: FitConfig) -> "FitData":
        cams = capture.cameras
        w0, h0 = cams[0].width, cams[0].height
        if any((c.width, c.height) != (w0, h0) for c in cams):
            raise ConfigError(f"{capture.source}: fitting needs every camera at one image size, got "
                              f"{sorted({(c.width, c.height) for c in cams})}")
        width, height = max(1, round(w0 * config.image_scale)), max(1, round(h0 * config.image_scale))
        sx, sy = width / w0, height / h0
        Ks = np.stack([c.K for c in cams]).copy()
        Ks[:, 0] *= sx
        Ks[:, 1] *= sy
        bg = np.asarray(config.background, dtype=np.float32)
        images = np.stack([[_resize(img, width, height).astype(np.float32) / 255.0 for img in frame.images]
                           for frame in capture.frames])  # [T, C, H, W, 3]
        has_masks = all(frame.masks is not None for frame in capture.frames)
        masks = np.stack([[_resize(m, width, height).astype(np.float32)[..., None] / 255.0 for m in frame.masks]
                          for frame in capture.frames]) if has_masks else None  # [T, C, H, W, 1]
        masked = images * masks + bg * (1.0 - masks) if has_masks else images
        backgrounds, source = None, "solid"
        if config.background_model == "images":
            plates = capture.backgrounds
            est = (plate_backgrounds(plates, width, height) if plates is not None else
                   estimate_backgrounds(images, masks[..., 0] if has_masks else None, config.mask_tolerance + 1))
            known = est.known[..., None]  # [C, H, W, 1]
            backgrounds = torch.from_numpy(np.where(known, est.images, bg).astype(np.float32))
            masked = np.where(known[None], images, masked)
            source = est.source
        weights = (boundary_weights(masks[..., 0], config.mask_tolerance)[..., None]
                   if has_masks and config.mask_tolerance > 0 else None)
        return cls(
            images=torch.from_numpy(np.ascontiguousarray(masked, dtype=np.float32)),
            masks=torch.from_numpy(masks) if has_masks else None,
            mask_weights=torch.from_numpy(weights) if weights is not None else None,
            backgrounds=backgrounds,
            background_source=source,
            viewmats=torch.from_numpy(np.stack([c.viewmat for c in cams])).float(),
            Ks=torch.from_numpy(Ks).float(),
            width=width,
            height=height,
            stamps_ns=capture.stamps_ns,
            object_track=_relative_track(capture) if config.use_object_track else None,
            coarse=(cls.from_capture(capture, replace(config, image_scale=config.image_scale * config.coarse_scale,
                                                      coarse_steps=0))
                    if config.coarse_steps else None),
        )


def _relative_track(capture: Capture) -> np.ndarray | None:
    """The capture's object poses as motions from frame 0 (the object points' frame), NaN where unknown."""
    if capture.object_poses is None or not capture.object_pose_valid[0]:
        return None  # without frame 0's pose the motions cannot be anchored to the object points
    inv0 = np.linalg.inv(capture.object_poses[0])
    out = np.full((capture.num_frames, 4, 4), np.nan)
    for t in np.flatnonzero(capture.object_pose_valid):
        out[t] = capture.object_poses[t] @ inv0
    return out


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    if img.shape[1] == width and img.shape[0] == height:
        return img
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)


# -- state -----------------------------------------------------------------------------
@dataclass
class FitState:
    """Everything needed to continue a fit: model, optimisers, strategies, counters.

    `step` counts every optimisation step since the start; `window` is the
    frame range being fitted and `window_step` the steps done in it;
    `fitted_until` is one past the last frame whose window has started
    (frames after it get their object pose from the previous frame).
    """

    config: FitConfig
    model: DyTactModel
    optimizers: dict[str, dict[str, torch.optim.Optimizer]]
    strategies: dict[str, Any]
    strategy_states: dict[str, dict]
    generator: torch.Generator
    step: int = 0
    window: tuple[int, int] | None = None
    window_step: int = 0
    fitted_until: int = 0
    history: list[dict] = field(default_factory=list)
    fit_seconds: float = 0.0


def _adam(params: Sequence[Tensor], lr: float) -> torch.optim.Adam:
    return torch.optim.Adam([{"params": list(params), "lr": lr}], eps=1e-15)


def build_optimizers(model: DyTactModel, config: FitConfig) -> dict[str, dict[str, torch.optim.Optimizer]]:
    """One Adam per resizable tensor (what the strategies need), plus poses and the MLP."""
    lr = config.lr
    opts: dict[str, dict[str, torch.optim.Optimizer]] = {}
    for name, params in model.group_params().items():
        kind = "hand" if name.startswith("hand") else "object"
        rates = {
            "means": getattr(lr, f"{kind}_means"), "quats": getattr(lr, f"{kind}_quats"),
            "scales": getattr(lr, f"{kind}_scales"), "opacities": lr.opacities, "colors": lr.colors,
        }
        opts[name] = {k: _adam([p], rates[k]) for k, p in params.items() if p.requires_grad}
    opts.update(_pose_optimizers(model, config))
    if model.refine is not None:
        opts["refine"] = {"mlp": _adam(model.refine.parameters(), lr.refine)}
    if model.lighting is not None:
        opts["lighting"] = {"coeffs": _adam([model.lighting.coeffs], lr.shading)}
    if model.shape_delta is not None:
        opts["hand_shape"] = {s: _adam([model.shape_delta[s]], lr.hand_shape) for s in model.sides}
    return opts


def _pose_optimizers(model: DyTactModel, config: FitConfig) -> dict[str, dict[str, torch.optim.Optimizer]]:
    """Adams for the per-frame tensors (object poses, hand pose corrections); names end in "_pose"."""
    lr = config.lr
    opts = {f"object{i}_pose": {"pose_quats": _adam([o.pose_quats], lr.pose_quats),
                                "pose_trans": _adam([o.pose_trans], lr.pose_trans)}
            for i, o in enumerate(model.objects)}
    if model.pose_delta is not None:
        opts.update({f"hand_{s}_pose": {"pose_delta": _adam([model.pose_delta[s]], lr.hand_pose),
                                        "transl_delta": _adam([model.transl_delta[s]], lr.hand_transl)}
                     for s in model.sides})
    return opts


def build_strategies(model: DyTactModel, config: FitConfig) -> dict[str, Any]:
    """Binding-inheritance control for hands, regular control for objects, each
    wrapped in the contact-guided strategy (inactive when the ablation turns it off)."""
    d = config.density
    # Every DensityConfig field but the contact-guided ones is a strategy field of the same name.
    common = {k: v for k, v in asdict(d).items() if not k.startswith("contact_")}
    out = {}
    for name in model.group_params():
        base = BindingStrategy(**common) if name.startswith("hand") else DefaultStrategy(**common)
        out[name] = ContactGuidedStrategy(
            base=base, tau=config.tau, grad_factor=d.contact_grad_factor, enabled=d.contact_guided,
        )
    return out


def scene_extent(model: DyTactModel, frames: int) -> float:
    """Radius of the hands' bounding sphere over the first `frames` frames: the 3DGS 'scene scale'."""
    pts = torch.cat([getattr(model, f"vertices_{s}")[:frames].reshape(-1, 3) for s in model.sides])
    center = pts.mean(0)
    return float((pts - center).norm(dim=-1).max())


def init_state(capture: Capture, config: FitConfig) -> FitState:
    """A fresh state: the model initialised from the capture and new optimisers."""
    _set_threads(config)
    torch.manual_seed(config.seed)
    model = DyTactModel.from_capture(capture, config).to(config.device)
    strategies = build_strategies(model, config)
    extent = scene_extent(model, config.window or capture.num_frames)
    return FitState(
        config=config,
        model=model,
        optimizers=build_optimizers(model, config),
        strategies=strategies,
        strategy_states={k: s.initialize_state(scene_scale=extent) for k, s in strategies.items()},
        generator=torch.Generator().manual_seed(config.seed),
    )


def _set_threads(config: FitConfig) -> None:
    # Results are reproducible bit for bit only at a fixed thread count.
    if config.threads:
        torch.set_num_threads(config.threads)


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


def _render_training_views(state: FitState, data: FitData, frame: int):
    """The model at `frame` from every training camera, over black (colours before any gain)."""
    cfg = state.config
    scene = state.model.scene(frame)
    return rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                     data.viewmats.to(scene.means), data.Ks.to(scene.means), data.width, data.height,
                     background=torch.zeros(3, dtype=scene.means.dtype), backend=cfg.backend,
                     convention=cfg.convention)


@torch.no_grad()
def refresh_backgrounds(state: FitState, data: FitData, stop: int) -> None:
    """Estimate the backgrounds again outside the model's footprint in frames [0, stop)
    (:func:`~dytact_core.fit.background.footprint_backgrounds`), in place in `data`
    and its coarse level. Only a fit with neither masks nor plates does this
    (FitConfig.background_margin > 0): with them, the background is known."""
    cfg = state.config
    if data.masks is not None or data.background_source != "frames" or cfg.background_margin <= 0:
        return
    feet = [_render_training_views(state, data, j).alphas[..., 0].cpu().numpy() > 0.5 for j in range(stop)]
    est = footprint_backgrounds(data.images[:stop].numpy(), np.stack(feet), cfg.background_margin,
                                data.backgrounds.numpy())
    data.backgrounds = torch.from_numpy(est.images)
    if data.coarse is not None and data.coarse.backgrounds is not None:
        c = data.coarse
        data.coarse.backgrounds = torch.from_numpy(np.stack([_resize(b, c.width, c.height) for b in est.images]))


# Pixels a render covers at least this solidly (alpha) measure a camera's gain.
GAIN_MIN_ALPHA = 0.9


@torch.no_grad()
def estimate_camera_gains(state: FitState, data: FitData, stop: int) -> None:
    """Set each training camera's colour gain (FitConfig.camera_gains) to the least-squares
    ratio of its images to the model's renders, per channel, over the pixels of frames
    [0, stop) that the render covers solidly (alpha >= GAIN_MIN_ALPHA); the gains'
    geometric mean is then 1 (:meth:`DyTactModel.camera_gains`).

    A gain learnt by gradient steps, one camera per step, wandered: on cameras
    that agree it cost the benchmark mug 0.84 dB of held-out PSNR. Estimated in
    closed form from every frame, it does not wander.
    """
    model = state.model
    if model.log_gains is None:
        return
    C = data.viewmats.shape[0]
    num = torch.zeros(C, 3, dtype=torch.float64)
    den = torch.zeros(C, 3, dtype=torch.float64)
    for j in range(stop):
        out = _render_training_views(state, data, j)
        solid = (out.alphas >= GAIN_MIN_ALPHA).double()  # [C, H, W, 1]
        render = out.colors.double() * solid
        num += (render * data.images[j].double()).sum(dim=(1, 2))
        den += (render * render).sum(dim=(1, 2))
    ok = den > 0
    gains = torch.where(ok, num / den.clamp_min(1e-12), torch.ones_like(num)).clamp(0.25, 4.0)
    model.log_gains.copy_(gains.log().to(model.log_gains))


def _retrack_steps(cfg: FitConfig) -> set[int]:
    """Window steps before which the object poses are re-tracked (`FitConfig.retrack`)."""
    return {int(round(f * cfg.iterations)) for f in cfg.retrack if 0 < f < 1}


def _rebuild_pose_optimizers(state: FitState) -> None:
    state.optimizers.update(_pose_optimizers(state.model, state.config))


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


def _clear_pose_moments(state: FitState) -> None:
    for name, opts in state.optimizers.items():
        if name.endswith("_pose"):
            for opt in opts.values():
                opt.state.clear()


@torch.no_grad()
def retrack_objects(state: FitState, data: FitData, start: int, stop: int) -> None:
    """Pick every window frame's object pose again, in frame order, with the model
    as fitted so far: its current pose, or one carried from the previous frame
    (copied, or moved with a hand that holds the object).

    A window's poses are first chosen before any step, from an untrained
    model and the tracked hands; an error there grows frame after frame and
    is too large for the photometric gradients to undo (they move a pose by
    a few millimetres in a fit). With opaque, aligned hands the images tell
    the candidates apart much better.

    With FitConfig.retrack_search > 0, a frame whose image error, after the
    choice, is over SUSPECT_ERROR_RATIO times the median of the window's
    frames before it (a jump: its pose went astray) has its pose refined by
    :func:`search_object_pose` before the next frame carries it on. Frames
    that render as well as their predecessors are left alone: a search on
    them only chases noise (on a sphere, whose turns barely change its
    images, it spun the object's texture out of line: held-out PSNR 29.2 ->
    26.7 dB).
    """
    cfg = state.config
    errors: list[float] = []
    for j in range(max(start, 1), stop):
        score = _image_error(state.model, data, j, cfg)
        for k, obj in enumerate(state.model.objects):
            init_object_pose(state.model, obj, j, cfg.object_follow_distance, score, keep_current=True,
                             track=data.track_pose(j) if k == 0 else None)
        err = score()
        if cfg.retrack_search > 0 and len(errors) >= 2 and err > SUSPECT_ERROR_RATIO * float(np.median(errors)):
            for obj in state.model.objects:
                search_object_pose(obj, j, score, cfg.retrack_search)
            err = score()
        errors.append(err)
    _clear_pose_moments(state)


# A frame whose image error jumps past this multiple of the earlier frames' median is
# suspected of a lost pose and searched (FitConfig.retrack_search).
SUSPECT_ERROR_RATIO = 1.25


@torch.no_grad()
def search_object_pose(obj, frame: int, score: Callable[[], float], step: float, levels: int = 2,
                       passes: int = 4) -> int:
    """Refine `frame`'s object pose by a greedy local search; returns the moves kept.

    At each level (step, step / 2, ...), the pose is shifted by +-step along
    the world axes and turned about them through the object's centre by the
    angle that moves its surfels by about `step` (metres); every move that
    lowers `score` (the image error at `frame`) is kept, and the level is
    tried again, up to `passes` times, while a pass keeps a move (so a pose
    can travel about passes x 1.5 x step). Gradients move a pose by a few
    millimetres over a whole fit, so a pose that went astray by more is only
    found again by trying.
    """
    means = obj.params["means"]
    radius = float((means - means.mean(0)).norm(dim=1).pow(2).mean().sqrt().clamp_min(1e-3))
    best = score()
    kept = 0
    for level in range(levels * passes):
        if level % passes and not moved:
            continue  # this level's last pass kept nothing: on to the next level
        moved = False
        s = step / 2 ** (level // passes)
        for axis in range(3):
            for sign in (1.0, -1.0):
                for turn in (False, True):
                    q0, t0 = obj.pose_quats[frame].clone(), obj.pose_trans[frame].clone()
                    vec = torch.zeros(3, dtype=torch.float64)
                    vec[axis] = sign * (s / radius if turn else s)
                    if turn:
                        R = quat_to_matrix(normalize_quat(q0)).double()
                        centre = R @ means.mean(0).double() + t0.double()
                        Rm = _axis_angle_matrix(vec)
                        obj.pose_quats[frame] = matrix_to_quat(Rm @ R).to(q0)
                        obj.pose_trans[frame] = (Rm @ (t0.double() - centre) + centre).to(t0)
                    else:
                        obj.pose_trans[frame] = t0 + vec.to(t0)
                    err = score()
                    if err < best:
                        best, kept, moved = err, kept + 1, True
                    else:
                        obj.pose_quats[frame], obj.pose_trans[frame] = q0, t0
    return kept


def _axis_angle_matrix(vec: Tensor) -> Tensor:  # [3] -> [3, 3], Rodrigues
    angle = float(vec.norm())
    if angle == 0.0:
        return torch.eye(3, dtype=vec.dtype)
    k = vec / angle
    K = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=vec.dtype)
    return torch.eye(3, dtype=vec.dtype) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


# Pose candidates are scored on at most this many training views at half
# resolution: a wrong pose is off by millimetres to centimetres, several
# pixels even at half size, and scoring is 8x cheaper than at full size.
SCORE_VIEWS, SCORE_SCALE = 4, 0.5


def _image_error(model: DyTactModel, data: FitData, frame: int, config: FitConfig) -> Callable[[], float]:
    """A callable: the mean absolute colour error of the model's render at `frame`,
    as it stands when called, over up to SCORE_VIEWS evenly spread training views
    at SCORE_SCALE of their size."""
    C = data.viewmats.shape[0]
    views = torch.linspace(0, C - 1, min(SCORE_VIEWS, C)).round().long().unique()
    w, h = max(1, round(data.width * SCORE_SCALE)), max(1, round(data.height * SCORE_SCALE))
    Ks = data.Ks[views].clone()
    Ks[:, 0] *= w / data.width
    Ks[:, 1] *= h / data.height
    def shrink(images: Tensor) -> Tensor:  # [K, H, W, 3] -> [K, h, w, 3]
        return torch.nn.functional.interpolate(images.permute(0, 3, 1, 2), size=(h, w),
                                               mode="area").permute(0, 2, 3, 1)

    target = shrink(data.images[frame, views])
    backgrounds = None if data.backgrounds is None else shrink(data.backgrounds[views])

    def score() -> float:
        with torch.no_grad():
            render = render_views(model, frame, data.viewmats[views], Ks, w, h, config.background, config.backend,
                                  config.convention, backgrounds, model.camera_gains(views))
            return float((render - target.to(render)).abs().mean())
    return score


@torch.no_grad()
def init_object_pose(model: DyTactModel, obj, frame: int, follow_distance: float,
                     score: Callable[[], float] | None = None, keep_current: bool = False,
                     track: np.ndarray | None = None) -> None:
    """Frame `frame`'s object pose from the previous frame's (the paper's initialisation),
    carried along by a tracked hand that holds it.

    Within a window no frame has been fitted yet, so a plain copy would put
    every frame at the first one's pose, and photometric gradients cannot
    pull an object back across centimetres (a handover moves it by many).
    An object held by a hand moves rigidly with it, so a candidate pose
    follows the rigid motion (Kabsch) of the hand vertices within
    `follow_distance` of the object's surfels in the previous frame.

    With `score` (the model's image error at `frame`, see `_image_error`), the
    candidates are the copied pose and one per hand with vertices that near,
    and the one the training images favour wins: that tells a grasp from a
    touch, and a hand that lets go and moves away from one that carries the
    object off. Without images, a hand counts as holding when its near
    vertices are not all on one side of the object (the mean of their unit
    directions from its centre is below 0.9; a box held from above measures
    0.72-0.79, a fingertip touch close to 1) and move rigidly (Kabsch
    residual below `follow_distance` / 3). follow_distance = 0 always copies.
    With `keep_current` (and `score`), the frame's current pose is a candidate
    too: re-tracking a frame that has been fitted keeps its pose unless a
    pose carried from the previous frame renders closer.
    `track` (4 x 4, the capture's own pose of the object at `frame` relative
    to frame 0, from a dataset's annotation) is taken as it is when a frame's
    pose is first chosen: an untrained model's renders cannot judge it (on a
    handover they preferred poses 5 mm off the true one). When re-tracking
    (`keep_current`) it is one more candidate, judged by the fitted model.
    """
    current = (obj.pose_quats[frame].clone(), obj.pose_trans[frame].clone())
    obj.init_pose_from_previous(frame)
    tracked = None if track is None else (
        matrix_to_quat(torch.from_numpy(np.ascontiguousarray(track[:3, :3]))).to(obj.pose_quats),
        torch.from_numpy(np.ascontiguousarray(track[:3, 3])).to(obj.pose_trans))
    if tracked is not None and not keep_current:
        obj.pose_quats[frame], obj.pose_trans[frame] = tracked
        return
    if follow_distance <= 0 and tracked is None:
        return
    surfels = obj.world(frame - 1)[0].double().numpy()
    centre = surfels.mean(0)
    tree = cKDTree(surfels)
    candidates = []
    for side in (model.sides if follow_distance > 0 else ()):
        prev = model.hand_vertices(side, frame - 1).double().numpy()
        cur = model.hand_vertices(side, frame).double().numpy()
        near = tree.query(prev)[0] < follow_distance
        if near.sum() < 3:
            continue
        R, t = _kabsch(prev[near], cur[near])
        if score is None:
            dirs = prev[near] - centre
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True).clip(1e-12)
            if np.linalg.norm(dirs.mean(0)) > 0.9:  # all on one side: a touch, not a grasp
                continue
            residual = np.sqrt(np.mean(np.sum((prev[near] @ R.T + t - cur[near]) ** 2, axis=1)))
            if residual > follow_distance / 3:  # the fingers move on their own: opening or closing
                continue
        candidates.append((int(near.sum()), R, t))
    keep_current = keep_current and score is not None
    if not candidates and not keep_current and tracked is None:
        return
    pose = obj.pose_matrix(frame - 1).double().numpy()
    copied = (obj.pose_quats[frame].clone(), obj.pose_trans[frame].clone())
    moved_poses = []
    for _, R, t in sorted(candidates, key=lambda c: -c[0]):
        q = matrix_to_quat(torch.from_numpy(R @ pose[:3, :3])).to(obj.pose_quats)
        moved_poses.append((q, torch.from_numpy(R @ pose[:3, 3] + t).to(obj.pose_trans)))
    if score is None:
        best = moved_poses[0]  # the hand with the most vertices at the object
    else:
        options = ([current] if keep_current else []) + [copied] + moved_poses + ([tracked] if tracked else [])
        errors = []
        for q, t in options:
            obj.pose_quats[frame], obj.pose_trans[frame] = q, t
            errors.append(score())
        best = options[int(np.argmin(errors))]
    obj.pose_quats[frame], obj.pose_trans[frame] = best


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t minimising |R a + t - b| over point pairs (P, 3)."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, cb - R @ ca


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


# -- rendering a fitted model ----------------------------------------------------------
@torch.no_grad()
def render_views(
    model: DyTactModel,
    frame: int,
    viewmats: Tensor,  # [C, 4, 4]
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    background: Sequence[float] = (0.0, 0.0, 0.0),
    backend: str = "auto",
    convention: str | None = None,
    backgrounds: Tensor | None = None,  # [C, H, W, 3]
    gains: Tensor | None = None,  # [C, 3]
) -> Tensor:  # [C, H, W, 3]
    """Colour images of the fitted scene at `frame` from arbitrary cameras, clipped to [0, 1],
    over the solid `background` colour or, when given, over per-camera `backgrounds`;
    with `gains` (training cameras' colour gains, DyTactModel.camera_gains), the
    scene's colours scaled by them (none: the average camera's, for any other camera)."""
    scene = model.scene(frame)
    solid = background if backgrounds is None and gains is None else (0.0, 0.0, 0.0)
    out = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                    viewmats.to(scene.means), Ks.to(scene.means), width, height,
                    background=torch.tensor(solid, dtype=scene.means.dtype), backend=backend, convention=convention)
    colors = _apply_gains(out, gains, background, backgrounds is not None)
    if backgrounds is not None:
        colors = colors + (1.0 - out.alphas) * backgrounds.to(colors)
    return colors.clamp(0, 1)


def _apply_gains(out, gains: Tensor | None, background: Sequence[float], has_backgrounds: bool) -> Tensor:
    """A render's colours ([K, H, W, 3], made over black wherever `gains` or per-camera
    backgrounds are in play, else over the solid `background`) with the scene scaled
    by `gains` ([K, 3], or None) and, without per-camera backgrounds, the solid colour
    put back behind it, unscaled: the background is not the camera's to scale."""
    if gains is None:
        return out.colors
    colors = out.colors * gains[:, None, None, :].to(out.colors)
    if has_backgrounds:
        return colors
    return colors + (1.0 - out.alphas) * torch.tensor(background, dtype=colors.dtype, device=colors.device)


# -- checkpoints -----------------------------------------------------------------------
def save_checkpoint(state: FitState, path: str | Path) -> Path:
    """Write everything needed to resume: parameters, optimiser and strategy
    state, RNG states, the configuration and the counters. Written to a
    temporary file first, so an interrupted save never leaves a torn file.

    The payload holds only tensors and plain Python values (dicts, lists,
    tuples, numbers, strings), so :func:`load_checkpoint` can read it with
    torch's restricted unpickler.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "version": CHECKPOINT_VERSION,
        "config": state.config.to_dict(),
        "model": state.model.state_dict(),
        "optimizers": {g: {k: o.state_dict() for k, o in opts.items()} for g, opts in state.optimizers.items()},
        "strategy_states": state.strategy_states,
        "generator": state.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "numpy_rng": _numpy_rng_to_plain(np.random.get_state()),
        "python_rng": random.getstate(),
        "counters": {"step": state.step, "window": state.window, "window_step": state.window_step,
                     "window_start": state.model.window_start,
                     "fitted_until": state.fitted_until, "fit_seconds": state.fit_seconds},
        "history": state.history,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    # Serialised in memory, written by Python: a full disk is an OSError naming the file, not torch's
    # RuntimeError from inside its zip writer.
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    tmp.write_bytes(buffer.getbuffer())
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, capture: Capture) -> FitState:
    """Rebuild a :class:`FitState` saved by :func:`save_checkpoint` for `capture`."""
    path = Path(path)
    if not path.is_file():
        raise FitError(f"{path}: checkpoint does not exist")
    try:
        with warnings.catch_warnings():
            # torch warns about the pickle protocol of files it did not write; the
            # refusal below already says what is wrong with such a file.
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            # weights_only: a checkpoint may come from anywhere, and a full
            # unpickler runs whatever callable the file names.
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = _refused_global(exc)
        if refused is None:
            raise FitError(f"{path}: not a readable checkpoint (UnpicklingError: {exc})") from None
        raise FitError(f"{path}: refused: the checkpoint holds something other than tensors and plain values "
                       f"({refused}); loading it could run code") from None
    except Exception as exc:  # torch raises many types for a corrupt file
        raise FitError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION:
        raise FitError(f"{path}: field 'version' is {payload.get('version') if isinstance(payload, dict) else None!r}, "
                       f"expected {CHECKPOINT_VERSION}")
    missing = [k for k in _CHECKPOINT_FIELDS if k not in payload]
    if missing:
        raise FitError(f"{path}: checkpoint lacks field(s) {missing}")
    try:
        config = FitConfig.from_dict(payload["config"])
    except ConfigError as exc:
        raise FitError(f"{path}: field 'config': {exc}") from None
    sd = payload["model"]
    if not isinstance(sd, dict):
        raise FitError(f"{path}: field 'model' is {type(sd).__name__}, expected a mapping of tensors")
    quats = sd.get(_FRAMES_FIELD)
    if not torch.is_tensor(quats) or quats.ndim != 2 or quats.shape[0] < 1:
        raise FitError(f"{path}: field 'model.{_FRAMES_FIELD}' is {_described(quats)}, expected a (T >= 1, 4) tensor")
    saved_frames = int(quats.shape[0])
    if saved_frames > capture.num_frames:
        raise FitError(f"{path}: checkpoint covers {saved_frames} frames, the capture only {capture.num_frames}")
    # A streamed fit may have seen fewer frames than the capture now holds.
    state = init_state(capture.subset(frames=range(saved_frames)) if saved_frames < capture.num_frames
                       else capture, config)
    counts = _check_model_state(sd, state.model, path)
    # Density control changed the surfel counts: resize before loading.
    for name, params in state.model.group_params().items():
        prefix = _param_prefix(state.model, name)
        for key in list(params.keys()):
            saved = sd[f"{prefix}.{key}"]
            params[key] = torch.nn.Parameter(saved.clone(), requires_grad=params[key].requires_grad)
    try:
        state.model.load_state_dict(sd)
    except RuntimeError as exc:
        raise FitError(f"{path}: checkpoint does not match the capture ({exc})") from None
    state.optimizers = build_optimizers(state.model, config)
    _load_optimizers(state.optimizers, payload["optimizers"], path)
    state.strategy_states = _checked_strategy_states(payload["strategy_states"], state.strategy_states, counts, path)
    for name, restore in (("generator", state.generator.set_state), ("torch_rng", torch.set_rng_state),
                          ("numpy_rng", lambda v: np.random.set_state(_numpy_rng_from_plain(v))),
                          ("python_rng", random.setstate)):
        try:
            restore(payload[name])
        except (TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise FitError(f"{path}: field {name!r} is not a random generator state ({type(exc).__name__}: "
                           f"{str(exc)[:120]})") from None
    c = _checked_counters(payload["counters"], saved_frames, path)
    if not isinstance(payload["history"], list):
        raise FitError(f"{path}: field 'history' is {type(payload['history']).__name__}, expected a list")
    state.step, state.window_step, state.fitted_until = c["step"], c["window_step"], c["fitted_until"]
    state.model.window_start = c["window_start"]
    state.window = tuple(c["window"]) if c["window"] is not None else None
    state.fit_seconds = c["fit_seconds"]
    state.history = payload["history"]
    return state


_CHECKPOINT_FIELDS = ("config", "model", "optimizers", "strategy_states", "generator", "torch_rng",
                      "numpy_rng", "python_rng", "counters", "history")
_FRAMES_FIELD = "objects.0.pose_quats"  # (T, 4): the frames the checkpoint covers


def _described(value: Any) -> str:
    """A short description of a checkpoint value for a message: a tensor's shape and dtype, else its type."""
    if torch.is_tensor(value):
        return f"a {tuple(value.shape)} {str(value.dtype).removeprefix('torch.')} tensor"
    return "missing" if value is None else f"a {type(value).__name__}"


def _check_finite(value: Tensor, field: str, path: Path) -> None:
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise FitError(f"{path}: field {field!r} has {bad} non-finite value(s) (NaN or inf)")


def _check_model_state(sd: dict, model: DyTactModel, path: Path) -> dict[str, int]:
    """Check the checkpoint's model tensors against a model built for the capture; returns the surfel
    count of each group.

    Every tensor of the model must be there (and nothing else), with the model's dtype and shape, and
    finite. A group's surfel attributes may hold another count than a fresh model's (density control
    changed it), but one count for the whole group; face ids must name faces of the hand mesh.
    """
    reference = model.state_dict()
    missing, unknown = sorted(set(reference) - set(sd)), sorted(set(sd) - set(reference))
    if missing or unknown:
        raise FitError(f"{path}: field 'model' does not match the capture's model: "
                       + "; ".join(f"{what} {keys[:4]}{' ...' if len(keys) > 4 else ''}"
                                   for what, keys in (("lacks", missing), ("has unknown", unknown)) if keys))
    groups = {_param_prefix(model, g): g for g in model.group_params()}
    counts: dict[str, tuple[int, str]] = {}
    for key, ref in reference.items():
        value, field = sd[key], f"model.{key}"
        if not torch.is_tensor(value) or value.dtype != ref.dtype:
            raise FitError(f"{path}: field {field!r} is {_described(value)}, expected a "
                           f"{str(ref.dtype).removeprefix('torch.')} tensor")
        prefix = key.rpartition(".")[0]
        if prefix in groups:
            if value.shape[1:] != ref.shape[1:] or value.ndim != ref.ndim:
                raise FitError(f"{path}: field {field!r} has shape {tuple(value.shape)}, expected (N, "
                               f"{', '.join(str(n) for n in ref.shape[1:])}) surfels")
            n, first = counts.setdefault(groups[prefix], (int(value.shape[0]), key))
            if value.shape[0] != n:
                raise FitError(f"{path}: field {field!r} has {value.shape[0]} surfels, field 'model.{first}' "
                               f"{n}: the surfel counts of group {groups[prefix]!r} disagree")
        elif value.shape != ref.shape:
            raise FitError(f"{path}: field {field!r} has shape {tuple(value.shape)}, expected {tuple(ref.shape)}")
        _check_finite(value, field, path)
        if key.endswith(".params.face_ids") and value.numel():
            faces = reference[key.removesuffix("params.face_ids") + "faces"].shape[0]
            if int(value.min()) < 0 or int(value.max()) >= faces:
                raise FitError(f"{path}: field {field!r} has face ids in [{int(value.min())}, {int(value.max())}], "
                               f"the hand mesh has {faces} faces")
    return {g: n for g, (n, _) in counts.items()}


def _load_optimizers(optimizers: dict, saved: Any, path: Path) -> None:
    """Load the saved Adam states into `optimizers`, after checking each moment against its parameter."""
    if not isinstance(saved, dict) or set(saved) != set(optimizers) or any(
            not isinstance(saved[g], dict) or set(saved[g]) != set(optimizers[g]) for g in optimizers):
        raise FitError(f"{path}: field 'optimizers' does not hold one state per optimiser of the capture's model "
                       f"({sorted((g, sorted(o)) for g, o in optimizers.items())})")
    for g, opts in optimizers.items():
        for k, opt in opts.items():
            field, sd_opt = f"optimizers.{g}.{k}", saved[g][k]
            params = [p for group in opt.param_groups for p in group["params"]]
            state = sd_opt.get("state") if isinstance(sd_opt, dict) else None
            if not isinstance(state, dict):
                raise FitError(f"{path}: field {field!r} is not an optimiser state")
            for i, moments in state.items():
                if not (isinstance(i, int) and 0 <= i < len(params)) or not isinstance(moments, dict):
                    raise FitError(f"{path}: field {field!r} has a state for parameter {i!r}, the optimiser has "
                                   f"{len(params)}")
                for name, value in moments.items():
                    if not torch.is_tensor(value):
                        raise FitError(f"{path}: field '{field}.state.{i}.{name}' is {_described(value)}, expected "
                                       "a tensor")
                    if name != "step" and value.shape != params[i].shape:
                        raise FitError(f"{path}: field '{field}.state.{i}.{name}' has shape {tuple(value.shape)}, "
                                       f"its parameter {tuple(params[i].shape)}")
                    _check_finite(value, f"{field}.state.{i}.{name}", path)
            try:
                opt.load_state_dict(sd_opt)
            except (KeyError, TypeError, ValueError, RuntimeError) as exc:
                raise FitError(f"{path}: field {field!r} does not fit its optimiser ({type(exc).__name__}: "
                               f"{str(exc)[:120]})") from None


def _checked_strategy_states(saved: Any, fresh: dict, counts: dict[str, int], path: Path) -> dict:
    """The saved density-control states, each per-surfel tensor checked against its group's surfel count."""
    if not isinstance(saved, dict) or set(saved) != set(fresh) or not all(isinstance(v, dict) for v in saved.values()):
        raise FitError(f"{path}: field 'strategy_states' does not hold one state per group {sorted(fresh)}")
    for g, st in saved.items():
        for name, value in st.items():
            field = f"strategy_states.{g}.{name}"
            if torch.is_tensor(value):
                if value.ndim and g in counts and value.shape[0] != counts[g]:
                    raise FitError(f"{path}: field {field!r} has {value.shape[0]} entries, group {g!r} "
                                   f"{counts[g]} surfels")
                _check_finite(value, field, path)
            elif isinstance(value, float) and not math.isfinite(value):
                raise FitError(f"{path}: field {field!r} is {value!r}, expected a finite number")
    return saved


def _checked_counters(c: Any, frames: int, path: Path) -> dict:
    """The saved step counters, window and fit time, each checked for its type and range."""
    def count(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    if not isinstance(c, dict):
        raise FitError(f"{path}: field 'counters' is {type(c).__name__}, expected a mapping")
    for key in ("step", "window_step", "window_start", "fitted_until"):
        if not count(c.get(key)):
            raise FitError(f"{path}: field 'counters.{key}' is {c.get(key)!r}, expected an integer >= 0")
    if c["fitted_until"] > frames or c["window_start"] > frames:
        raise FitError(f"{path}: field 'counters' has fitted_until {c['fitted_until']} and window_start "
                       f"{c['window_start']}, the checkpoint covers {frames} frames")
    w = c.get("window")
    if w is not None and not (isinstance(w, (list, tuple)) and len(w) == 2 and all(count(x) for x in w)
                              and w[0] < w[1] <= frames):
        raise FitError(f"{path}: field 'counters.window' is {w!r}, expected null or [start, stop) within "
                       f"{frames} frames")
    seconds = c.get("fit_seconds")
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)) or not 0 <= seconds < math.inf:
        raise FitError(f"{path}: field 'counters.fit_seconds' is {seconds!r}, expected a finite number >= 0")
    return c


def _numpy_rng_to_plain(state: tuple) -> tuple:
    """numpy's legacy RNG state with its key array as a tensor (the restricted
    unpickler refuses numpy arrays)."""
    name, keys, pos, has_gauss, cached = state
    return name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)


def _numpy_rng_from_plain(state: tuple) -> tuple:
    """Inverse of :func:`_numpy_rng_to_plain`."""
    name, keys, pos, has_gauss, cached = state
    return name, keys.numpy().astype(np.uint32), pos, has_gauss, cached


def _refused_global(exc: Exception) -> str | None:
    """The line of torch's refusal that names the class or callable the file
    asked for (without its advice to retry with the unsafe loader), or None
    when the file is merely not a pickle torch can read."""
    for line in str(exc).splitlines():
        if "GLOBAL" in line:
            return line.strip()
    return None


def _param_prefix(model: DyTactModel, group: str) -> str:
    if group.startswith("hand_"):
        return f"hands.{group.removeprefix('hand_')}.params"
    return f"objects.{int(group.removeprefix('object'))}.params"


# -- progress --------------------------------------------------------------------------
def format_seconds(seconds: float) -> str:
    """12 s, 3 min 05 s, 1 h 02 min."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class _Progress:
    """A one-line progress bar with loss and PSNR on stderr (no dependency)."""

    def __init__(self, total: int, label: str, enabled: bool, every: int) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.t0 = time.perf_counter()
        self.first: int | None = None  # the step the bar started at (a resumed window starts late)
        self.tty = sys.stderr.isatty()

    def update(self, done: int, record: dict | None) -> None:
        if self.first is None:
            self.first = done
        if not self.enabled or record is None:
            return
        frac = done / self.total
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        rate = (time.perf_counter() - self.t0) / max(done - self.first, 1)
        line = (f"fit {self.label} [{bar}] {done}/{self.total} loss {record['loss']:.4f} "
                f"psnr {record['psnr']:.2f} surfels {record['surfels']} {rate:.2f}s/it "
                f"ETA {format_seconds(rate * (self.total - done))}")
        if self.tty:
            print("\r" + line, end="", file=sys.stderr, flush=True)
        elif done == self.total or done % max(self.total // 10, 1) == 0:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)
