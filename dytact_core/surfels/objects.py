"""Object surfels: 2DGS surfels in the object's canonical frame with a pose per frame.

World attributes at frame j, with pose P_j = (q_j, t_j) object -> world:
means R(q_j) x + t_j, rotations q_j * r, scales exp(s).

Parameters that the density strategy resizes sit in ``params`` (an
``nn.ParameterDict``, gsplat style):

=========  ======  ==========================================
key        shape   meaning
=========  ======  ==========================================
means      [N, 3]  canonical position (metres)
quats      [N, 4]  canonical rotation, wxyz, unnormalised
scales     [N, 2]  log-scales of the two tangent axes (metres)
opacities  [N]     opacity logit
colors     [N, 3]  RGB logit
=========  ======  ==========================================

The per-frame pose is held apart (``pose_quats`` [T, 4], ``pose_trans``
[T, 3]) because it is per frame, not per surfel.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor, nn

from dytact_core.errors import CaptureError, ConfigError
from dytact_core.surfels.rotations import matrix_to_quat, normalize_quat, quat_multiply, quat_to_matrix

_NORMAL_NEIGHBOURS = 8


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def init_surfel_geometry(
    points: np.ndarray,  # [M, 3]
    scale_neighbours: int = 3,
    normal_neighbours: int = _NORMAL_NEIGHBOURS,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial log-scales and orientations of surfels placed on `points`.

    Scale: log of the mean distance to the `scale_neighbours` nearest other
    points (both tangent axes). Orientation: PCA of the `normal_neighbours`
    nearest points (itself included): the surfel's tangent axes are the two
    leading principal directions and its normal the least one, so the surfel
    lies in the local surface. The normal's sign is arbitrary (2DGS surfels
    are two-sided).

    Returns
    -------
    log_scales : (M, 2) float64
    quats : (M, 4) float64 wxyz
    """
    m = points.shape[0]
    tree = cKDTree(points)
    dist, _ = tree.query(points, k=scale_neighbours + 1)
    mean_dist = np.maximum(dist[:, 1:].mean(axis=1), 1e-7)
    log_scales = np.repeat(np.log(mean_dist)[:, None], 2, axis=1)
    k = min(normal_neighbours, m)
    _, idx = tree.query(points, k=k)
    nbrs = points[idx.reshape(m, k)]
    centred = nbrs - nbrs.mean(axis=1, keepdims=True)
    cov = np.einsum("mki,mkj->mij", centred, centred)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues: column 0 is the normal
    rot = np.stack([vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]], axis=-1)
    flip = np.linalg.det(rot) < 0
    rot[flip, :, 2] *= -1.0
    quats = matrix_to_quat(torch.from_numpy(rot)).numpy()
    return log_scales, quats


