"""Evaluation against a capture's ground truth: contacts (MANUS protocol) and novel views.

- Contact: the accumulated map of each hand, clipped to [0, 1], rendered
  with the ground truth onto the canonical hand (the template at rest) from
  evaluation cameras around it, binarised at 0.5; IoU and F1 averaged over
  views, plus the same per template vertex (`dytact_core.metrics`).
- The MANO-only baseline: the same contact rule on the tracked MANO mesh
  (each face sampled at its corners and edge midpoints, i.e. the subdivided
  mesh) against the true object surface at its true pose, the most
  favourable object the baseline could get. Read two ways: a vertex takes
  the mean of its faces, as DyTact's default readout does ("MANO
  baseline"), or the value at the vertex itself, where the ground truth is
  defined ("MANO baseline (per vertex)").
- Novel views: PSNR / SSIM of the fitted model rendered from held-out cameras.
"""
from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np
import torch

from dytact_core.cameras import Camera, intrinsics, look_at
from dytact_core.capture import Capture
from dytact_core.contact import FACE_SAMPLES, contact_values, face_samples, frame_maps
from dytact_core.errors import CaptureError
from dytact_core.fit.model import DyTactModel, posed_vertices
from dytact_core.fit.views import render_views
from dytact_core.geometry import MeshDistance
from dytact_core.hands import load_hand_model
from dytact_core.metrics import manus_contact_metrics, psnr, ssim


def _require_gt(capture: Capture, what: str):
    if capture.gt is None:
        raise CaptureError(f"{capture.source}: {what} needs ground truth (gt.npz), the capture has none")
    return capture.gt


