"""A triangle-mesh z-buffer renderer in numpy, for synthetic ground-truth images.

It shares no code with the surfel rasterizer (dytact_core.render): images
rendered here are the "real" observations a fit is measured against.

Rasterization is vectorised per triangle: every triangle expands into the
rows of its clipped bounding box, each row into the span of pixel centres
inside the triangle's three edge half-planes, each covered pixel gets
edge-function barycentrics, and a lexicographic sort on (pixel, depth)
keeps the nearest fragment per pixel. Barycentrics are perspective-corrected, so
interpolated attributes (canonical positions for textures, normals) are the
exact values at the surface point seen through the pixel centre.

Shading is deferred: :func:`render_scene` rasterizes at `supersample` times
the resolution, looks up albedo and normal per covered sub-pixel, applies
Lambertian shading with one fixed directional light plus ambient, and
box-filters down, which anti-aliases edges and texture boundaries.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from dytact_core.cameras import Camera
from dytact_core.errors import RenderError

# Candidate (triangle, pixel) pairs per chunk: bounds peak memory (~100 B each).
_CHUNK_CANDIDATES = 2_000_000


@dataclass(frozen=True)
class Fragments:
    """Nearest surface per pixel.

    Attributes
    ----------
    face : (H, W) int64 face index, -1 where nothing covers the pixel centre
    bary : (H, W, 3) float64 perspective-correct barycentrics (0 where face = -1)
    depth : (H, W) float64 camera z, inf where face = -1
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray


def scaled_camera_matrix(camera: Camera, scale: int) -> np.ndarray:
    """(3, 3) K of the same camera sampled `scale` times finer (pixel centres stay at +0.5)."""
    K = camera.K.copy()
    K[:2] *= scale
    return K


def rasterize_mesh(
    vertices: np.ndarray,  # [V, 3] world
    faces: np.ndarray,  # [F, 3]
    camera: Camera,
    scale: int = 1,
    cull_backfaces: bool = True,
    near: float = 1e-3,
) -> Fragments:
    """Z-buffer a triangle mesh into a (scale H, scale W) fragment buffer.

    Parameters
    ----------
    vertices : (V, 3) world coordinates
    faces : (F, 3) vertex indices; with `cull_backfaces`, faces whose
        counter-clockwise normal points away from the camera are skipped
        (correct for closed, outward-oriented meshes)
    camera : pinhole camera; the buffer is `scale` times its resolution
    near : triangles with any vertex closer than this are dropped (none of the
        synthetic scenes comes near a camera)

    Returns
    -------
    Fragments at (scale * height, scale * width)
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise RenderError(f"rasterize_mesh: field 'vertices' has shape {vertices.shape}, expected [V, 3]")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        raise RenderError(f"rasterize_mesh: field 'faces' has shape {faces.shape} dtype {faces.dtype}, "
                          f"expected integer [F, 3]")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise RenderError(f"rasterize_mesh: field 'faces' indexes vertex {faces.max()} of {len(vertices)}")
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or scale < 1:
        raise RenderError(f"rasterize_mesh: field 'scale' must be a positive integer, got {scale!r}")
    W, H = camera.width * scale, camera.height * scale
    K = scaled_camera_matrix(camera, scale)
    # einsum, not matmul: BLAS threading overhead dominates these skinny products.
    pc = np.einsum("vi,ji->vj", vertices, camera.R) + camera.t  # [V, 3] camera frame
    tri = pc[faces]  # [F, 3, 3]
    keep = np.all(tri[:, :, 2] > near, axis=1)
    if cull_backfaces:
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        keep &= np.einsum("fi,fi->f", normal, tri[:, 0]) < 0
    face_ids = np.nonzero(keep)[0]
    tri = tri[face_ids]
    z = tri[:, :, 2]  # [F', 3]
    uv = np.einsum("fki,ji->fkj", tri, K)[:, :, :2] / z[:, :, None]  # [F', 3, 2]

    # Edge functions e_i(x, y) = A_i x + B_i y + C_i of the edge opposite vertex i,
    # signed so that the inside is e_i >= 0; each equals the sub-triangle's doubled
    # area, so e_i / sum(e) are the screen-space barycentrics.
    tj, tk = uv[:, [1, 2, 0]], uv[:, [2, 0, 1]]
    A = tj[:, :, 1] - tk[:, :, 1]
    B = tk[:, :, 0] - tj[:, :, 0]
    C = -(A * tj[:, :, 0] + B * tj[:, :, 1])
    area = A[:, 0] * uv[:, 0, 0] + B[:, 0] * uv[:, 0, 1] + C[:, 0]
    sign = np.where(area < 0, -1.0, 1.0)[:, None]
    A, B, C = A * sign, B * sign, C * sign

    # Pixel index range whose centres (i + 0.5) fall inside the bounding box.
    lo = np.maximum(np.ceil(uv.min(axis=1) - 0.5), 0)
    hi = np.minimum(np.floor(uv.max(axis=1) - 0.5), [W - 1, H - 1])
    ok = np.all(hi >= lo, axis=1) & (np.abs(area) > 1e-20)
    face_ids, z, lo, hi = face_ids[ok], z[ok], lo[ok].astype(np.int64), hi[ok].astype(np.int64)
    A, B, C, area = A[ok], B[ok], C[ok], np.abs(area[ok])
    counts = (hi[:, 0] - lo[:, 0] + 1) * (hi[:, 1] - lo[:, 1] + 1)

    zbuf = np.full(H * W, np.inf)
    fbuf = np.full(H * W, -1, dtype=np.int64)
    bbuf = np.zeros((H * W, 3))
    start = 0
    while start < len(counts):
        stop = start + max(1, int(np.searchsorted(np.cumsum(counts[start:]), _CHUNK_CANDIDATES)))
        stop = min(stop, len(counts))
        sl = slice(start, stop)
        _rasterize_chunk(face_ids[sl], z[sl], lo[sl], hi[sl], A[sl], B[sl], C[sl], area[sl], W, zbuf, fbuf, bbuf)
        start = stop
    return Fragments(face=fbuf.reshape(H, W), bary=bbuf.reshape(H, W, 3), depth=zbuf.reshape(H, W))


def _expand(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For runs (start, count): the run index and the value start + k of every element."""
    run = np.repeat(np.arange(len(counts)), counts)
    offset = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return run, starts[run] + offset


