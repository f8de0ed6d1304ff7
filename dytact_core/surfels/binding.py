"""Hand surfels bound to mesh faces (GaussianAvatars binding, 2DGS primitive).

Each face of the posed hand mesh carries a local frame: origin T at the
centroid, rotation R = [e | n x e | n] (columns) with e the unit first edge
and n the unit face normal, and an isotropic scale k = (|v1 - v0| +
|(n x e).(v2 - v0)|) / 2, the mean of the first edge length and the
triangle's height over it. A surfel with local position x, local rotation r
and local log-scales s sits in the world at

    x' = k R x + T,    r' = R r,    s' = k exp(s).

Local positions are therefore in triangle-normalized units, which the
rigging regularizers of :mod:`dytact_core.losses` bound.

Parameters live in an ``nn.ParameterDict`` (gsplat style) so the density
strategies can resize them together with the optimizer state:

============  ========  =====================================================
key           shape     meaning
============  ========  =====================================================
means         [N, 3]    local position x (triangle-normalized units)
quats         [N, 4]    local rotation r, wxyz, unnormalised
scales        [N, 2]    local log-scales s of the two tangent axes
opacities     [N]       opacity logit (sigmoid gives the opacity)
colors        [N, 3]    RGB logit (sigmoid gives RGB in [0, 1])
face_ids      [N]       parent face, long, ``requires_grad=False``
============  ========  =====================================================

Colour is plain RGB through a sigmoid rather than SH degree 0: the captures
are lit statically and view-dependent colour would only add parameters.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dytact_core.errors import ConfigError, HandModelError
from dytact_core.surfels.rotations import matrix_to_quat, normalize_quat, quat_multiply

_EPS = 1e-12


def face_frames(
    vertices: Tensor,  # [V, 3] or [B, V, 3]
    faces: Tensor,  # [F, 3] long
) -> tuple[Tensor, Tensor, Tensor]:
    """Local frames of the mesh faces.

    Parameters
    ----------
    vertices : (V, 3) or (B, V, 3) float
    faces : (F, 3) long

    Returns
    -------
    origin : (..., F, 3) face centroids T
    rotation : (..., F, 3, 3) columns [e, n x e, n]
    scale : (..., F) k = (|v1 - v0| + |(n x e) . (v2 - v0)|) / 2
    """
    if vertices.ndim not in (2, 3) or vertices.shape[-1] != 3:
        raise HandModelError(f"face_frames: vertices must be [V, 3] or [B, V, 3], got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise HandModelError(f"face_frames: faces must be [F, 3], got {tuple(faces.shape)}")
    faces = faces.long()
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[-2]):
        raise HandModelError(
            f"face_frames: faces index range [{int(faces.min())}, {int(faces.max())}] "
            f"outside the {vertices.shape[-2]} vertices"
        )
    v0 = vertices[..., faces[:, 0], :]
    v1 = vertices[..., faces[:, 1], :]
    v2 = vertices[..., faces[:, 2], :]
    origin = (v0 + v1 + v2) / 3.0
    edge = v1 - v0
    edge_len = edge.norm(dim=-1)
    e = edge / edge_len.clamp_min(_EPS)[..., None]
    n = torch.linalg.cross(e, v2 - v0, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b = torch.linalg.cross(n, e, dim=-1)
    rotation = torch.stack([e, b, n], dim=-1)
    height = ((b * (v2 - v0)).sum(-1)).abs()
    scale = 0.5 * (edge_len + height)
    return origin, rotation, scale


def bind_to_world(
    origin: Tensor,  # [N, 3]
    rotation: Tensor,  # [N, 3, 3]
    scale: Tensor,  # [N]
    local_means: Tensor,  # [N, 3]
    local_quats: Tensor,  # [N, 4]
    local_log_scales: Tensor,  # [N, 2]
    rotation_quats: Tensor | None = None,  # [N, 4]
) -> tuple[Tensor, Tensor, Tensor]:
    """x' = k R x + T, r' = R r, s' = k exp(s), per surfel (frames already gathered by face).

    `rotation_quats` is R as a quaternion, when the caller already has it
    (converting once per face is cheaper than once per surfel).

    Returns means (N, 3), unit quats (N, 4) wxyz and scales (N, 2).
    """
    means = scale[:, None] * (rotation @ local_means[:, :, None])[:, :, 0] + origin
    if rotation_quats is None:
        rotation_quats = matrix_to_quat(rotation)
    quats = normalize_quat(quat_multiply(rotation_quats, normalize_quat(local_quats)))
    scales = scale[:, None] * torch.exp(local_log_scales)
    return means, quats, scales


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class HandSurfels(nn.Module):
    """One hand's surfel group, bound to the faces of its template mesh.

    Parameters
    ----------
    faces : (F, 3) long, the hand mesh faces (``HandModel.faces``)
    num_vertices : int, V of the mesh, to check the vertices passed to :meth:`world`
    per_face : surfels per face at initialisation (paper: k = 5)
    position_var : variance v of the local positions (paper: v = 0.5, so the
        standard deviation is sqrt(0.5)); the positions are drawn in the
        triangle's plane (local z = 0) since the paper samples "within each
        triangle's local coordinate system" and a 2D surfel starts on its face
    init_log_scale : initial local log-scale; log(0.5) makes a surfel span
        about half its triangle, so the k = 5 surfels of a face overlap it
    init_opacity : initial opacity (0.1 as in 2DGS)
    side : "left" or "right"
    generator : optional torch generator for reproducible initialisation
    """

    def __init__(
        self,
        faces: Tensor,  # [F, 3]
        num_vertices: int,
        per_face: int = 5,
        position_var: float = 0.5,
        init_log_scale: float = math.log(0.5),
        init_opacity: float = 0.1,
        side: str = "right",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
            raise HandModelError(f"HandSurfels: faces must be a non-empty [F, 3], got {tuple(faces.shape)}")
        if per_face < 1:
            raise ConfigError(f"HandSurfels: field 'per_face' must be >= 1, got {per_face}")
        if position_var < 0:
            raise ConfigError(f"HandSurfels: field 'position_var' must be >= 0, got {position_var}")
        if not 0.0 < init_opacity < 1.0:
            raise ConfigError(f"HandSurfels: field 'init_opacity' must be in (0, 1), got {init_opacity}")
        if side not in ("left", "right"):
            raise ConfigError(f"HandSurfels: field 'side' must be 'left' or 'right', got {side!r}")
        self.side = side
        self.num_vertices = int(num_vertices)
        self.register_buffer("faces", faces.long().clone())
        num_faces = faces.shape[0]
        n = num_faces * per_face
        face_ids = torch.arange(num_faces).repeat_interleave(per_face)
        means = torch.randn(n, 3, generator=generator) * math.sqrt(position_var)
        means[:, 2] = 0.0
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1.0
        self.params = nn.ParameterDict(
            {
                "means": nn.Parameter(means),
                "quats": nn.Parameter(quats),
                "scales": nn.Parameter(torch.full((n, 2), float(init_log_scale))),
                "opacities": nn.Parameter(torch.full((n,), _logit(init_opacity))),
                "colors": nn.Parameter(torch.zeros(n, 3)),
                "face_ids": nn.Parameter(face_ids, requires_grad=False),
            }
        )

    @property
    def num_surfels(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def world(self, vertices: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # [V, 3]
        """World means (N, 3), unit quats (N, 4) and scales (N, 2) for posed `vertices` (V, 3).

        Differentiable in the local parameters and in `vertices`.
        """
        if vertices.shape != (self.num_vertices, 3):
            raise HandModelError(
                f"HandSurfels.world: vertices must be [{self.num_vertices}, 3], got {tuple(vertices.shape)}"
            )
        origin, rotation, scale = face_frames(vertices, self.faces)
        face_quats = matrix_to_quat(rotation)
        fid = self.params["face_ids"]
        return bind_to_world(
            origin[fid], rotation[fid], scale[fid],
            self.params["means"], self.params["quats"], self.params["scales"], face_quats[fid],
        )

    def face_scales(self, vertices: Tensor) -> Tensor:  # [V, 3] -> [N]
        """k of each surfel's parent face, to express world sizes in local units."""
        return face_frames(vertices, self.faces)[2][self.params["face_ids"]]

    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.params["opacities"])

    def colors(self) -> Tensor:  # [N, 3]
        return torch.sigmoid(self.params["colors"])
