"""The contact colour map and the heatmap panels the demo and the benchmark write.

One colour map for every picture of a contact value c in [0, 1]
(:func:`heat`): grey where c <= 0.05 (no contact), else dark red (c near 0)
through orange to yellow (c = 1), the colour ``(1, c, 0) * (0.35 + 0.65 c)``.
The Rerun recording (:mod:`dytact_core.viz.recording`) colours hand meshes
with the same map, so a colour there reads like one in the PNGs.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dytact_core.evaluate import canonical_hand, evaluation_cameras
from dytact_core.metrics import render_vertex_values

# Below this value a vertex or pixel is drawn as "no contact" (grey).
CONTACT_SHOWN = 0.05
NO_CONTACT_GREY = 0.55


def heat(values: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """(...) values in [0, 1] (clipped) and coverage in [0, 1] -> (..., 3) uint8 RGB:
    grey hand, dark red to yellow contact, black where coverage is 0."""
    v = np.clip(values, 0, 1)[..., None]
    hot = np.concatenate([np.ones_like(v), v, np.zeros_like(v)], axis=-1) * (0.35 + 0.65 * v)
    img = np.where(v > CONTACT_SHOWN, hot, NO_CONTACT_GREY) * coverage[..., None]
    return (img * 255).astype(np.uint8)


def contact_colors(values: np.ndarray) -> np.ndarray:
    """(V,) contact values -> (V, 3) uint8 RGB in the colour map of :func:`heat` (a mesh's vertex colours)."""
    values = np.asarray(values, dtype=np.float64)
    return heat(values, np.ones_like(values))


# Heatmap panel layout: a title strip above each row, a colour bar on the right.
TITLE_H, BAR_W = 22, 64


def title_strip(text: str, width: int) -> np.ndarray:
    strip = np.full((TITLE_H, width, 3), 255, np.uint8)
    cv2.putText(strip, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def colour_bar(height: int, width: int = BAR_W) -> np.ndarray:
    """(height, width, 3) uint8: the heatmap's colours from contact 1 (top) to 0 (bottom),
    exactly as :func:`heat` draws them (grey below 0.05), labelled 1, 0.5 and 0."""
    bar = np.full((height, width, 3), 255, np.uint8)
    top, bottom = TITLE_H + 8, height - 8
    values = np.linspace(1.0, 0.0, bottom - top)[:, None].repeat(14, axis=1)
    bar[top:bottom, 6:20] = heat(values, np.ones_like(values))
    for v in (1.0, 0.5, 0.0):
        y = int(round(top + (1.0 - v) * (bottom - top - 1)))
        cv2.line(bar, (20, y), (24, y), (0, 0, 0), 1)
        cv2.putText(bar, f"{v:g}", (27, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(bar, "contact", (2, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def heatmap_panel(side: str, gt: np.ndarray, pred: np.ndarray, hand_model: str = "procedural",
                  f1: float | None = None) -> np.ndarray:
    """Ground truth (top row) and predicted (bottom row) accumulated contact, four views,
    each row under its title ("ground truth", "DyTact" with `f1` when given), with a
    colour bar on the right. RGB uint8."""
    verts, faces = canonical_hand(side, hand_model)
    cams = evaluation_cameras(verts, n=4, size=192)
    titles = (f"ground truth ({side} hand)", "DyTact" + ("" if f1 is None else f"  (F1 {f1:.3f})"))
    rows = []
    for title, values in zip(titles, (gt, pred)):
        tiles = []
        for cam in cams:
            img, cov = render_vertex_values(verts, faces, np.clip(values, 0, 1), cam, return_coverage=True)
            tiles.append(heat(img, cov))
        row = np.concatenate(tiles, axis=1)
        rows += [title_strip(title, row.shape[1]), row]
    maps = np.concatenate(rows, axis=0)
    return np.concatenate([maps, colour_bar(maps.shape[0])], axis=1)


def view_panel(state, capture, frame: int) -> np.ndarray:
    """Held-out views at `frame`: truth (top) and the fitted model's render (bottom)."""
    import torch

    from dytact_core.fit.views import render_views

    gt = capture.gt
    cams = gt.heldout_cameras
    viewmats = torch.from_numpy(np.stack([c.viewmat for c in cams])).float()
    Ks = torch.from_numpy(np.stack([c.K for c in cams])).float()
    renders = render_views(state.model, frame, viewmats, Ks, cams[0].width, cams[0].height,
                           backend=state.config.backend, convention=state.config.convention).cpu().numpy()
    truth = np.concatenate(gt.heldout_images[frame], axis=1)
    pred = np.concatenate([(r * 255).round().astype(np.uint8) for r in renders], axis=1)
    return np.concatenate([truth, pred], axis=0)


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB image; a failed write (cv2.imwrite's False) raises OSError naming the file."""
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{path}: could not write the image")
