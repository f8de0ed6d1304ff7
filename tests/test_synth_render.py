"""The synthetic mesh renderer against a per-pixel ray-casting reference."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.cameras import intrinsics, look_at
from dytact_core.errors import RenderError
from dytact_core.synth.mesh_render import (
    SceneMesh,
    box_downsample,
    interpolate,
    rasterize_mesh,
    render_scene,
)
from dytact_core.synth.shapes import make_object


def _raycast_reference(vertices, faces, camera, scale):
    """Nearest front-facing triangle through every pixel centre, one ray at a time."""
    W, H = camera.width * scale, camera.height * scale
    K = camera.K.copy()
    K[:2] *= scale
    Kinv = np.linalg.inv(K)
    pc = vertices @ camera.R.T + camera.t
    face = np.full((H, W), -1)
    depth = np.full((H, W), np.inf)
    bary = np.zeros((H, W, 3))
    v0, v1, v2 = pc[faces[:, 0]], pc[faces[:, 1]], pc[faces[:, 2]]
    front = np.einsum("fi,fi->f", np.cross(v1 - v0, v2 - v0), v0) < 0
    e1, e2 = v1 - v0, v2 - v0
    for y in range(H):
        for x in range(W):
            # Moller-Trumbore, one ray against every triangle, origin at the camera centre.
            d = Kinv @ np.array([x + 0.5, y + 0.5, 1.0])
            p = np.cross(d, e2)
            det = np.einsum("fi,fi->f", e1, p)
            s = -v0
            with np.errstate(divide="ignore", invalid="ignore"):
                u = np.einsum("fi,fi->f", s, p) / det
                q = np.cross(s, e1)
                v = (q @ d) / det
                t = np.einsum("fi,fi->f", e2, q) / det
            ok = front & (np.abs(det) > 1e-15) & (u >= -1e-12) & (v >= -1e-12) & (u + v <= 1 + 1e-12) & (t > 0)
            if ok.any():
                z = np.where(ok, t * d[2], np.inf)
                f = int(np.argmin(z))
                depth[y, x], face[y, x], bary[y, x] = z[f], f, (1 - u[f] - v[f], u[f], v[f])
    return face, depth, bary


def _scene_camera(w=20, h=16):
    K = intrinsics(40.0, w, h)
    return look_at("c", eye=[0.13, -0.1, 0.09], target=[0, 0, 0], K=K, width=w, height=h)


@pytest.mark.parametrize("name", ["box", "sphere"])
@pytest.mark.parametrize("scale", [1, 2])
def test_rasterize_matches_raycast(name, scale):
    shape = make_object(name)
    verts, faces = shape.vertices, shape.faces
    if name == "sphere":  # keep the slow reference small: a coarse sphere
        import trimesh

        m = trimesh.creation.icosphere(subdivisions=1, radius=0.035)
        verts, faces = m.vertices, m.faces
    cam = _scene_camera()
    frag = rasterize_mesh(verts, faces, cam, scale=scale)
    face, depth, bary = _raycast_reference(verts, faces, cam, scale)
    # Pixel centres lying exactly on a shared edge may pick either face; none do
    # in these generic views, so the face ids must agree everywhere.
    np.testing.assert_array_equal(frag.face, face)
    hit = face >= 0
    assert hit.sum() > 20
    # Two exact formulas for the same intersection: differences are rounding only.
    np.testing.assert_allclose(frag.depth[hit], depth[hit], rtol=0, atol=1e-12)
    np.testing.assert_allclose(frag.bary[hit], bary[hit], rtol=0, atol=1e-9)
    assert np.all(np.isinf(frag.depth[~hit]))


def test_occlusion_picks_nearest_and_chunks_agree(monkeypatch):
    import dytact_core.synth.mesh_render as mr

    shape = make_object("mug")
    cam = _scene_camera(40, 32)
    full = rasterize_mesh(shape.vertices, shape.faces, cam, scale=2)
    # Tiny chunks exercise the cross-chunk depth merge; the result must not change.
    monkeypatch.setattr(mr, "_CHUNK_CANDIDATES", 500)
    chunked = rasterize_mesh(shape.vertices, shape.faces, cam, scale=2)
    np.testing.assert_array_equal(full.face, chunked.face)
    np.testing.assert_array_equal(full.depth, chunked.depth)
    # Without culling the z-buffer alone must give the same visible surface.
    unculled = rasterize_mesh(shape.vertices, shape.faces, cam, scale=2, cull_backfaces=False)
    hit = full.face >= 0
    np.testing.assert_array_equal(hit, unculled.face >= 0)
    np.testing.assert_allclose(unculled.depth[hit], full.depth[hit], atol=1e-12)


def test_interpolated_positions_lie_on_the_surface():
    shape = make_object("sphere")
    cam = _scene_camera(48, 40)
    frag = rasterize_mesh(shape.vertices, shape.faces, cam, scale=1)
    pts = interpolate(frag, shape.faces, shape.vertices)[frag.face >= 0]
    # Points on the inscribed mesh lie within the tessellation tolerance inside the sphere.
    d = shape.signed_distance(pts)[0]
    assert d.min() >= -shape.mesh_tolerance and d.max() <= 1e-12
    # And they unproject from their pixel at the rendered depth.
    ys, xs = np.nonzero(frag.face >= 0)
    back = cam.unproject(np.stack([xs + 0.5, ys + 0.5], 1), frag.depth[ys, xs])
    np.testing.assert_allclose(back, pts, atol=1e-12)


def test_render_scene_shading_mask_and_downsample():
    shape = make_object("box")
    cam = _scene_camera(32, 24)
    mesh = SceneMesh(shape.vertices, shape.faces, shape.vertices, albedo=lambda a: np.ones((len(a), 3)),
                     normal=shape.normal, label=3)
    image, labels = render_scene([mesh], cam, supersample=2)
    assert image.dtype == np.uint8 and image.shape == (24, 32, 3)
    frag = rasterize_mesh(shape.vertices, shape.faces, cam, scale=2)
    cover = box_downsample((frag.face >= 0).astype(float), 2)
    np.testing.assert_array_equal(labels == 3, cover > 0.5)
    assert set(np.unique(labels)) <= {0, 3}
    # Fully covered pixels of a white Lambertian box are ambient + diffuse n.l for one face normal.
    assert np.all(image[cover == 0] == 0)
    inner = image[cover == 1][:, 0].astype(float) / 255
    assert inner.min() >= 0.35 - 1 / 255 and inner.max() <= 1.0


def test_box_downsample_is_block_mean():
    rng = np.random.default_rng(0)
    img = rng.random((6, 8, 3))
    out = box_downsample(img, 2)
    ref = np.array([[img[2 * i:2 * i + 2, 2 * j:2 * j + 2].mean(axis=(0, 1)) for j in range(4)] for i in range(3)])
    np.testing.assert_allclose(out, ref)


def test_rasterize_rejects_bad_input():
    cam = _scene_camera()
    with pytest.raises(RenderError, match="field 'vertices' has shape"):
        rasterize_mesh(np.zeros((3, 2)), np.zeros((1, 3), dtype=int), cam)
    with pytest.raises(RenderError, match="field 'faces' indexes vertex 5"):
        rasterize_mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]), cam)
    with pytest.raises(RenderError, match="field 'scale' must be a positive integer"):
        rasterize_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), cam, scale=0)
    with pytest.raises(RenderError, match="field 'meshes' is empty"):
        render_scene([], cam)
