"""Hand-object contacts from surfels (DyTact section 3.4, MANUS).

Per frame, every hand readout point gets a distance d to the object and a
contact value c = 1 - min(d, tau) / tau (tau = 4 mm); a point is in contact
when d < tau. The paper reads d between hand and object surfel centres;
the library's default (see FitConfig.readout and hand_readout) reads it
from six samples per face of the corrected hand mesh (:func:`face_samples`)
to the nearest object surfel's disk (:func:`surface_distance_kdtree`). The
nearest-neighbour search is a KD-tree (:func:`nearest_kdtree`) with an exact
chunked brute-force twin (:func:`nearest_bruteforce`) that the tests compare
it to.

Accumulated contact attaches the per-frame values to the canonical hand
through the binding: a readout point (a surfel or a mesh sample) belongs to
one face, and a face to its three template vertices. Per frame, with
`reduce="mean"` (default), a face's value is the mean c of its points and a
vertex's value the mean c of the points of all faces around it (each point
counts once for each of its face's three vertices, normalised by how many
points touch the vertex);
`reduce="max"` takes the maximum instead. The mean keeps a vertex's value
close to the contact of the skin right at it; the max dilates contact by
one ring of faces. `reduce="corners"` is for the mesh readout's face samples
(:func:`face_samples`, corners first): a vertex takes the value of the
samples at its own position, so nothing is averaged across the skin around
it, which is how the ground truth is defined. Accumulated maps are the sums
of these over frames.

Arrays are numpy float64 (torch tensors are accepted and converted);
time stamps are integer nanoseconds.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from dytact_core.errors import ConfigError

DEFAULT_TAU = 0.004


def _np(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    return np.asarray(value)


def _points(value: Any, name: str) -> np.ndarray:
    arr = _np(value).astype(np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ConfigError(f"contact: {name} must be [P, 3], got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"contact: {name} has non-finite values")
    return arr


def _vector(value: Any, name: str, length: int, dtype: type) -> np.ndarray:
    arr = _np(value).astype(dtype)
    if arr.shape != (length,):
        raise ConfigError(f"contact: {name} must be [{length}], got {arr.shape}")
    return arr


def _check_tau(tau: float) -> float:
    if not tau > 0:
        raise ConfigError(f"contact: tau must be positive, got {tau}")
    return float(tau)


def nearest_kdtree(query: Any, reference: Any) -> tuple[np.ndarray, np.ndarray]:
    """Nearest `reference` point of every `query` point by a KD-tree.

    Parameters
    ----------
    query : (P, 3) float
    reference : (M, 3) float

    Returns
    -------
    distance : (P,) float64, inf when M = 0
    index : (P,) int64 into `reference`, -1 when M = 0
    """
    q, r = _points(query, "query"), _points(reference, "reference")
    if r.shape[0] == 0 or q.shape[0] == 0:
        return np.full(q.shape[0], np.inf), np.full(q.shape[0], -1, dtype=np.int64)
    dist, idx = cKDTree(r).query(q, k=1)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


def nearest_bruteforce(query: Any, reference: Any, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Exact twin of :func:`nearest_kdtree`: float64 pairwise distances, `chunk` queries at a time.

    Uses torch.cdist without the matrix-product shortcut, which would lose
    precision for nearby points. Ties go to the lowest reference index.
    """
    q, r = _points(query, "query"), _points(reference, "reference")
    if chunk < 1:
        raise ConfigError(f"nearest_bruteforce: chunk must be >= 1, got {chunk}")
    if r.shape[0] == 0 or q.shape[0] == 0:
        return np.full(q.shape[0], np.inf), np.full(q.shape[0], -1, dtype=np.int64)
    qt, rt = torch.from_numpy(q), torch.from_numpy(r)
    dists, idxs = [], []
    for start in range(0, q.shape[0], chunk):
        d = torch.cdist(qt[start:start + chunk], rt, compute_mode="donot_use_mm_for_euclid_dist")
        best = d.min(dim=1)
        dists.append(best.values)
        idxs.append(best.indices)
    return torch.cat(dists).numpy(), torch.cat(idxs).numpy().astype(np.int64)


