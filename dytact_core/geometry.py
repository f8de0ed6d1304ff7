"""Exact point-to-mesh distances, for contact thresholds.

Contacts only care about distances below tau, so `mesh_distance_within`
looks at the triangles that can be that close (a KD-tree over triangle
centroids, radius tau plus the largest circumradius) and computes exact
point-triangle distances for those alone. It is exact wherever the distance
is below `max_distance` and reports `inf` elsewhere.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from dytact_core.errors import ConfigError


def closest_point_on_triangles(
    points: np.ndarray,  # (P, 3)
    a: np.ndarray,  # (P, 3) triangle corners, one triangle per point
    b: np.ndarray,
    c: np.ndarray,
) -> np.ndarray:  # (P, 3)
    """Closest point of each triangle (a, b, c) to its point, by Voronoi regions.

    The region tests follow Ericson, Real-Time Collision Detection, 5.1.5,
    vectorised: every point is classified into one of the three vertex, three
    edge or the face regions. Degenerate triangles fall into an edge or
    vertex region.
    """
    ab, ac, ap = b - a, c - a, points - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = points - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = points - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        out = a + ab * v[:, None] + ac * w[:, None]  # face region
        # Edge regions (checked after the face so they override it).
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
        in_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out = np.where(in_bc[:, None], b + (c - b) * np.nan_to_num(t_bc)[:, None], out)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        in_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out = np.where(in_ac[:, None], a + ac * np.nan_to_num(t_ac)[:, None], out)
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        in_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out = np.where(in_ab[:, None], a + ab * np.nan_to_num(t_ab)[:, None], out)
    # Vertex regions.
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


# Meshes with a triangle of larger circumradius (metres) are searched on a
# subdivision into edges of at most _INDEX_EDGE (the same surface).
_INDEX_CIRCUMRADIUS, _INDEX_EDGE = 0.005, 0.004


class MeshDistance:
    """Distances from query points to one triangle mesh, exact below `max_distance`.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    max_distance : distances at or above this are reported as inf
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, max_distance: float) -> None:
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ConfigError(f"MeshDistance: vertices must be (V, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ConfigError(f"MeshDistance: faces must be a non-empty (F, 3), got {self.faces.shape}")
        if not max_distance > 0:
            raise ConfigError(f"MeshDistance: max_distance must be positive, got {max_distance}")
        self.max_distance = float(max_distance)
        tri = self.vertices[self.faces]
        if np.linalg.norm(tri - tri.mean(axis=1)[:, None], axis=2).max() > _INDEX_CIRCUMRADIUS:
            # Long triangles (a fan-triangulated cap) would widen every query to the
            # longest one: index an exact subdivision of the same surface instead.
            self.vertices, self.faces = trimesh.remesh.subdivide_to_size(self.vertices, self.faces,
                                                                         max_edge=_INDEX_EDGE)
            tri = self.vertices[self.faces]
        self.centroids = tri.mean(axis=1)
        circum = np.linalg.norm(tri - self.centroids[:, None], axis=2).max()
        self.circumradius = float(circum)
        self.search_radius = self.max_distance + self.circumradius
        self.tree = cKDTree(self.centroids)

    def __call__(self, points: np.ndarray) -> np.ndarray:  # (P, 3) -> (P,)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dist = np.full(len(points), np.inf)
        if len(points) == 0:
            return dist
        # A centroid lies on the mesh, so the distance is at most the nearest
        # centroid's d_c; a triangle closer than that has its centroid within
        # d_c + its circumradius. Near the surface this radius is far smaller.
        d_c, _ = self.tree.query(points, distance_upper_bound=self.max_distance)
        radius = np.minimum(d_c, self.max_distance) + self.circumradius + 1e-12
        near = self.tree.query_ball_point(points, radius)
        counts = np.fromiter((len(n) for n in near), dtype=np.int64, count=len(points))
        if counts.sum() == 0:
            return dist
        pid = np.repeat(np.arange(len(points)), counts)
        fid = np.concatenate([np.asarray(n, dtype=np.int64) for n in near if n])
        tri = self.vertices[self.faces[fid]]
        closest = closest_point_on_triangles(points[pid], tri[:, 0], tri[:, 1], tri[:, 2])
        d = np.linalg.norm(points[pid] - closest, axis=1)
        np.minimum.at(dist, pid, d)
        dist[dist >= self.max_distance] = np.inf
        return dist