class ObjectSurfels(nn.Module):
    """One rigid object's surfels and its pose in every frame.

    Build with :meth:`from_points`. ``world(frame)`` gives the surfels in the
    world at that frame.
    """

    def __init__(
        self,
        means: Tensor,  # [N, 3]
        quats: Tensor,  # [N, 4]
        log_scales: Tensor,  # [N, 2]
        colors: Tensor,  # [N, 3] in [0, 1]
        num_frames: int,
        init_opacity: float = 0.1,
        pose_quats: Tensor | None = None,  # [T, 4]
        pose_trans: Tensor | None = None,  # [T, 3]
        name: str = "object",
    ) -> None:
        super().__init__()
        n = means.shape[0]
        if means.shape != (n, 3) or quats.shape != (n, 4) or log_scales.shape != (n, 2) or colors.shape != (n, 3):
            raise ConfigError(
                f"ObjectSurfels {name!r}: expected means [N, 3], quats [N, 4], scales [N, 2], colors [N, 3], got "
                f"{tuple(means.shape)}, {tuple(quats.shape)}, {tuple(log_scales.shape)}, {tuple(colors.shape)}"
            )
        if num_frames < 1:
            raise ConfigError(f"ObjectSurfels {name!r}: field 'num_frames' must be >= 1, got {num_frames}")
        if not 0.0 < init_opacity < 1.0:
            raise ConfigError(f"ObjectSurfels {name!r}: field 'init_opacity' must be in (0, 1), got {init_opacity}")
        self.name = name
        rgb = colors.float().clamp(1e-3, 1 - 1e-3)
        self.params = nn.ParameterDict(
            {
                "means": nn.Parameter(means.float().clone()),
                "quats": nn.Parameter(quats.float().clone()),
                "scales": nn.Parameter(log_scales.float().clone()),
                "opacities": nn.Parameter(torch.full((n,), _logit(init_opacity))),
                "colors": nn.Parameter(torch.log(rgb / (1 - rgb))),
            }
        )
        if pose_quats is None:
            pose_quats = torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(num_frames, 1)
        if pose_trans is None:
            pose_trans = torch.zeros(num_frames, 3)
        if pose_quats.shape != (num_frames, 4) or pose_trans.shape != (num_frames, 3):
            raise ConfigError(
                f"ObjectSurfels {name!r}: expected pose_quats [{num_frames}, 4] and pose_trans [{num_frames}, 3], "
                f"got {tuple(pose_quats.shape)} and {tuple(pose_trans.shape)}"
            )
        self.pose_quats = nn.Parameter(pose_quats.float().clone())
        self.pose_trans = nn.Parameter(pose_trans.float().clone())

    @classmethod
    def from_points(
        cls,
        points: np.ndarray,  # [M, 3]
        colors: np.ndarray | None = None,  # [M, 3] uint8
        num_frames: int = 1,
        initial_pose: np.ndarray | None = None,  # [4, 4] or [T, 4, 4] object -> world
        init_opacity: float = 0.1,
        name: str = "object",
    ) -> "ObjectSurfels":
        """Surfels on an object point cloud given in the object's canonical frame.

        Colours default to mid grey. `initial_pose` (object -> world) sets
        every frame's pose (one matrix) or each frame's (T matrices).
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise CaptureError(f"ObjectSurfels {name!r}: field 'object_points' must be [M, 3], got {points.shape}")
        if points.shape[0] < 4:
            raise CaptureError(
                f"ObjectSurfels {name!r}: field 'object_points' has {points.shape[0]} points, "
                "need at least 4 (3 neighbours per point for the scale)"
            )
        if not np.all(np.isfinite(points)):
            raise CaptureError(f"ObjectSurfels {name!r}: field 'object_points' has non-finite values")
        if colors is None:
            rgb = np.full((points.shape[0], 3), 0.5)
        else:
            colors = np.asarray(colors)
            if colors.shape != points.shape:
                raise CaptureError(
                    f"ObjectSurfels {name!r}: field 'object_colors' has shape {colors.shape}, expected {points.shape}"
                )
            rgb = colors.astype(np.float64) / 255.0
        log_scales, quats = init_surfel_geometry(points)
        pose_q = pose_t = None
        if initial_pose is not None:
            pose = np.asarray(initial_pose, dtype=np.float64)
            if pose.shape == (4, 4):
                pose = np.repeat(pose[None], num_frames, axis=0)
            if pose.shape != (num_frames, 4, 4):
                raise CaptureError(
                    f"ObjectSurfels {name!r}: field 'initial_pose' has shape {pose.shape}, "
                    f"expected (4, 4) or ({num_frames}, 4, 4)"
                )
            pose_q = matrix_to_quat(torch.from_numpy(pose[:, :3, :3]))
            pose_t = torch.from_numpy(pose[:, :3, 3])
        return cls(
            torch.from_numpy(points), torch.from_numpy(quats), torch.from_numpy(log_scales), torch.from_numpy(rgb),
            num_frames=num_frames, init_opacity=init_opacity, pose_quats=pose_q, pose_trans=pose_t, name=name,
        )

    @property
    def num_surfels(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.pose_quats.shape[0])

    def _check_frame(self, frame: int) -> int:
        if not 0 <= int(frame) < self.num_frames:
            raise ConfigError(f"ObjectSurfels {self.name!r}: frame {frame} outside [0, {self.num_frames})")
        return int(frame)

    @torch.no_grad()
    def extend_frames(self, num_frames: int) -> None:
        """Grow the per-frame poses to `num_frames`; new frames start at the identity.

        The pose tensors are replaced by new parameters (rebuild their optimisers).
        """
        old = self.num_frames
        if num_frames < old:
            raise ConfigError(f"ObjectSurfels {self.name!r}: cannot shrink from {old} to {num_frames} frames")
        extra = num_frames - old
        q = torch.zeros(extra, 4, dtype=self.pose_quats.dtype, device=self.pose_quats.device)
        q[:, 0] = 1.0
        t = torch.zeros(extra, 3, dtype=self.pose_trans.dtype, device=self.pose_trans.device)
        self.pose_quats = nn.Parameter(torch.cat([self.pose_quats.detach(), q]))
        self.pose_trans = nn.Parameter(torch.cat([self.pose_trans.detach(), t]))

    @torch.no_grad()
    def init_pose_from_previous(self, frame: int) -> None:
        """Copy frame `frame - 1`'s pose into frame `frame` (a new frame starts where the last ended)."""
        j = self._check_frame(frame)
        if j == 0:
            raise ConfigError(f"ObjectSurfels {self.name!r}: frame 0 has no previous frame")
        self.pose_quats[j] = self.pose_quats[j - 1]
        self.pose_trans[j] = self.pose_trans[j - 1]

    def pose_matrix(self, frame: int) -> Tensor:  # [4, 4]
        """Object -> world matrix of `frame`."""
        j = self._check_frame(frame)
        m = torch.eye(4, dtype=self.pose_trans.dtype, device=self.pose_trans.device)
        m[:3, :3] = quat_to_matrix(self.pose_quats[j])
        m[:3, 3] = self.pose_trans[j]
        return m

    def world(self, frame: int) -> tuple[Tensor, Tensor, Tensor]:
        """World means (N, 3), unit quats (N, 4) and scales (N, 2) at `frame`.

        Differentiable in the canonical parameters and in the frame's pose.
        """
        j = self._check_frame(frame)
        q = normalize_quat(self.pose_quats[j])
        rot = quat_to_matrix(q)
        means = self.params["means"] @ rot.T + self.pose_trans[j]
        quats = normalize_quat(quat_multiply(q.expand(self.num_surfels, 4), normalize_quat(self.params["quats"])))
        return means, quats, torch.exp(self.params["scales"])

    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.params["opacities"])

    def colors(self) -> Tensor:  # [N, 3]
        return torch.sigmoid(self.params["colors"])
