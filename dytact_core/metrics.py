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


def render_vertex_values(
    vertices: Any,  # [V, 3] world
    faces: Any,  # [F, 3]
    values: Any,  # [V] or [V, D]
    camera: Camera,
    near: float = 1e-6,
    return_coverage: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Z-buffered render of per-vertex values on a mesh, black (0) background.

    Each pixel centre (x + 0.5, y + 0.5) takes the nearest covering face and
    its perspective-correct barycentric interpolation of `values`. Faces
    with a vertex at depth <= `near` are skipped. Pixels on a shared edge
    are covered by both faces; the z-buffer keeps one.

    Per face, the screen-space barycentrics, 1/z and value/z are affine in
    the pixel position, so each is precomputed as three coefficients and a
    candidate pixel costs a few multiply-adds.

    Returns
    -------
    image : (H, W) float64, or (H, W, D) for values (V, D)
    coverage : (H, W) bool, where the mesh was drawn (only with `return_coverage`)
    """
    verts = np.asarray(vertices, dtype=np.float64)
    tris = np.asarray(faces, dtype=np.int64)
    vals = np.asarray(values, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ConfigError(f"render_vertex_values: vertices must be [V, 3], got {verts.shape}")
    if tris.ndim != 2 or tris.shape[1] != 3:
        raise ConfigError(f"render_vertex_values: faces must be [F, 3], got {tris.shape}")
    if vals.ndim not in (1, 2) or vals.shape[0] != verts.shape[0]:
        v = verts.shape[0]
        raise ConfigError(f"render_vertex_values: values must be [{v}] or [{v}, D], got {vals.shape}")
    single = vals.ndim == 1
    vals = vals.reshape(verts.shape[0], -1)
    w, h = camera.width, camera.height
    image = np.zeros((h * w, vals.shape[1]))
    coverage = np.zeros(h * w, dtype=bool)

    def finish() -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        img = image.reshape(h, w, -1)
        img = img[..., 0] if single else img
        return (img, coverage.reshape(h, w)) if return_coverage else img

    uv, z = camera.project(verts)
    tri_uv, tri_z = uv[tris], z[tris]  # [F, 3, 2], [F, 3]
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    ok = np.all(tri_z > near, axis=1) & (np.abs(area) > 1e-12)
    tris, tri_uv, tri_z, area = tris[ok], tri_uv[ok], tri_z[ok], area[ok]
    if len(tris) == 0:
        return finish()
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]

    def edge(p: np.ndarray, q: np.ndarray) -> np.ndarray:  # [F, 3]
        """cross(p - x, q - x) / area = A x_u + B x_v + C, as (A, B, C)."""
        coef = np.stack([p[:, 1] - q[:, 1], q[:, 0] - p[:, 0], p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]], -1)
        return coef / area[:, None]

    bary = np.stack([edge(b, c), edge(c, a)], axis=1)  # [F, 2, 3] for w0, w1
    bary2 = np.array([0.0, 0.0, 1.0]) - bary[:, 0] - bary[:, 1]  # w2 = 1 - w0 - w1
    weights = np.concatenate([bary, bary2[:, None]], axis=1)  # [F, 3 (vertex), 3 (coef)]
    inv_z = np.einsum("fkc,fk->fc", weights, 1.0 / tri_z)  # [F, 3]
    val_z = np.einsum("fkc,fkd->fdc", weights, vals[tris] / tri_z[..., None])  # [F, D, 3]

    # Pixel x has its centre at x + 0.5: the candidates are the centres inside the bounding box.
    x0 = np.clip(np.ceil(tri_uv[:, :, 0].min(1) - 0.5), 0, w).astype(np.int64)
    x1 = np.clip(np.floor(tri_uv[:, :, 0].max(1) - 0.5), -1, w - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tri_uv[:, :, 1].min(1) - 0.5), 0, h).astype(np.int64)
    y1 = np.clip(np.floor(tri_uv[:, :, 1].max(1) - 0.5), -1, h - 1).astype(np.int64)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    counts = nx * ny
    if counts.sum() == 0:
        return finish()
    face = np.repeat(np.arange(len(counts)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    px = x0[face] + local % nx[face]
    py = y0[face] + local // nx[face]
    cx, cy = px + 0.5, py + 0.5
    wts = weights[face]  # [K, 3, 3]
    bc = wts[..., 0] * cx[:, None] + wts[..., 1] * cy[:, None] + wts[..., 2]  # [K, 3]
    # A tolerance of 1e-9 keeps pixel centres exactly on an edge from falling through both faces.
    inside = np.all(bc >= -1e-9, axis=-1)
    face, px, py, cx, cy = face[inside], px[inside], py[inside], cx[inside], cy[inside]
    iz = inv_z[face]
    iz = iz[:, 0] * cx + iz[:, 1] * cy + iz[:, 2]
    pid = py * w + px
    order = np.lexsort((-iz, pid))  # nearest first: largest 1/z
    pid, face, cx, cy, iz = pid[order], face[order], cx[order], cy[order], iz[order]
    first = np.ones(len(pid), dtype=bool)
    first[1:] = pid[1:] != pid[:-1]
    pid, face, cx, cy, iz = pid[first], face[first], cx[first], cy[first], iz[first]
    vz = val_z[face]  # [P, D, 3]
    image[pid] = (vz[..., 0] * cx[:, None] + vz[..., 1] * cy[:, None] + vz[..., 2]) / iz[:, None]
    coverage[pid] = True
    return finish()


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
    if pred.ndim != 1 or pred.shape != gt.shape:
        raise ConfigError(f"manus_contact_metrics: expected two [V] maps, got {pred.shape} and {gt.shape}")
    both = np.stack([pred, gt], axis=1)  # one raster pass serves both maps
    ious, f1s = [], []
    for cam in cameras:
        img = render_vertex_values(vertices, faces, both, cam)
        iou, f1 = binary_iou_f1(img[..., 0] >= threshold, img[..., 1] >= threshold, both_empty=math.nan)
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
