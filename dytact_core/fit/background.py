"""What lies behind the hands and the object in each training view.

The cameras of a rig do not move, so each one sees one static background.
A render composited over that background can be compared with the whole
captured image: the background is explained instead of masked away, and a
foreground mask that is a few pixels off no longer decides what the
surfels must cover.

The background of a camera is its plate (an image of the empty scene, when
the capture has one) or is estimated from the frames themselves: each pixel
takes the median of its values over the frames where it is background. With
masks, a pixel is background in a frame when the mask, grown by a tolerance,
leaves it out (so a mask that is a few pixels too tight still keeps the hand's
edge out of the estimate); without masks, every frame counts, and the median
holds wherever the hands and the object cover a pixel in fewer than half of
the frames.

Arrays are float32 in [0, 1]: images [T, C, H, W, 3], masks [T, C, H, W]
in [0, 1], backgrounds [C, H, W, 3].
"""
from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from dytact_core.errors import ConfigError


class Backgrounds(NamedTuple):
    """Per-camera background images and where they can be trusted.

    images : [C, H, W, 3] float32 in [0, 1]
    known : [C, H, W] bool, False where no frame showed the background (the
        pixel is covered in every frame); there the fit masks the target instead
    source : "plate" (the capture's plates) or "frames" (estimated from them)
    """

    images: np.ndarray
    known: np.ndarray
    source: str


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def grow_masks(masks: np.ndarray, radius: int) -> np.ndarray:
    """Masks [..., H, W] > 0.5 dilated by `radius` pixels (a disk), as bool."""
    binary = masks > 0.5
    if radius <= 0:
        return binary
    flat = binary.reshape(-1, *binary.shape[-2:]).astype(np.uint8)
    kernel = _disk(radius)
    return np.stack([cv2.dilate(m, kernel) for m in flat]).astype(bool).reshape(binary.shape)


def boundary_weights(masks: np.ndarray, band: int) -> np.ndarray:
    """[..., H, W] float32: 0 within `band` pixels of a mask's boundary (either side), else 1.

    The silhouette term skips that band: a mask that is up to `band` pixels
    too wide or too tight then asks nothing wrong of the render.
    """
    binary = masks > 0.5
    if band <= 0:
        return np.ones(binary.shape, dtype=np.float32)
    flat = binary.reshape(-1, *binary.shape[-2:]).astype(np.uint8)
    kernel = _disk(band)
    ring = [cv2.dilate(m, kernel) != cv2.erode(m, kernel) for m in flat]
    return (~np.stack(ring)).astype(np.float32).reshape(binary.shape)


def estimate_backgrounds(images: np.ndarray, masks: np.ndarray | None, tolerance: int) -> Backgrounds:
    """Each camera's background from the frames: the per-pixel median over the
    frames where the pixel is background.

    Parameters
    ----------
    images : [T, C, H, W, 3] float32 in [0, 1]
    masks : [T, C, H, W] foreground masks in [0, 1], or None (every frame counts)
    tolerance : pixels the masks are grown by before a pixel counts as background
    """
    if images.ndim != 5 or images.shape[-1] != 3:
        raise ConfigError(f"estimate_backgrounds: images must be [T, C, H, W, 3], got {images.shape}")
    if masks is None:
        med = np.median(images, axis=0).astype(np.float32)
        return Backgrounds(med, np.ones(med.shape[:-1], dtype=bool), "frames")
    if masks.shape != images.shape[:-1]:
        raise ConfigError(f"estimate_backgrounds: masks must be {images.shape[:-1]}, got {masks.shape}")
    free = ~grow_masks(masks, tolerance)  # [T, C, H, W]
    # A NaN where the pixel is covered; nanmedian skips them, all-NaN pixels stay unknown.
    values = np.where(free[..., None], images, np.nan)
    known = free.any(axis=0)
    med = np.zeros(images.shape[1:], dtype=np.float32)
    med[known] = np.nanmedian(values[:, known], axis=0)
    return Backgrounds(med, known, "frames")


def footprint_backgrounds(images: np.ndarray, footprints: np.ndarray, margin: int,
                          fallback: np.ndarray) -> Backgrounds:
    """Each camera's background from frames whose foreground is where the model renders.

    Without masks the median over all frames holds the hands and the object
    wherever they stay put for half the frames (an object waiting to be
    picked up, a hand holding it still), and the fit then has no reason to
    cover them. The model's own render marks where they are: a pixel counts
    as background in a frame when it lies more than `margin` pixels outside
    that frame's footprint (the model's alpha over 0.5), so a render that is
    off by a few pixels still keeps the scene's edge out of the estimate.
    Pixels inside every frame's footprint are filled in from the known
    background around them (the scene covers them throughout, so only the
    render's translucent fringe sees them); a camera with no known pixel
    keeps `fallback`.

    Parameters
    ----------
    images : [F, C, H, W, 3] float32 in [0, 1], the frames fitted so far
    footprints : [F, C, H, W] bool, where the model renders the scene in them
    margin : pixels the footprints are grown by
    fallback : [C, H, W, 3] the current estimate
    """
    if footprints.shape != images.shape[:-1]:
        raise ConfigError(f"footprint_backgrounds: footprints must be {images.shape[:-1]}, got {footprints.shape}")
    free = ~grow_masks(footprints.astype(np.float32), margin)
    values = np.where(free[..., None], images, np.nan)
    known = free.any(axis=0)  # [C, H, W]
    med = fallback.astype(np.float32).copy()
    med[known] = np.nanmedian(values[:, known], axis=0)
    for c in range(med.shape[0]):
        if known[c].all() or not known[c].any():
            continue
        holes = (~known[c]).astype(np.uint8)
        img = np.clip(med[c] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        filled = cv2.inpaint(img, holes, 3, cv2.INPAINT_TELEA).astype(np.float32) / 255.0
        med[c][~known[c]] = filled[~known[c]]
    return Backgrounds(med, np.ones(med.shape[:-1], dtype=bool), "frames")


def plate_backgrounds(plates: list[np.ndarray], width: int, height: int) -> Backgrounds:
    """The capture's plates ((H0, W0, 3) uint8 per camera) resized to the fitting size."""
    out = []
    for plate in plates:
        img = plate if plate.shape[:2] == (height, width) else cv2.resize(plate, (width, height),
                                                                           interpolation=cv2.INTER_AREA)
        out.append(img.astype(np.float32) / 255.0)
    images = np.stack(out)
    return Backgrounds(images, np.ones(images.shape[:-1], dtype=bool), "plate")


__all__ = ["Backgrounds", "boundary_weights", "estimate_backgrounds", "footprint_backgrounds", "grow_masks",
           "plate_backgrounds"]
