"""Evaluation metrics: image quality (PSNR, SSIM) and contact IoU / F1 (MANUS protocol).

Image metrics follow scikit-image's definitions (`peak_signal_noise_ratio`,
`structural_similarity` with ``gaussian_weights=True, sigma=1.5,
use_sample_covariance=False``) so numbers compare with published ones.

Contact metrics compare binary masks: IoU = TP / (|P| + |G| - TP) and
F1 = 2 TP / (|P| + |G|). When both masks are empty there is nothing to
get wrong; :func:`binary_iou_f1` returns `both_empty` (1.0 by default)
for both. The rendered protocol (:func:`manus_contact_metrics`) renders
the accumulated maps, clipped to [0, 1], onto the hand from each
evaluation camera on a black background, binarizes at `threshold`
(value >= threshold is contact) and averages IoU and F1 over the views in
which at least one of the two masks is non-empty; if there is no such
view, both are 1.0. The per-vertex metrics binarize the vertex values the
same way and need no rendering.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

from dytact_core.cameras import Camera
from dytact_core.errors import ConfigError
from dytact_core.losses import ssim_map


def _image(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3:
        raise ConfigError(f"metrics: {name} must be [H, W] or [H, W, D], got {arr.shape}")
    return arr


def psnr(image: Any, reference: Any, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB of `image` against `reference` ([H, W] or [H, W, D]).

    Identical images give inf.
    """
    a, b = _image(image, "image"), _image(reference, "reference")
    if a.shape != b.shape:
        raise ConfigError(f"psnr: image shapes differ: {a.shape} vs {b.shape}")
    mse = float(np.mean((a - b) ** 2))
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(data_range**2 / mse)


def ssim(image: Any, reference: Any, data_range: float = 1.0) -> float:
    """Mean SSIM (11 x 11 Gaussian window, sigma 1.5) over the windows inside the image, channels averaged."""
    a, b = _image(image, "image"), _image(reference, "reference")
    if a.shape != b.shape:
        raise ConfigError(f"ssim: image shapes differ: {a.shape} vs {b.shape}")
    if min(a.shape[:2]) < 11:
        raise ConfigError(f"ssim: images must be at least 11 x 11 pixels, got {a.shape[:2]}")
    if not data_range > 0:
        raise ConfigError(f"ssim: data_range must be positive, got {data_range}")
    # Scaling both images to [0, 1] is the same as scaling C1 and C2 by data_range^2.
    ta = torch.from_numpy(a / data_range)[None]
    tb = torch.from_numpy(b / data_range)[None]
    return float(ssim_map(ta, tb, padding="valid").mean())


def binary_iou_f1(pred: Any, gt: Any, both_empty: float = 1.0) -> tuple[float, float]:
    """IoU and F1 of two boolean masks of the same shape; `both_empty` when neither has a true entry."""
    p = np.asarray(pred.detach().cpu() if isinstance(pred, torch.Tensor) else pred).astype(bool)
    g = np.asarray(gt.detach().cpu() if isinstance(gt, torch.Tensor) else gt).astype(bool)
    if p.shape != g.shape:
        raise ConfigError(f"binary_iou_f1: mask shapes differ: {p.shape} vs {g.shape}")
    tp = int(np.count_nonzero(p & g))
    total = int(np.count_nonzero(p)) + int(np.count_nonzero(g))
    if total == 0:
        return both_empty, both_empty
    return tp / (total - tp), 2.0 * tp / total