def _surface_check(query: Any, centres: Any, normals: Any, radii: Any) -> tuple[np.ndarray, ...]:
    q, c, n = _points(query, "query"), _points(centres, "centres"), _points(normals, "normals")
    if n.shape != c.shape:
        raise ConfigError(f"contact: normals must match centres {c.shape}, got {n.shape}")
    r = _vector(radii, "radii", c.shape[0], np.float64)
    if np.any(~np.isfinite(r)) or np.any(r < 0):
        raise ConfigError("contact: radii must be finite and >= 0")
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return q, c, n, r


def _disk_distance(offset: np.ndarray, normal: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Distance from points at `offset` (..., 3) from disk centres to disks of `radius` (...)."""
    along = np.einsum("...i,...i->...", offset, normal)
    across = np.sqrt(np.maximum(np.einsum("...i,...i->...", offset, offset) - along**2, 0.0))
    return np.sqrt(along**2 + np.maximum(across - radius, 0.0) ** 2)


def surface_distance_kdtree(query: Any, centres: Any, normals: Any, radii: Any, k: int = 8) -> np.ndarray:
    """Distance of every `query` point to the surface a set of surfels renders.

    Each surfel counts as a flat disk: its centre, unit normal and radius
    (for example one standard deviation of the 2D Gaussian). A point's
    distance is the smallest distance to the disks of its `k` nearest
    centres; a point on a surface covered by the disks is at 0 even midway
    between their centres, where the distance to the nearest centre is half
    their spacing. Exact as long as a nearer disk's centre is among the k
    nearest centres (always when the disks are small next to their spacing).

    Parameters
    ----------
    query : (P, 3) float; centres, normals : (M, 3); radii : (M,) metres
    k : centres examined per query point

    Returns
    -------
    distance : (P,) float64, inf when M = 0
    """
    q, c, n, r = _surface_check(query, centres, normals, radii)
    if k < 1:
        raise ConfigError(f"surface_distance_kdtree: k must be >= 1, got {k}")
    if c.shape[0] == 0 or q.shape[0] == 0:
        return np.full(q.shape[0], np.inf)
    k = min(k, c.shape[0])
    _, idx = cKDTree(c).query(q, k=k)
    idx = np.asarray(idx).reshape(q.shape[0], k)
    return _disk_distance(q[:, None, :] - c[idx], n[idx], r[idx]).min(axis=1)


def surface_distance_bruteforce(query: Any, centres: Any, normals: Any, radii: Any, chunk: int = 512) -> np.ndarray:
    """Twin of :func:`surface_distance_kdtree` over every disk (no k limit), `chunk` queries at a time."""
    q, c, n, r = _surface_check(query, centres, normals, radii)
    if c.shape[0] == 0 or q.shape[0] == 0:
        return np.full(q.shape[0], np.inf)
    out = [_disk_distance(q[a:a + chunk, None, :] - c[None], n[None], r[None]).min(axis=1)
           for a in range(0, q.shape[0], chunk)]
    return np.concatenate(out)


def contact_values(distance: np.ndarray, tau: float = DEFAULT_TAU) -> np.ndarray:  # [P] -> [P]
    """c = 1 - min(d, tau) / tau: 1 at touching, 0 at tau and beyond (and for d = inf)."""
    tau = _check_tau(tau)
    return 1.0 - np.minimum(np.asarray(distance, dtype=np.float64), tau) / tau


@dataclass(frozen=True)
class InstantContact:
    """The hand's readout points in contact (d < tau) at one frame: hand surfels,
    or samples of the fitted hand mesh (six per face), by FitConfig.hand_readout.

    Attributes
    ----------
    positions : (P, 3) float64 world positions of the contact points
    normals : (P, 3) float64 their unit normals
    distance : (P,) float64 distance to the object surfels (disks or centres), metres
    value : (P,) float64 contact value c in (0, 1]
    side : "left" or "right"
    face_id : (P,) int64 template face of each point
    stamp_ns : int time stamp, nanoseconds
    surfel_index : (P,) int64 index of each point among the hand's readout points
    """

    positions: np.ndarray
    normals: np.ndarray
    distance: np.ndarray
    value: np.ndarray
    side: str
    face_id: np.ndarray
    stamp_ns: int
    surfel_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.distance.shape[0])

    def to_dict(self) -> dict:
        return {
            "side": self.side,
            "stamp_ns": int(self.stamp_ns),
            "positions": self.positions.tolist(),
            "normals": self.normals.tolist(),
            "distance": self.distance.tolist(),
            "value": self.value.tolist(),
            "face_id": self.face_id.tolist(),
            "surfel_index": self.surfel_index.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "InstantContact":
        missing = [k for k in ("side", "stamp_ns", "positions", "normals", "distance", "value", "face_id") if k not in d]
        if missing:
            raise ConfigError(f"InstantContact.from_dict: missing field(s) {missing}")
        return cls(
            positions=np.asarray(d["positions"], dtype=np.float64).reshape(-1, 3),
            normals=np.asarray(d["normals"], dtype=np.float64).reshape(-1, 3),
            distance=np.asarray(d["distance"], dtype=np.float64),
            value=np.asarray(d["value"], dtype=np.float64),
            side=str(d["side"]),
            face_id=np.asarray(d["face_id"], dtype=np.int64),
            stamp_ns=int(d["stamp_ns"]),
            surfel_index=np.asarray(d.get("surfel_index", []), dtype=np.int64),
        )


def instant_contacts(
    hand_means: Any,  # [N, 3]
    hand_normals: Any,  # [N, 3]
    face_ids: Any,  # [N]
    object_means: Any,  # [M, 3], all objects together
    side: str,
    stamp_ns: int,
    tau: float = DEFAULT_TAU,
    method: str = "kdtree",
    object_normals: Any = None,  # [M, 3]
    object_radii: Any = None,  # [M]
    offset: float = 0.0,
) -> tuple[InstantContact, np.ndarray]:
    """This frame's contacts of one hand, and every surfel's contact value.

    With `object_normals` and `object_radii`, d is the distance to the object
    surfels' disks (:func:`surface_distance_kdtree`), else to their centres;
    `offset` (metres, >= 0) is taken off it (not below 0).

    Returns
    -------
    contact : InstantContact with the surfels whose d < tau
    values : (N,) float64 c of every hand surfel (0 where not in contact),
        what :meth:`ContactAccumulator.add` takes
    """
    tau = _check_tau(tau)
    if side not in ("left", "right"):
        raise ConfigError(f"instant_contacts: side must be 'left' or 'right', got {side!r}")
    means = _points(hand_means, "hand_means")
    n = means.shape[0]
    normals = _points(hand_normals, "hand_normals")
    if normals.shape[0] != n:
        raise ConfigError(f"instant_contacts: hand_normals has {normals.shape[0]} rows, hand_means has {n}")
    faces = _vector(face_ids, "face_ids", n, np.int64)
    search = {"kdtree": nearest_kdtree, "bruteforce": nearest_bruteforce}
    if method not in search:
        raise ConfigError(f"instant_contacts: method must be one of {sorted(search)}, got {method!r}")
    if (object_normals is None) != (object_radii is None):
        raise ConfigError("instant_contacts: give both object_normals and object_radii, or neither")
    if object_normals is None:
        distance, _ = search[method](means, object_means)
    elif method == "kdtree":
        distance = surface_distance_kdtree(means, object_means, object_normals, object_radii)
    else:
        distance = surface_distance_bruteforce(means, object_means, object_normals, object_radii)
    if not 0.0 <= offset < float("inf"):
        raise ConfigError(f"instant_contacts: offset must be finite and >= 0, got {offset}")
    if offset:
        distance = np.maximum(distance - offset, 0.0)
    values = contact_values(distance, tau)
    sel = np.nonzero(distance < tau)[0]
    contact = InstantContact(
        positions=means[sel], normals=normals[sel], distance=distance[sel], value=values[sel],
        side=side, face_id=faces[sel], stamp_ns=int(stamp_ns), surfel_index=sel.astype(np.int64),
    )
    return contact, values


# A mesh is read at each face's corners and edge midpoints (the once-subdivided mesh).
FACE_SAMPLES = 6


def face_samples(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Readout points of a mesh (V, 3) with faces (F, 3), float64: positions (6F, 3), each
    face's corners then its edge midpoints; their unit face normals (6F, 3); face ids (6F,)."""
    tri = _np(vertices).astype(np.float64)[_np(faces).astype(np.int64)]  # [F, 3, 3]
    pts = np.concatenate([tri, 0.5 * (tri + tri[:, [1, 2, 0]])], axis=1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    fid = np.repeat(np.arange(len(tri)), FACE_SAMPLES)
    return pts.reshape(-1, 3), np.repeat(n, FACE_SAMPLES, axis=0), fid


def frame_maps(
    face_ids: Any,  # [N]
    values: Any,  # [N]
    faces: Any,  # [F, 3]
    num_vertices: int,
    reduce: str = "mean",
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's contact per face (F,) and per template vertex (V,) from surfel values (N,).

    Faces and vertices without surfels get 0. With `reduce="corners"` the
    points must be :func:`face_samples` of `faces` (N = 6F, in its order):
    faces take the mean of their six samples, vertices the value at their
    corner samples (all of a vertex's corner samples lie at the vertex, so
    they agree; the maximum is taken).
    """
    faces = _np(faces).astype(np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ConfigError(f"frame_maps: faces must be [F, 3], got {faces.shape}")
    num_faces = faces.shape[0]
    fid = _np(face_ids).astype(np.int64).reshape(-1)
    n = fid.shape[0]
    val = _vector(values, "values", n, np.float64)
    if n and (fid.min() < 0 or fid.max() >= num_faces):
        raise ConfigError(f"frame_maps: face_ids range [{fid.min()}, {fid.max()}] outside {num_faces} faces")
    if reduce == "corners":
        return _corner_maps(fid, val, faces, num_vertices)
    vid = faces[fid].reshape(-1)  # [3N], each surfel once per vertex of its face
    vval = np.repeat(val, 3)
    if reduce == "mean":
        count_f = np.bincount(fid, minlength=num_faces)
        per_face = np.bincount(fid, weights=val, minlength=num_faces) / np.maximum(count_f, 1)
        count_v = np.bincount(vid, minlength=num_vertices)
        per_vertex = np.bincount(vid, weights=vval, minlength=num_vertices) / np.maximum(count_v, 1)
    elif reduce == "max":
        per_face = np.zeros(num_faces)
        np.maximum.at(per_face, fid, val)
        per_vertex = np.zeros(num_vertices)
        np.maximum.at(per_vertex, vid, vval)
    else:
        raise ConfigError(f"frame_maps: reduce must be one of {REDUCE_RULES}, got {reduce!r}")
    if per_vertex.shape[0] != num_vertices:
        raise ConfigError(f"frame_maps: faces reference vertex {per_vertex.shape[0] - 1}, num_vertices is {num_vertices}")
    return per_face, per_vertex


REDUCE_RULES = ("mean", "max", "corners")


def vertex_rule(vertex_values: str) -> str:
    """The :func:`frame_maps` rule of FitConfig.vertex_values: "corners" -> "corners", "faces" -> "mean"."""
    return "corners" if vertex_values == "corners" else "mean"


def _corner_maps(face_ids: np.ndarray, values: np.ndarray, faces: np.ndarray,
                 num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`frame_maps` with reduce="corners": values (6F,) of :func:`face_samples` of faces (F, 3)."""
    num_faces = faces.shape[0]
    if face_ids.shape[0] != FACE_SAMPLES * num_faces or np.any(face_ids != np.repeat(np.arange(num_faces),
                                                                                     FACE_SAMPLES)):
        raise ConfigError(f"frame_maps: reduce 'corners' needs the {FACE_SAMPLES} face samples of each of the "
                          f"{num_faces} faces in order, got {face_ids.shape[0]} points")
    if faces.size and faces.max() >= num_vertices:
        raise ConfigError(f"frame_maps: faces reference vertex {faces.max()}, num_vertices is {num_vertices}")
    per_sample = values.reshape(num_faces, FACE_SAMPLES)
    per_vertex = np.zeros(num_vertices)
    np.maximum.at(per_vertex, faces.reshape(-1), per_sample[:, :3].reshape(-1))
    return per_sample.mean(axis=1), per_vertex


@dataclass(frozen=True)
class AccumulatedContact:
    """One hand's contact summed over frames, on the canonical hand.

    Attributes
    ----------
    side : "left" or "right"
    per_face : (F,) float64 sum over frames of the face's contact value
    per_vertex : (V,) float64 sum over frames of the vertex's contact value
    frames_in_contact : (V,) int64 frames in which the vertex's value was > 0
    num_frames : int frames accumulated
    per_frame_vertex : (num_frames, V) float64 each frame's own vertex values (the rows sum to
        `per_vertex`), or None where the accumulator did not keep them (ContactAccumulator's keep_frames)
    """

    side: str
    per_face: np.ndarray
    per_vertex: np.ndarray
    frames_in_contact: np.ndarray
    num_frames: int
    per_frame_vertex: np.ndarray | None = None

    def to_dict(self) -> dict:
        return {
            "side": self.side,
            "num_frames": int(self.num_frames),
            "per_face": self.per_face.tolist(),
            "per_vertex": self.per_vertex.tolist(),
            "frames_in_contact": self.frames_in_contact.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "AccumulatedContact":
        missing = [k for k in ("side", "num_frames", "per_face", "per_vertex", "frames_in_contact") if k not in d]
        if missing:
            raise ConfigError(f"AccumulatedContact.from_dict: missing field(s) {missing}")
        return cls(
            side=str(d["side"]),
            per_face=np.asarray(d["per_face"], dtype=np.float64),
            per_vertex=np.asarray(d["per_vertex"], dtype=np.float64),
            frames_in_contact=np.asarray(d["frames_in_contact"], dtype=np.int64),
            num_frames=int(d["num_frames"]),
        )


class ContactAccumulator:
    """Adds one hand's per-frame surfel contact values into an :class:`AccumulatedContact`.

    Parameters
    ----------
    faces : (F, 3) the hand template's faces (the binding's faces)
    num_vertices : V of the template
    side : "left" or "right"
    reduce : "mean", "max" or "corners", see :func:`frame_maps`
    keep_frames : also keep each frame's vertex values (``dytact fit`` writes them as
        ``{s}/vertex_contact``; the hand mesh of ``dytact view`` is coloured by them). Off for
        streams, whose length has no bound
    """

    def __init__(self, faces: Any, num_vertices: int, side: str, reduce: str = "mean",
                 keep_frames: bool = False) -> None:
        if side not in ("left", "right"):
            raise ConfigError(f"ContactAccumulator: side must be 'left' or 'right', got {side!r}")
        if reduce not in REDUCE_RULES:
            raise ConfigError(f"ContactAccumulator: reduce must be one of {REDUCE_RULES}, got {reduce!r}")
        self.faces = _np(faces).astype(np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ConfigError(f"ContactAccumulator: faces must be [F, 3], got {self.faces.shape}")
        self.num_vertices = int(num_vertices)
        self.side = side
        self.reduce = reduce
        self.per_face = np.zeros(self.faces.shape[0])
        self.per_vertex = np.zeros(self.num_vertices)
        self.frames_in_contact = np.zeros(self.num_vertices, dtype=np.int64)
        self.num_frames = 0
        self.frames: list[np.ndarray] | None = [] if keep_frames else None

    def add(self, face_ids: Any, values: Any) -> None:
        """Add one frame: every surfel's face (N,) and contact value (N,), zeros included."""
        per_face, per_vertex = frame_maps(face_ids, values, self.faces, self.num_vertices, self.reduce)
        self.per_face += per_face
        self.per_vertex += per_vertex
        self.frames_in_contact += per_vertex > 0
        self.num_frames += 1
        if self.frames is not None:
            self.frames.append(per_vertex)

    def result(self) -> AccumulatedContact:
        return AccumulatedContact(
            side=self.side, per_face=self.per_face.copy(), per_vertex=self.per_vertex.copy(),
            frames_in_contact=self.frames_in_contact.copy(), num_frames=self.num_frames,
            per_frame_vertex=None if self.frames is None else np.stack(self.frames).reshape(-1, self.num_vertices),
        )
