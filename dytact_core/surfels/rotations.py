"""Quaternion helpers shared by the surfel groups (wxyz, Hamilton convention).

A quaternion q = (w, x, y, z) rotates a vector v as q v q^*; its matrix has
the rotated basis vectors as columns, as in gsplat's ``quat_to_rotmat``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from dytact_core.errors import ConfigError


def _check_last(t: Tensor, size: int, name: str) -> None:
    if t.shape[-1] != size:
        raise ConfigError(f"{name}: expected last dimension {size}, got shape {tuple(t.shape)}")


def normalize_quat(q: Tensor) -> Tensor:  # [..., 4]
    """Unit quaternions; the zero quaternion is left near zero instead of producing NaN."""
    _check_last(q, 4, "normalize_quat")
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def quat_to_matrix(q: Tensor) -> Tensor:  # [..., 4] -> [..., 3, 3]
    """Rotation matrices of (not necessarily unit) wxyz quaternions; normalises first."""
    w, x, y, z = normalize_quat(q).unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Tensor) -> Tensor:  # [..., 3, 3] -> [..., 4]
    """wxyz unit quaternions with w >= 0 of rotation matrices.

    Uses the branch-free form from the largest of the four candidate
    denominators, so it is differentiable and stable for every rotation
    (including 180 degree turns, where the trace branch alone divides by zero).
    """
    if m.shape[-2:] != (3, 3):
        raise ConfigError(f"matrix_to_quat: expected [..., 3, 3], got shape {tuple(m.shape)}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z; the largest one gives the best-conditioned division.
    sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    root = torch.sqrt(sq.clamp_min(1e-12))  # 2 |q_i|
    cands = torch.stack(
        [
            torch.stack([root[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, root[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, root[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, root[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    ) / (2.0 * root[..., :, None])
    best = sq.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = normalize_quat(q)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:  # [..., 4], [..., 4] -> [..., 4]
    """Hamilton product a * b (apply b first, then a)."""
    _check_last(a, 4, "quat_multiply(a)")
    _check_last(b, 4, "quat_multiply(b)")
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def surfel_normals(quats: Tensor) -> Tensor:  # [N, 4] -> [N, 3]
    """The surfel normal, the third column of its rotation (2DGS convention)."""
    return quat_to_matrix(quats)[..., :, 2]
