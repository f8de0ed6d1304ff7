"""Objects of the synthetic captures: exact signed distance, mesh and texture.

Each shape lives in its own canonical frame (metres, z up, centred at the
origin). The signed distance is analytic and exact (positive outside), so
ground-truth hand-object distances and the soft-tissue projection do not
depend on a tessellation. The mesh, used for rendering and exported as the
ground-truth object mesh, has its vertices on the analytic surface and its
faces within `mesh_tolerance` of it: inside it for the convex shapes
(inscribed), on both sides for the torus handle, whose saddle-shaped inner
side puts flat triangles slightly outside.

The mug is the union of an exact cylinder and an exact torus. The minimum of
two exact distances is the exact distance to the union for points outside
it, which is where every ground-truth distance is taken (the soft tissue
puts every hand vertex on or outside the surface).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from dytact_core.errors import ConfigError

OBJECT_NAMES = ("sphere", "box", "cylinder", "mug")


def _safe_normalize(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = np.where(n > 1e-15, v / np.maximum(n, 1e-300), fallback)
    return out


# ---------------------------------------------------------------------------
# Exact signed distances and their unit gradients
# ---------------------------------------------------------------------------
def sphere_sdf(p: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """p : (N, 3) -> distance (N,), unit gradient (N, 3)."""
    r = np.linalg.norm(p, axis=1)
    grad = _safe_normalize(p, np.array([0.0, 0.0, 1.0]))
    return r - radius, grad


def box_sdf(p: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box with half extents `half` (3,). p : (N, 3)."""
    sign = np.where(p >= 0, 1.0, -1.0)
    q = np.abs(p) - half
    qpos = np.maximum(q, 0.0)
    outside = np.linalg.norm(qpos, axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    dist = outside + inside
    # Inside (or on a face) the nearest face is the axis with the largest q.
    axis = np.argmax(q, axis=1)
    g_in = np.zeros_like(p)
    g_in[np.arange(len(p)), axis] = 1.0
    g_out = _safe_normalize(qpos, g_in)
    grad = np.where((outside > 0)[:, None], g_out, g_in) * sign
    return dist, grad


def cylinder_sdf(p: np.ndarray, radius: float, half_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder around the z axis, z in [-half_height, half_height]. p : (N, 3)."""
    rho = np.hypot(p[:, 0], p[:, 1])
    radial = _safe_normalize(np.stack([p[:, 0], p[:, 1], np.zeros(len(p))], axis=1), np.array([1.0, 0.0, 0.0]))
    zsign = np.where(p[:, 2] >= 0, 1.0, -1.0)
    d = np.stack([rho - radius, np.abs(p[:, 2]) - half_height], axis=1)
    dpos = np.maximum(d, 0.0)
    outside = np.linalg.norm(dpos, axis=1)
    inside = np.minimum(d.max(axis=1), 0.0)
    dist = outside + inside
    g2_in = np.where((d[:, 0] >= d[:, 1])[:, None], [1.0, 0.0], [0.0, 1.0])
    g2_out = _safe_normalize(dpos, g2_in)
    g2 = np.where((outside > 0)[:, None], g2_out, g2_in)
    grad = radial * g2[:, :1] + np.array([0.0, 0.0, 1.0]) * (g2[:, 1:] * zsign[:, None])
    return dist, grad


def torus_sdf(p: np.ndarray, center: np.ndarray, major: float, minor: float) -> tuple[np.ndarray, np.ndarray]:
    """Torus whose core circle (radius `major`) lies in the x-z plane through `center`."""
    q = p - center
    in_plane = np.stack([q[:, 0], np.zeros(len(q)), q[:, 2]], axis=1)
    core = major * _safe_normalize(in_plane, np.array([1.0, 0.0, 0.0]))
    offset = q - core
    dist = np.linalg.norm(offset, axis=1) - minor
    return dist, _safe_normalize(offset, np.array([1.0, 0.0, 0.0]))


# ---------------------------------------------------------------------------
# Textures (functions of canonical position, so they move with the object)
# ---------------------------------------------------------------------------
def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1.0 - t[:, None]) + b * t[:, None]


def _shade_variation(p: np.ndarray) -> np.ndarray:
    """A gentle smooth brightness variation so flat cells still carry photometric gradients."""
    a = np.einsum("pi,i->p", p, np.array([61.0, -47.0, 83.0])) + 0.3
    b = np.einsum("pi,i->p", p, np.array([-29.0, 71.0, 37.0]))
    return 0.92 + 0.08 * np.sin(a) * np.cos(b)


def _sphere_albedo(p: np.ndarray) -> np.ndarray:
    lon = np.arctan2(p[:, 1], p[:, 0])
    lat = np.arcsin(np.clip(p[:, 2] / np.maximum(np.linalg.norm(p, axis=1), 1e-12), -1, 1))
    cell = (np.floor(lon / (np.pi / 6)) + np.floor(lat / (np.pi / 6))).astype(np.int64) % 2
    out = _mix(np.array([0.95, 0.55, 0.12]), np.array([0.15, 0.35, 0.85]), cell.astype(float))
    return out * _shade_variation(p)[:, None]


def _box_albedo(p: np.ndarray) -> np.ndarray:
    cell = np.floor(p / 0.015).astype(np.int64).sum(axis=1) % 2
    out = _mix(np.array([0.92, 0.92, 0.85]), np.array([0.1, 0.6, 0.3]), cell.astype(float))
    return out * _shade_variation(p)[:, None]


def _cylinder_albedo(p: np.ndarray) -> np.ndarray:
    ang = np.arctan2(p[:, 1], p[:, 0])
    cell = (np.floor(ang / (np.pi / 8)) + np.floor(p[:, 2] / 0.02)).astype(np.int64) % 2
    out = _mix(np.array([0.85, 0.15, 0.15]), np.array([0.95, 0.85, 0.25]), cell.astype(float))
    return out * _shade_variation(p)[:, None]


def _mug_albedo(body_radius: float, half_height: float) -> Callable[[np.ndarray], np.ndarray]:
    def albedo(p: np.ndarray) -> np.ndarray:
        rho = np.hypot(p[:, 0], p[:, 1])
        ang = np.arctan2(p[:, 1], p[:, 0])
        bands = (np.floor(p[:, 2] / 0.012) + np.floor(ang / (np.pi / 10))).astype(np.int64) % 2
        body = _mix(np.array([0.93, 0.93, 0.95]), np.array([0.2, 0.3, 0.75]), bands.astype(float))
        coffee = np.array([0.35, 0.2, 0.1])
        top = (p[:, 2] > half_height - 1e-6) & (rho < body_radius - 0.004)
        handle = rho > body_radius + 1e-6
        out = body.copy()
        out[top] = coffee
        out[handle] = np.array([0.2, 0.3, 0.75])
        return out * _shade_variation(p)[:, None]

    return albedo


# ---------------------------------------------------------------------------
# Shape type
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ObjectShape:
    """A rigid object: exact SDF, inscribed mesh and procedural texture.

    Attributes
    ----------
    name : one of OBJECT_NAMES
    vertices : (Vo, 3) float64 mesh vertices (canonical frame), on the exact surface
    faces : (Fo, 3) int64, outward-oriented
    half_height : half extent along z (the object rests on a table at z = half_height)
    grip_radius : horizontal extent used to place the hand before the grasp search
    mesh_tolerance : upper bound (metres) on |mesh distance - exact distance|
    inscribed : True when every face lies inside the exact surface (convex shapes)
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    half_height: float
    grip_radius: float
    mesh_tolerance: float
    inscribed: bool
    _sdf: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    _albedo: Callable[[np.ndarray], np.ndarray] = field(repr=False)

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact signed distance (positive outside) and its unit gradient.

        points : (N, 3) canonical coordinates -> (N,), (N, 3)
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return self._sdf(points)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) unsigned distance to the surface (exact outside the object)."""
        return np.abs(self.signed_distance(points)[0])

    def push_out(self, points: np.ndarray, iterations: int = 64) -> np.ndarray:
        """Move points inside the object onto its surface along the inward direction.

        For an exact SDF, p - sdf(p) grad(p) is the nearest surface point. The
        mug's union SDF is only a bound inside, so a projection can land in the
        other part; repeating converges (linearly, near the crease where the
        handle meets the body).

        points : (N, 3) canonical -> (N, 3); points outside are unchanged.
        """
        p = np.array(points, dtype=np.float64).reshape(-1, 3)
        for _ in range(iterations):
            d, g = self.signed_distance(p)
            inside = d < 0
            if not inside.any():
                break
            p[inside] -= d[inside, None] * g[inside]
        return p

    def albedo(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) float RGB in [0, 1] at canonical surface points (N, 3)."""
        return np.clip(self._albedo(np.asarray(points, dtype=np.float64).reshape(-1, 3)), 0.0, 1.0)

    def normal(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) outward unit normal at canonical surface points (the SDF gradient)."""
        return self.signed_distance(points)[1]


def make_object(name: str) -> ObjectShape:
    """Build one of the built-in objects ("sphere", "box", "cylinder", "mug")."""
    import trimesh

    if name == "sphere":
        r = 0.042
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=r)
        # Longest icosphere edge at level 4 subtends < 0.08 rad; sagitta r (1 - cos(a / 2)) plus margin.
        tol = r * (1 - np.cos(0.04)) * 1.5
        return ObjectShape(name, mesh.vertices.copy(), mesh.faces.astype(np.int64), r, r, tol, True,
                           lambda p: sphere_sdf(p, r), _sphere_albedo)
    if name == "box":
        half = np.array([0.028, 0.024, 0.045])
        mesh = trimesh.creation.box(extents=2 * half)
        # Planar faces are exact; the tolerance only absorbs rounding.
        return ObjectShape(name, mesh.vertices.copy(), mesh.faces.astype(np.int64), float(half[2]),
                           float(half[:2].max()), 1e-9, True, lambda p: box_sdf(p, half), _box_albedo)
    if name == "cylinder":
        r, h, sections = 0.03, 0.05, 96
        mesh = trimesh.creation.cylinder(radius=r, height=2 * h, sections=sections)
        tol = r * (1 - np.cos(np.pi / sections)) * 1.01
        return ObjectShape(name, mesh.vertices.copy(), mesh.faces.astype(np.int64), h, r, tol, True,
                           lambda p: cylinder_sdf(p, r, h), _cylinder_albedo)
    if name == "mug":
        r, h, sections = 0.037, 0.045, 96
        major, minor = 0.022, 0.0065
        center = np.array([r + 0.006, 0.0, 0.002])
        body = trimesh.creation.cylinder(radius=r, height=2 * h, sections=sections)
        rot = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
        rot[:3, 3] = center
        handle = trimesh.creation.torus(major, minor, major_sections=64, minor_sections=24, transform=rot)
        verts = np.concatenate([body.vertices, handle.vertices])
        faces = np.concatenate([body.faces, handle.faces + len(body.vertices)]).astype(np.int64)
        tol = max(r * (1 - np.cos(np.pi / sections)),
                  (major + minor) * (1 - np.cos(np.pi / 64)) + minor * (1 - np.cos(np.pi / 24))) * 1.01

        def mug_sdf(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            d0, g0 = cylinder_sdf(p, r, h)
            d1, g1 = torus_sdf(p, center, major, minor)
            pick = d1 < d0
            return np.where(pick, d1, d0), np.where(pick[:, None], g1, g0)

        return ObjectShape(name, verts, faces, h, r, tol, False, mug_sdf, _mug_albedo(r, h))
    raise ConfigError(f"synth: field 'object' is {name!r}, expected one of {OBJECT_NAMES}")


def sample_surface(shape: ObjectShape, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples of the object mesh.

    Returns
    -------
    points : (count, 3) canonical coordinates
    normals : (count, 3) outward unit normals (exact SDF gradient)
    """
    tri = shape.vertices[shape.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(area), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return pts, shape.normal(pts)
