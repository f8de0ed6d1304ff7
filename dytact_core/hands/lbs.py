"""Linear blend skinning as in MANO/SMPL, batched and differentiable (torch).

The model is the one of Loper et al. (SMPL) and Romero et al. (MANO):

    v_shaped = T + S . beta                       (shape blend shapes)
    J        = J_reg . v_shaped                   (rest joints, [B, 16, 3])
    v_posed  = v_shaped + P . vec(R_k - I), k>=1  (pose correctives)
    G_k      = G_parent(k) . [R_k | J_k - J_parent(k)]   (chain down the tree)
    A_k      = G_k . [I | -J_k]                   (remove the rest-pose joint)
    v        = sum_k w_k A_k v_posed + transl

The root transform is [R_0 | J_0], so the global rotation pivots about the
wrist joint J_0(beta), not about the origin.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

# Below this squared angle the Rodrigues coefficients use their Taylor series:
# sin(t)/t and (1-cos t)/t^2 lose all precision near zero in float32 and their
# naive gradients are 0/0.
_SMALL_ANGLE_SQ = 1e-6


def batch_rodrigues(
    rot_vecs: Tensor,  # [N, 3]
) -> Tensor:  # [N, 3, 3]
    """Rotation matrices from axis-angle vectors.

    R = I + a K + b K^2 with K = [r]_x, a = sin(t)/t, b = (1 - cos t)/t^2 and
    t = |r|. Exact at t = 0 (R = I) with finite gradients there.

    Parameters
    ----------
    rot_vecs : (N, 3) float tensor
        Axis-angle vectors (axis times angle in radians).

    Returns
    -------
    rotations : (N, 3, 3) float tensor
    """
    theta_sq = (rot_vecs * rot_vecs).sum(dim=-1)  # [N]
    small = theta_sq < _SMALL_ANGLE_SQ
    # Evaluate the closed forms only where they are well conditioned; the
    # placeholder 1.0 keeps the unused branch (and its gradient) finite.
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    safe_theta = torch.sqrt(safe_sq)
    a_exact = torch.sin(safe_theta) / safe_theta
    b_exact = (1.0 - torch.cos(safe_theta)) / safe_sq
    a_taylor = 1.0 - theta_sq / 6.0 + theta_sq * theta_sq / 120.0
    b_taylor = 0.5 - theta_sq / 24.0 + theta_sq * theta_sq / 720.0
    a = torch.where(small, a_taylor, a_exact)[:, None, None]
    b = torch.where(small, b_taylor, b_exact)[:, None, None]

    rx, ry, rz = rot_vecs.unbind(dim=-1)
    zeros = torch.zeros_like(rx)
    skew = torch.stack(
        [zeros, -rz, ry, rz, zeros, -rx, -ry, rx, zeros], dim=-1
    ).view(-1, 3, 3)
    eye = torch.eye(3, dtype=rot_vecs.dtype, device=rot_vecs.device)
    return eye + a * skew + b * torch.bmm(skew, skew)


def blend_shapes(
    betas: Tensor,  # [B, K]
    shapedirs: Tensor,  # [V, 3, K]
) -> Tensor:  # [B, V, 3]
    """Per-vertex displacement S . beta."""
    num_v = shapedirs.shape[0]
    return (betas @ shapedirs.reshape(num_v * 3, -1).T).view(-1, num_v, 3)


def vertices2joints(
    J_regressor: Tensor,  # [J, V]
    vertices: Tensor,  # [B, V, 3]
) -> Tensor:  # [B, J, 3]
    """Joints regressed from vertices: J = J_reg . v."""
    return torch.matmul(J_regressor, vertices)


def batch_rigid_transform(
    rot_mats: Tensor,  # [B, J, 3, 3]
    joints: Tensor,  # [B, J, 3]
    parents: Sequence[int],
) -> tuple[Tensor, Tensor]:
    """Chain the per-joint rotations down the kinematic tree.

    Parameters
    ----------
    rot_mats : (B, J, 3, 3) local rotation of each joint.
    joints : (B, J, 3) rest-pose joint locations.
    parents : (J,) parent index per joint, -1 for the root; parents precede
        their children.

    Returns
    -------
    posed_joints : (B, J, 3) joint locations after posing.
    rel_transforms : (B, J, 4, 4) world transforms with the rest-pose joint
        removed, i.e. the transform that maps a rest-pose point skinned
        rigidly to joint k onto its posed location.
    """
    batch, num_joints = joints.shape[:2]
    rel_joints = joints.clone()
    parent_idx = torch.as_tensor(list(parents[1:]), device=joints.device)
    rel_joints[:, 1:] = joints[:, 1:] - joints[:, parent_idx]

    local = torch.zeros(batch, num_joints, 4, 4, dtype=joints.dtype, device=joints.device)
    local[:, :, :3, :3] = rot_mats
    local[:, :, :3, 3] = rel_joints
    local[:, :, 3, 3] = 1.0

    chain = [local[:, 0]]
    for k in range(1, num_joints):
        chain.append(chain[parents[k]] @ local[:, k])
    world = torch.stack(chain, dim=1)  # [B, J, 4, 4]

    posed_joints = world[:, :, :3, 3]
    # A_k = G_k [I | -J_k]: subtract the rotated rest joint from the translation.
    rotated_rest = torch.einsum("bjrc,bjc->bjr", world[:, :, :3, :3], joints)
    rel_transforms = world.clone()
    rel_transforms[:, :, :3, 3] = world[:, :, :3, 3] - rotated_rest
    return posed_joints, rel_transforms


def lbs(
    betas: Tensor,  # [B, K]
    full_pose: Tensor,  # [B, J, 3] axis-angle, joint 0 is the global rotation
    v_template: Tensor,  # [V, 3]
    shapedirs: Tensor,  # [V, 3, K]
    posedirs: Tensor,  # [V, 3, 9 (J-1)]
    J_regressor: Tensor,  # [J, V]
    parents: Sequence[int],
    weights: Tensor,  # [V, J]
) -> tuple[Tensor, Tensor]:
    """MANO/SMPL linear blend skinning without translation.

    Parameters
    ----------
    betas : (B, K) shape coefficients.
    full_pose : (B, J, 3) axis-angle rotations; index 0 rotates about J_0.
    v_template : (V, 3) rest template.
    shapedirs : (V, 3, K) shape blend shapes.
    posedirs : (V, 3, 9 (J-1)) pose correctives, in the layout of the MANO
        pickle: the last axis runs over joints 1..J-1 and, within a joint,
        over the row-major entries of R_k - I.
    J_regressor : (J, V) joint regressor (dense).
    parents : (J,) kinematic tree, -1 for the root.
    weights : (V, J) skinning weights, rows sum to one.

    Returns
    -------
    vertices : (B, V, 3) posed vertices.
    joints : (B, J, 3) posed joints.
    """
    batch, num_joints = full_pose.shape[:2]
    v_shaped = v_template.unsqueeze(0) + blend_shapes(betas, shapedirs)  # [B, V, 3]
    rest_joints = vertices2joints(J_regressor, v_shaped)  # [B, J, 3]

    rot_mats = batch_rodrigues(full_pose.reshape(-1, 3)).view(batch, num_joints, 3, 3)
    eye = torch.eye(3, dtype=rot_mats.dtype, device=rot_mats.device)
    pose_feature = (rot_mats[:, 1:] - eye).reshape(batch, -1)  # [B, 9 (J-1)]
    num_v = v_template.shape[0]
    v_posed = v_shaped + (pose_feature @ posedirs.reshape(num_v * 3, -1).T).view(batch, num_v, 3)

    posed_joints, rel_transforms = batch_rigid_transform(rot_mats, rest_joints, parents)
    blended = torch.matmul(weights, rel_transforms.reshape(batch, num_joints, 16)).view(batch, num_v, 4, 4)
    vertices = torch.matmul(blended[:, :, :3, :3], v_posed.unsqueeze(-1)).squeeze(-1) + blended[:, :, :3, 3]
    return vertices, posed_joints
