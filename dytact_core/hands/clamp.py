"""Clamp hand poses to the joint limits of `limits`, in the anatomical frames
of a rest skeleton (by default the procedural hand's)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from dytact_core.errors import HandModelError
from dytact_core.hands.limits import joint_frames, limit_boxes
from dytact_core.hands.procedural import build_procedural_hand


@lru_cache(maxsize=2)
def _procedural_frames(side: str) -> np.ndarray:
    data = build_procedural_hand(side)
    return joint_frames(np.asarray(data.J_regressor @ data.v_template), side)


def clamp_pose(
    hand_pose: Tensor,  # [B, 45]
    side: str = "right",
    rest_joints: np.ndarray | Tensor | None = None,  # [16, 3]
) -> Tensor:  # [B, 45]
    """Clamp hand poses to plausible joint limits (differentiable almost everywhere).

    Each joint's axis-angle vector is rotated into its anatomical frame,
    clamped per component (see `limit_boxes`) and rotated back.

    Parameters
    ----------
    hand_pose : (B, 45) axis-angle of joints 1..15 (MANO order).
    side : "left" | "right".
    rest_joints : (16, 3), optional
        Rest skeleton that defines the frames; defaults to the procedural
        hand of that side. Pass `model.rest_joints()` for an official MANO model.

    Returns
    -------
    (B, 45) tensor, same dtype and device as `hand_pose`.
    """
    if not isinstance(hand_pose, Tensor) or hand_pose.dim() != 2 or hand_pose.shape[1] != 45:
        shape = tuple(hand_pose.shape) if hasattr(hand_pose, "shape") else type(hand_pose).__name__
        raise HandModelError(f"clamp_pose: hand_pose has shape {shape}, expected [B, 45] tensor")
    if rest_joints is None:
        frames_np = _procedural_frames(side)
    else:
        joints = rest_joints.detach().cpu().numpy() if isinstance(rest_joints, Tensor) else rest_joints
        frames_np = joint_frames(joints, side)
    frames = torch.as_tensor(frames_np[1:], dtype=hand_pose.dtype, device=hand_pose.device)  # [15, 3, 3]
    lo_np, hi_np = limit_boxes()
    lo = torch.as_tensor(lo_np, dtype=hand_pose.dtype, device=hand_pose.device)
    hi = torch.as_tensor(hi_np, dtype=hand_pose.dtype, device=hand_pose.device)
    aa = hand_pose.view(-1, 15, 3)
    local = torch.einsum("jab,nja->njb", frames, aa)
    local = torch.maximum(torch.minimum(local, hi), lo)
    return torch.einsum("jab,njb->nja", frames, local).reshape(-1, 45)