def _rasterize_chunk(face_ids, z, lo, hi, A, B, C, area, W, zbuf, fbuf, bbuf) -> None:
    # Scanline spans: on each bounding-box row the inside of the three half-planes
    # A_i x >= -(B_i y + C_i) is one interval of x, so only covered pixels are visited.
    row_face, py = _expand(lo[:, 1], hi[:, 1] - lo[:, 1] + 1)
    cy = py + 0.5
    Ar = A[row_face]
    rhs = -(B[row_face] * cy[:, None] + C[row_face])  # [R, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = rhs / Ar
    x_lo = np.where(Ar > 0, bound, -np.inf).max(axis=1)
    x_hi = np.where(Ar < 0, bound, np.inf).min(axis=1)
    blocked = np.any((Ar == 0) & (rhs > 0), axis=1)  # an edge parallel to the row excludes it
    px0 = np.maximum(np.ceil(x_lo - 0.5), lo[row_face, 0])
    px1 = np.minimum(np.floor(x_hi - 0.5), hi[row_face, 0])
    n = np.where(blocked, 0, np.maximum(px1 - px0 + 1, 0)).astype(np.int64)
    if not n.any():
        return
    run, px = _expand(px0.astype(np.int64), n)
    face, py = row_face[run], py[run]
    cx, cy = px + 0.5, py + 0.5
    e = A[face] * cx[:, None] + B[face] * cy[:, None] + C[face]  # [P, 3]
    lam = np.clip(e, 0.0, None) / area[face, None]
    # Perspective correction: screen barycentrics weight 1/z, which is affine on screen.
    w = lam / z[face]
    inv_depth = w.sum(axis=1)
    depth = 1.0 / inv_depth
    bary = w / inv_depth[:, None]
    pix = py * W + px
    order = np.lexsort((depth, pix))
    pix_s = pix[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    win = order[first]
    pix_w = pix[win]
    closer = depth[win] < zbuf[pix_w]
    win, pix_w = win[closer], pix_w[closer]
    zbuf[pix_w] = depth[win]
    fbuf[pix_w] = face_ids[face[win]]
    bbuf[pix_w] = bary[win]


def interpolate(fragments: Fragments, faces: np.ndarray, attributes: np.ndarray) -> np.ndarray:
    """Per-pixel attributes of the visible surface.

    fragments : from :func:`rasterize_mesh`; faces : (F, 3); attributes : (V, D)
    -> (H, W, D), zero where nothing is visible.
    """
    attributes = np.asarray(attributes, dtype=np.float64)
    H, W = fragments.face.shape
    out = np.zeros((H, W, attributes.shape[1]))
    hit = fragments.face >= 0
    tri = attributes[faces[fragments.face[hit]]]  # [P, 3, D]
    out[hit] = np.einsum("pk,pkd->pd", fragments.bary[hit], tri)
    return out


def box_downsample(image: np.ndarray, scale: int) -> np.ndarray:
    """(s H, s W, ...) -> (H, W, ...) float64 mean over s x s blocks."""
    if scale == 1:
        return image.astype(np.float64)
    # Summing s^2 strided views is much faster than a mean over interleaved axes.
    out = np.zeros((image.shape[0] // scale, image.shape[1] // scale, *image.shape[2:]))
    for dy in range(scale):
        for dx in range(scale):
            out += image[dy::scale, dx::scale]
    return out / (scale * scale)


@dataclass(frozen=True)
class SceneMesh:
    """One mesh of a scene with its shading inputs.

    Attributes
    ----------
    vertices : (V, 3) world
    faces : (F, 3)
    attributes : (V, D) interpolated per pixel and handed to `albedo` (e.g. canonical position)
    albedo : callable (P, D) attributes -> (P, 3) RGB in [0, 1]
    vertex_normals : (V, 3) world normals to interpolate, or None to use `normal`
    normal : callable (P, D) attributes -> (P, 3) world normals, used when vertex_normals is None
    label : mask label of this mesh (> 0)
    """

    vertices: np.ndarray
    faces: np.ndarray
    attributes: np.ndarray
    albedo: Callable[[np.ndarray], np.ndarray]
    vertex_normals: np.ndarray | None = None
    normal: Callable[[np.ndarray], np.ndarray] | None = None
    label: int = 1


@dataclass(frozen=True)
class Lighting:
    """One directional light (towards the light, world) plus ambient."""

    direction: tuple[float, float, float] = (0.35, -0.25, 1.0)
    ambient: float = 0.35
    diffuse: float = 0.75


def render_scene(
    meshes: list[SceneMesh],
    camera: Camera,
    lighting: Lighting = Lighting(),
    supersample: int = 2,
    background: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Render meshes into one image.

    Parameters
    ----------
    background : an RGB colour in [0, 1], or an (s H, s W, 3) float image in
        [0, 1] at the supersampled resolution (s = `supersample`), so that
        mesh edges are antialiased against it like a real camera's

    Returns
    -------
    image : (H, W, 3) uint8 RGB
    labels : (H, W) uint8, the label of the mesh covering most of each pixel's
        sub-samples (0 = background); a pixel is foreground when more than
        half of its sub-samples hit a mesh
    """
    if not meshes:
        raise RenderError("render_scene: field 'meshes' is empty")
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    face_offsets = np.cumsum([0] + [len(m.faces) for m in meshes])
    verts = np.concatenate([m.vertices for m in meshes])
    faces = np.concatenate([np.asarray(m.faces, dtype=np.int64) + o for m, o in zip(meshes, offsets[:-1])])
    frag = rasterize_mesh(verts, faces, camera, scale=supersample)
    Hs, Ws = frag.face.shape
    plate = _background_samples(background, Hs, Ws)
    # Shade only the covered sub-pixels.
    hit = np.flatnonzero(frag.face.ravel() >= 0)
    fid = frag.face.ravel()[hit]
    bary_hit = frag.bary.reshape(-1, 3)[hit]
    color = np.empty((Hs * Ws, 3))
    color[:] = plate
    label = np.zeros(Hs * Ws, dtype=np.int64)
    light = np.asarray(lighting.direction, dtype=np.float64)
    light = light / np.linalg.norm(light)
    for k, mesh in enumerate(meshes):
        sel = (fid >= face_offsets[k]) & (fid < face_offsets[k + 1])
        if not sel.any():
            continue
        local = fid[sel] - face_offsets[k]
        bary = bary_hit[sel]
        tri = np.asarray(mesh.faces, dtype=np.int64)[local]
        attr = np.einsum("pk,pkd->pd", bary, np.asarray(mesh.attributes, dtype=np.float64)[tri])
        if mesh.vertex_normals is not None:
            n = np.einsum("pk,pkd->pd", bary, np.asarray(mesh.vertex_normals, dtype=np.float64)[tri])
        elif mesh.normal is not None:
            n = mesh.normal(attr)
        else:
            raise RenderError(f"render_scene: mesh {k} has neither 'vertex_normals' nor 'normal'")
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = lighting.ambient + lighting.diffuse * np.clip(np.einsum("pi,i->p", n, light), 0.0, None)
        color[hit[sel]] = mesh.albedo(attr) * shade[:, None]
        label[hit[sel]] = mesh.label
    color = color.reshape(Hs, Ws, 3)
    label = label.reshape(Hs, Ws)
    s = supersample
    H, W = Hs // s, Ws // s
    image = _to_uint8(box_downsample(color, s))
    # Majority label per pixel over its sub-samples; foreground needs more than half of them.
    max_label = int(label.max())
    cover = box_downsample(label > 0, s)
    if max_label == 0:
        return image, np.zeros((H, W), dtype=np.uint8)
    votes = np.stack([box_downsample(label == k, s) for k in range(1, max_label + 1)], axis=-1)
    labels = np.where(cover > 0.5, np.argmax(votes, axis=-1) + 1, 0).astype(np.uint8)
    return image, labels


def _background_samples(background: tuple[float, float, float] | np.ndarray, Hs: int, Ws: int) -> np.ndarray:
    """(3,) colour or (Hs * Ws, 3) per-sample colours of the background."""
    bg = np.asarray(background, dtype=np.float64)
    if bg.shape == (3,):
        return bg
    if bg.shape != (Hs, Ws, 3):
        raise RenderError(f"render_scene: field 'background' has shape {bg.shape}, expected (3,) or the "
                          f"supersampled image size {(Hs, Ws, 3)}")
    return bg.reshape(-1, 3)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.floor(image * 255.0 + 0.5), 0, 255).astype(np.uint8)


def render_background(background: np.ndarray, supersample: int) -> np.ndarray:
    """(H, W, 3) uint8: the empty scene, a (s H, s W, 3) background image filtered as render_scene does."""
    return _to_uint8(box_downsample(np.asarray(background, dtype=np.float64), supersample))
