"""Contact sheets: every view of one frame, tiled, with camera names (`dytact synth`)."""
from __future__ import annotations

import math

import numpy as np

from dytact_core.capture import Capture


def grasp_frame(capture: Capture) -> int:
    """The frame to show: the middle of the frames where the hands touch the object most.

    Uses the ground-truth contact fractions; without ground truth, the middle frame.
    """
    if capture.gt is None:
        return capture.num_frames // 2
    total = sum((d < capture.gt.tau).mean(axis=1) for d in capture.gt.distance.values())
    best = np.nonzero(total >= 0.999 * total.max())[0]
    return int(best[len(best) // 2])


def contact_sheet(capture: Capture, frame: int, columns: int | None = None) -> np.ndarray:
    """(H', W', 3) uint8 RGB tile of every training and held-out view of `frame`.

    Held-out views carry a "(held out)" label; tiles are padded to the largest view.
    """
    import cv2

    views = [(c.name, img) for c, img in zip(capture.cameras, capture.frames[frame].images)]
    if capture.gt is not None and capture.gt.heldout_images:
        views += [(f"{c.name} (held out)", img)
                  for c, img in zip(capture.gt.heldout_cameras, capture.gt.heldout_images[frame])]
    h = max(img.shape[0] for _, img in views)
    w = max(img.shape[1] for _, img in views)
    cols = columns or int(math.ceil(math.sqrt(len(views))))
    rows = int(math.ceil(len(views) / cols))
    sheet = np.zeros((rows * h, cols * w, 3), dtype=np.uint8)
    for i, (name, img) in enumerate(views):
        r, c = divmod(i, cols)
        tile = np.ascontiguousarray(img)
        tile = cv2.putText(tile.copy(), name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                           cv2.LINE_AA)
        sheet[r * h:r * h + img.shape[0], c * w:c * w + img.shape[1]] = tile
    return sheet
