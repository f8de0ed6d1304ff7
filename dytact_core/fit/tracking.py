"""The object poses: each new frame's pose carried from the previous frame
(copied, or moved with a hand that holds the object), re-tracking with the
fitted model, and a local search for a pose that went astray."""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from dytact_core.fit.config import FitConfig
from dytact_core.fit.data import FitData
from dytact_core.fit.model import DyTactModel
from dytact_core.fit.state import FitState, _clear_pose_moments
from dytact_core.fit.views import render_views
from dytact_core.surfels import matrix_to_quat
from dytact_core.surfels.rotations import normalize_quat, quat_to_matrix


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


def pose_tensors(obj, pose: np.ndarray) -> tuple[Tensor, Tensor]:
    """A 4 x 4 object-to-world motion (from frame 0) as `obj`'s per-frame quaternion and translation rows."""
    return (matrix_to_quat(torch.from_numpy(np.ascontiguousarray(pose[:3, :3]))).to(obj.pose_quats),
            torch.from_numpy(np.ascontiguousarray(pose[:3, 3])).to(obj.pose_trans))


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
    tracked = None if track is None else pose_tensors(obj, track)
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
