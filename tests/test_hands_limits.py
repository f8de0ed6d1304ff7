"""Joint frames and the pose clamp."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dytact_core.errors import HandModelError
from dytact_core.hands import clamp_pose, joint_frames, limit_boxes, load_hand_model, mirror_pose
from dytact_core.hands.preview import grasp_pose_right


def _local(pose: torch.Tensor, side: str) -> np.ndarray:
    """[B, 15, 3] pose in the anatomical frames, computed independently of clamp_pose."""
    model = load_hand_model(side=side, dtype=torch.float64)
    frames = joint_frames(model.rest_joints().numpy(), side)[1:]
    aa = pose.detach().numpy().reshape(-1, 15, 3)
    return np.stack([[frames[j].T @ aa[b, j] for j in range(15)] for b in range(len(aa))])


@pytest.mark.parametrize("side", ["right", "left"])
def test_frames_are_right_handed_orthonormal(side):
    model = load_hand_model(side=side, dtype=torch.float64)
    frames = joint_frames(model.rest_joints().numpy(), side)
    np.testing.assert_allclose(np.einsum("jab,jac->jbc", frames, frames), np.tile(np.eye(3), (16, 1, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-12)


@pytest.mark.parametrize("side", ["right", "left"])
def test_positive_flexion_curls_towards_the_palm(side):
    model = load_hand_model(side=side, dtype=torch.float64)
    frames = joint_frames(model.rest_joints().numpy(), side)
    pose = torch.zeros(1, 45, dtype=torch.float64)
    pose[0, 9:12] = torch.as_tensor(frames[4][:, 0] * 1.2)  # joint 4, middle MCP: flexion
    zeros = torch.zeros(1, 3, dtype=torch.float64)
    rest = model(zeros, torch.zeros_like(pose)).joints[0, 6]
    bent = model(zeros, pose).joints[0, 6]
    # The palm faces -y for both hands (the left is mirrored in x only).
    assert bent[1] < rest[1] - 0.02


@pytest.mark.parametrize("side", ["right", "left"])
def test_clamp_puts_every_joint_inside_its_box(side):
    gen = torch.Generator().manual_seed(0)
    pose = 2.0 * torch.randn(64, 45, generator=gen, dtype=torch.float64)
    clamped = clamp_pose(pose, side)
    local = _local(clamped, side)
    lo, hi = limit_boxes()
    assert (local >= lo - 1e-12).all() and (local <= hi + 1e-12).all()
    # Something was actually out of range, and clamping twice changes nothing.
    assert (clamped - pose).abs().max() > 0.5
    torch.testing.assert_close(clamp_pose(clamped, side), clamped, rtol=0, atol=1e-12)


def test_poses_inside_the_limits_are_unchanged():
    lo, hi = limit_boxes()
    rng = np.random.default_rng(1)
    local = lo + (hi - lo) * rng.uniform(0.05, 0.95, size=(10, 15, 3))
    model = load_hand_model(dtype=torch.float64)
    frames = joint_frames(model.rest_joints().numpy(), "right")[1:]
    pose = torch.as_tensor(np.einsum("jab,njb->nja", frames, local).reshape(10, 45))
    torch.testing.assert_close(clamp_pose(pose), pose, rtol=0, atol=1e-12)
    grasp = torch.as_tensor(grasp_pose_right())[None]
    torch.testing.assert_close(clamp_pose(grasp), grasp, rtol=0, atol=1e-12)


def test_clamp_commutes_with_mirroring():
    gen = torch.Generator().manual_seed(2)
    pose = 1.5 * torch.randn(8, 45, generator=gen, dtype=torch.float64)
    right = clamp_pose(pose, "right").numpy()
    left = clamp_pose(torch.as_tensor(mirror_pose(pose.numpy())), "left").numpy()
    np.testing.assert_allclose(left, mirror_pose(right), atol=1e-12)


def test_model_clamp_uses_its_own_frames_and_is_differentiable():
    model = load_hand_model(side="left", dtype=torch.float64)
    pose = (1.5 * torch.randn(3, 45, dtype=torch.float64)).requires_grad_()
    out = model.clamp_pose(pose)
    torch.testing.assert_close(out, clamp_pose(pose, "left"), rtol=0, atol=1e-12)
    out.sum().backward()
    assert torch.isfinite(pose.grad).all()


def test_clamp_rejects_bad_shapes():
    with pytest.raises(HandModelError, match=r"clamp_pose: hand_pose has shape \(2, 48\), expected \[B, 45\]"):
        clamp_pose(torch.zeros(2, 48))
    with pytest.raises(HandModelError, match=r"joint_frames: joints has shape \(15, 3\)"):
        joint_frames(np.zeros((15, 3)), "right")
    with pytest.raises(HandModelError, match="joint_frames: side 'both'"):
        joint_frames(np.zeros((16, 3)), "both")