def vertex_contact_metrics(pred_values: Any, gt_values: Any, threshold: float = 0.5) -> dict[str, float]:
    """Per-template-vertex IoU and F1 of maps (V,) binarized at value >= `threshold` after clipping to [0, 1]."""
    p = np.clip(np.asarray(pred_values, dtype=np.float64), 0.0, 1.0)
    g = np.clip(np.asarray(gt_values, dtype=np.float64), 0.0, 1.0)
    if p.ndim != 1 or p.shape != g.shape:
        raise ConfigError(f"vertex_contact_metrics: expected two [V] maps, got {p.shape} and {g.shape}")
    iou, f1 = binary_iou_f1(p >= threshold, g >= threshold)
    return {"iou": iou, "f1": f1}


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def render_vertex_values(
    vertices: Any,  # [V, 3] world
    faces: Any,  # [F, 3]
    values: Any,  # [V]
    camera: Camera,
    near: float = 1e-6,
    return_coverage: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Z-buffered render of per-vertex values on a mesh, black (0) background.

    Each pixel centre (x + 0.5, y + 0.5) takes the nearest covering face and
    its perspective-correct barycentric interpolation of `values`. Faces
    with a vertex at depth <= `near` are skipped. Pixels on a shared edge
    are covered by both faces; the z-buffer keeps one.

    Returns
    -------
    image : (H, W) float64
    coverage : (H, W) bool, where the mesh was drawn (only with `return_coverage`)
    """
    verts = np.asarray(vertices, dtype=np.float64)
    tris = np.asarray(faces, dtype=np.int64)
    vals = np.asarray(values, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ConfigError(f"render_vertex_values: vertices must be [V, 3], got {verts.shape}")
    if tris.ndim != 2 or tris.shape[1] != 3:
        raise ConfigError(f"render_vertex_values: faces must be [F, 3], got {tris.shape}")
    if vals.shape != (verts.shape[0],):
        raise ConfigError(f"render_vertex_values: values must be [{verts.shape[0]}], got {vals.shape}")
    w, h = camera.width, camera.height
    image = np.zeros((h, w))
    coverage = np.zeros((h, w), dtype=bool)
    uv, z = camera.project(verts)
    tri_uv, tri_z, tri_v = uv[tris], z[tris], vals[tris]  # [F, 3, 2], [F, 3], [F, 3]
    area = _cross2(tri_uv[:, 1] - tri_uv[:, 0], tri_uv[:, 2] - tri_uv[:, 0])
    ok = np.all(tri_z > near, axis=1) & (np.abs(area) > 1e-12)
    tri_uv, tri_z, tri_v, area = tri_uv[ok], tri_z[ok], tri_v[ok], area[ok]
    # Pixel x has its centre at x + 0.5: the candidates are the centres inside the bounding box.
    x0 = np.clip(np.ceil(tri_uv[:, :, 0].min(1) - 0.5), 0, w).astype(np.int64)
    x1 = np.clip(np.floor(tri_uv[:, :, 0].max(1) - 0.5), -1, w - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tri_uv[:, :, 1].min(1) - 0.5), 0, h).astype(np.int64)
    y1 = np.clip(np.floor(tri_uv[:, :, 1].max(1) - 0.5), -1, h - 1).astype(np.int64)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    counts = nx * ny
    if counts.sum() == 0:
        return (image, coverage) if return_coverage else image
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    px = x0[face] + local % nx[face]
    py = y0[face] + local // nx[face]
    p = np.stack([px + 0.5, py + 0.5], axis=-1)
    a, b, c = tri_uv[face, 0], tri_uv[face, 1], tri_uv[face, 2]
    w0 = _cross2(b - p, c - p) / area[face]
    w1 = _cross2(c - p, a - p) / area[face]
    w2 = 1.0 - w0 - w1
    bary = np.stack([w0, w1, w2], axis=-1)
    # A tolerance of 1e-9 keeps pixel centres exactly on an edge from falling through both faces.
    inside = np.all(bary >= -1e-9, axis=-1)
    face, px, py, bary = face[inside], px[inside], py[inside], bary[inside]
    inv_z = (bary / tri_z[face]).sum(-1)
    value = (bary * tri_v[face] / tri_z[face]).sum(-1) / inv_z
    depth = 1.0 / inv_z
    pid = py * w + px
    order = np.lexsort((depth, pid))
    pid, value = pid[order], value[order]
    first = np.ones(len(pid), dtype=bool)
    first[1:] = pid[1:] != pid[:-1]
    image.flat[pid[first]] = value[first]
    coverage.flat[pid[first]] = True
    return (image, coverage) if return_coverage else image


def manus_contact_metrics(
    pred_values: Any,  # [V]
    gt_values: Any,  # [V]
    vertices: Any,  # [V, 3]
    faces: Any,  # [F, 3]
    cameras: Sequence[Camera],
    threshold: float = 0.5,
) -> dict[str, Any]:
    """Contact IoU / F1 under the MANUS rendered protocol, plus the per-vertex ones.

    Returns
    -------
    dict with "iou", "f1" (view averages), "per_view_iou", "per_view_f1"
    (lists, NaN for views where both masks are empty), "vertex_iou",
    "vertex_f1".
    """
    if not cameras:
        raise ConfigError("manus_contact_metrics: no evaluation cameras given")
    pred = np.clip(np.asarray(pred_values, dtype=np.float64), 0.0, 1.0)
    gt = np.clip(np.asarray(gt_values, dtype=np.float64), 0.0, 1.0)
    ious, f1s = [], []
    for cam in cameras:
        pred_img = render_vertex_values(vertices, faces, pred, cam)
        gt_img = render_vertex_values(vertices, faces, gt, cam)
        iou, f1 = binary_iou_f1(pred_img >= threshold, gt_img >= threshold, both_empty=math.nan)
        ious.append(iou)
        f1s.append(f1)
    informative = [i for i, v in enumerate(ious) if not math.isnan(v)]
    vertex = vertex_contact_metrics(pred, gt, threshold)
    return {
        "iou": float(np.mean([ious[i] for i in informative])) if informative else 1.0,
        "f1": float(np.mean([f1s[i] for i in informative])) if informative else 1.0,
        "per_view_iou": ious,
        "per_view_f1": f1s,
        "vertex_iou": vertex["iou"],
        "vertex_f1": vertex["f1"],
    }
