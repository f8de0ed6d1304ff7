"""The fitting data: a capture's training views as tensors, its cameras as matrices.

`FitData.from_capture` resizes the images by FitConfig.image_scale (scaling
K to match), converts them to float and sets up what the renders are
composited over (:mod:`dytact_core.fit.background`).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from torch import Tensor

from dytact_core.capture import Capture
from dytact_core.errors import ConfigError
from dytact_core.fit.background import boundary_weights, estimate_backgrounds, plate_backgrounds
from dytact_core.fit.config import FitConfig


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
