"""Plausible joint limits for MANO-layout poses (`clamp.clamp_pose` applies them).

Limits are boxes on each joint's axis-angle vector expressed in an anatomical
frame built from the rest joints: flexion about t x n (positive curls the
finger towards the palm), abduction about the palm normal n (positive moves a
digit towards the radial, thumb side), twist about the bone direction t. For
the thumb, n leans 45 degrees from the palm normal towards the index finger
(the thumb pulp's direction), and positive abduction moves it away from the
index. Because the frames come from the rest skeleton, the same
limits serve the right hand, its mirror and the official MANO models.
"""
from __future__ import annotations

import numpy as np

from dytact_core.errors import HandModelError
from dytact_core.hands.skeleton import CHAINS, NUM_JOINTS, PARENTS

_THUMB_FIRST = CHAINS[-1][1][0]

# (flex lo, flex hi), (abduction lo, hi), (twist lo, hi) in radians, per
# position in a chain: proximal, middle, distal.
_FINGER_LIMITS = (
    ((-0.35, 1.60), (-0.35, 0.35), (-0.15, 0.15)),  # MCP
    ((-0.10, 1.90), (-0.08, 0.08), (-0.08, 0.08)),  # PIP
    ((-0.20, 1.40), (-0.08, 0.08), (-0.08, 0.08)),  # DIP
)
_THUMB_LIMITS = (
    ((-0.60, 0.90), (-0.60, 0.80), (-0.50, 0.50)),  # CMC
    ((-0.25, 1.00), (-0.25, 0.25), (-0.25, 0.25)),  # MCP
    ((-0.35, 1.40), (-0.10, 0.10), (-0.10, 0.10)),  # IP
)


def limit_boxes() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits, each (15, 3): joints 1..15 x (flex, abduction, twist)."""
    lo = np.zeros((NUM_JOINTS - 1, 3))
    hi = np.zeros((NUM_JOINTS - 1, 3))
    for name, chain in CHAINS:
        table = _THUMB_LIMITS if name == "thumb" else _FINGER_LIMITS
        for pos, joint in enumerate(chain):
            lo[joint - 1] = [b[0] for b in table[pos]]
            hi[joint - 1] = [b[1] for b in table[pos]]
    return lo, hi


def joint_frames(
    joints: np.ndarray,  # [16, 3] rest joints
    side: str,
) -> np.ndarray:  # [16, 3, 3]
    """Anatomical frames; columns are the (flexion, abduction, twist) axes.

    With t the bone direction and n the palmar normal: flexion = t x n,
    abduction = -s n, twist = s t, where s is +1 for the right hand and -1
    for the left. The frames are right-handed, and the left hand's are
    exactly -M times the right's (M the mirror x -> -x), so a mirrored pose
    has the same local coordinates and the same limits apply to both sides.

    Parameters
    ----------
    joints : (16, 3) rest-pose joints in MANO order.
    side : "left" | "right".

    Returns
    -------
    frames : (16, 3, 3) orthonormal, det +1; frame 0 (wrist) is the identity.
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.shape != (NUM_JOINTS, 3):
        raise HandModelError(f"joint_frames: joints has shape {joints.shape}, expected (16, 3)")
    if side not in ("left", "right"):
        raise HandModelError(f"joint_frames: side {side!r} is not 'left' or 'right'")
    sign = 1.0 if side == "right" else -1.0
    palm = sign * np.cross(joints[1] - joints[0], joints[7] - joints[0])
    palm /= np.linalg.norm(palm)
    children = {p: k for k, p in enumerate(PARENTS) if p > 0}
    frames = np.tile(np.eye(3), (NUM_JOINTS, 1, 1))
    for k in range(1, NUM_JOINTS):
        if k in children:
            t = joints[children[k]] - joints[k]
        else:
            t = joints[k] - joints[PARENTS[k]]
        t /= np.linalg.norm(t)
        n = palm - (palm @ t) * t
        n /= np.linalg.norm(n)
        if k >= _THUMB_FIRST:
            # The thumb pulp faces the palm and the index finger (the thumb is
            # pronated about 45 degrees), so its flexion curls it towards both.
            toward = joints[1] - joints[k]
            toward -= (toward @ t) * t
            n = n + toward / np.linalg.norm(toward)
            n /= np.linalg.norm(n)
        frames[k] = np.stack([np.cross(t, n), -sign * n, sign * t], axis=1)
    return frames