def canonical_hand(side: str, kind: str = "procedural", mano_dir: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The template hand at rest (zero pose and shape): vertices (V, 3), faces (F, 3)."""
    model = load_hand_model(side=side, kind=kind, mano_dir=mano_dir)
    z = torch.zeros(1, 3)
    with torch.no_grad():
        out = model(z, torch.zeros(1, 45), torch.zeros(1, 10), z)
    return out.vertices[0].double().numpy(), model.faces.numpy()


def evaluation_cameras(vertices: np.ndarray, n: int = 8, size: int = 256) -> list[Camera]:
    """`n` cameras on a sphere around a mesh (both the palm and the back are seen)."""
    center = 0.5 * (vertices.min(0) + vertices.max(0))
    radius = float(np.linalg.norm(vertices - center, axis=1).max())
    fov = 40.0
    dist = radius / math.sin(math.radians(fov / 2)) * 1.05
    K = intrinsics(fov, size, size)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    cams = []
    for i in range(n):
        z = 1.0 - 2.0 * (i + 0.5) / n  # evenly spread over the whole sphere
        r = math.sqrt(max(0.0, 1.0 - z * z))
        d = np.array([r * math.cos(i * golden), r * math.sin(i * golden), z])
        up = (0.0, 0.0, 1.0) if abs(z) < 0.9 else (0.0, 1.0, 0.0)
        cams.append(look_at(f"eval{i}", center + dist * d, center, K, size, size, up=up))
    return cams


def contact_metrics(
    predicted: dict[str, np.ndarray],  # side -> [V] accumulated per template vertex
    capture: Capture,
    num_views: int = 8,
    hand_model: str = "procedural",
    mano_dir: str | None = None,
) -> dict[str, dict]:
    """MANUS-protocol metrics of accumulated contact maps, per hand side."""
    gt = _require_gt(capture, "contact evaluation")
    out = {}
    for side, pred in predicted.items():
        if side not in gt.distance:
            raise CaptureError(f"{capture.source}: ground truth has no hand {side!r} (has {sorted(gt.distance)})")
        verts, faces = canonical_hand(side, hand_model, mano_dir)
        out[side] = manus_contact_metrics(pred, gt.accumulated[side], verts, faces, evaluation_cameras(verts, num_views))
    return out


def mean_over_sides(metrics: dict[str, dict], key: str) -> float:
    return float(np.mean([m[key] for m in metrics.values()]))


# -- the MANO-only baseline ------------------------------------------------------------
def mesh_contact_map(vertices: np.ndarray, faces: np.ndarray, distance, tau: float,
                     reduce: str = "mean") -> np.ndarray:
    """One frame's per-vertex contact (V,) of a hand mesh (V, 3) from the contact values c of
    its six samples per face (corners and edge midpoints) at `distance` (P, 3) -> (P,).

    reduce "mean": each face's value is the mean c of its samples and a vertex takes the
    mean of its faces, as DyTact's surfels do; "corners": a vertex takes c at itself."""
    pts, _, fid = face_samples(vertices, faces)
    c = contact_values(distance(pts), tau)
    if reduce == "corners":
        return frame_maps(fid, c, faces, vertices.shape[0], "corners")[1]
    per_face = c.reshape(-1, FACE_SAMPLES).mean(axis=1)
    return frame_maps(np.arange(len(faces)), per_face, faces, vertices.shape[0], reduce)[1]


def mano_baseline(capture: Capture, hand_model: str = "procedural", mano_dir: str | None = None,
                  reduce: str = "mean") -> dict[str, np.ndarray]:
    """Accumulated contact per template vertex from the tracked MANO meshes alone.

    Each face's value is the mean contact value c of its six samples
    (corners and edge midpoints) against the true object surface at its true
    pose; a vertex takes the mean of its faces, as DyTact's surfels do
    (`reduce` "mean"), or its own value ("corners": the per-vertex baseline).
    """
    gt = _require_gt(capture, "the MANO baseline")
    distance = MeshDistance(gt.object_vertices, gt.object_faces, max_distance=gt.tau)
    out = {}
    for side, mano in capture.hands.items():
        model = load_hand_model(side=side, kind=hand_model, mano_dir=mano_dir)
        verts = posed_vertices(model, mano, capture.source).double().numpy()
        faces = model.faces.numpy()
        acc = np.zeros(verts.shape[1])
        for j in range(capture.num_frames):
            pose = gt.object_poses[j]
            # Distances in the object's frame, where the true mesh is.
            acc += mesh_contact_map(verts[j], faces, lambda p: distance((p - pose[:3, 3]) @ pose[:3, :3]), gt.tau,
                                    reduce)
        out[side] = acc
    return out


# -- novel views -----------------------------------------------------------------------
def heldout_target(gt, frame: int, camera: int) -> np.ndarray:
    """(H, W, 3) float64 in [0, 1]: held-out image `camera` of `frame` with the background
    (mask 0) set black, as the model is rendered on black."""
    target = gt.heldout_images[frame][camera].astype(np.float64) / 255.0
    if gt.heldout_masks is not None:
        target = target * (gt.heldout_masks[frame][camera][..., None] > 127)
    return target


def heldout_metrics(
    model: DyTactModel,
    capture: Capture,
    frames: Sequence[int] | None = None,
    image_scale: float = 1.0,
    backend: str = "auto",
    convention: str | None = None,
) -> dict[str, float]:
    """Mean PSNR and SSIM of the model rendered from the held-out cameras (rendered with the
    fit's `backend` and `convention`).

    Targets are the held-out images with the background (mask 0) set black,
    as the model is rendered on black.
    """
    gt = _require_gt(capture, "held-out view evaluation")
    if not gt.heldout_cameras:
        raise CaptureError(f"{capture.source}: ground truth has no held-out cameras")
    frames = range(capture.num_frames) if frames is None else frames
    cams = gt.heldout_cameras
    w, h = round(cams[0].width * image_scale), round(cams[0].height * image_scale)
    Ks = np.stack([c.K for c in cams]).copy()
    Ks[:, 0] *= w / cams[0].width
    Ks[:, 1] *= h / cams[0].height
    viewmats = torch.from_numpy(np.stack([c.viewmat for c in cams])).float()
    Ks_t = torch.from_numpy(Ks).float()
    psnrs, ssims = [], []
    for j in frames:
        renders = render_views(model, j, viewmats, Ks_t, w, h, backend=backend, convention=convention).cpu().numpy()
        for c in range(len(cams)):
            target = heldout_target(gt, j, c)
            if target.shape[:2] != (h, w):
                target = cv2.resize(target, (w, h), interpolation=cv2.INTER_AREA)
            psnrs.append(psnr(renders[c], target))
            ssims.append(ssim(renders[c], target))
    return {"psnr": float(np.mean(psnrs)), "ssim": float(np.mean(ssims))}
