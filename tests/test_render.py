"""Surfel rasterizer: the PyTorch reference against geometry and gradcheck, the
numba kernel against the reference (forward and every gradient), entry checks.

How the parity tests avoid flaky branches. The compositing rules have
discontinuities (alpha >= 1/255, T < 1e-4 termination, the min(rho3d, rho2d)
switch, the median's T > 0.5, depth > near). Two implementations only agree
if they take the same branch at every (pixel, surfel) pair, so both are fed
bit-identical per-camera inputs: the float64 tests share the float64
projection; the float32 tests project once in float32 and give the kernel
those tensors and the reference their exact float64 copies (the kernel
computes in float64 internally). The remaining differences are summation
order in float64 (~1e-16 relative), far too small to flip a branch except on
a measure-zero set, which fixed seeds stay clear of.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dytact_core.cameras import intrinsics, look_at
from dytact_core.errors import KernelUnavailable, RenderError
from dytact_core.render import CONVENTIONS, RenderOutput, normals_to_world, rasterize
from dytact_core.render._cpu import project_cpu, rasterize_cpu
from dytact_core.render._project import Projection, project_surfels
from dytact_core.render._torch import _rasterize_torch

MAPS = ("colors", "alphas", "depth_expected", "depth_median", "normals", "distortion")
PARAMS = ("means", "quats", "scales", "opacities", "colors")


def _cameras(n: int, width: int, height: int, dist: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    K = intrinsics(50.0, width, height)
    eyes = [(0.0, -dist, 0.1), (dist, 0.2, 0.4), (-0.5 * dist, 0.6 * dist, -0.5 * dist)]
    cams = [look_at(f"c{i}", eyes[i], (0.0, 0.0, 0.0), K, width, height) for i in range(n)]
    viewmats = torch.tensor(np.stack([c.viewmat for c in cams]))
    Ks = torch.tensor(np.stack([c.K for c in cams]))
    return viewmats, Ks


def _quats_with_normals(normals: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """wxyz quaternions whose rotated z axis is the given unit normal."""
    out = []
    for n in normals:
        a = np.cross(n, rng.normal(size=3))
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        R = np.stack([a, b, n], axis=1)
        w = math.sqrt(max(1e-12, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
        if w > 1e-3:
            q = [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
        else:  # 180-degree rotations: use the largest diagonal branch
            x = math.sqrt(max(1e-12, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2
            q = [(R[2, 1] - R[1, 2]) / (4 * x), x, (R[0, 1] + R[1, 0]) / (4 * x), (R[0, 2] + R[2, 0]) / (4 * x)]
        out.append(q)
    return np.asarray(out)


def make_scene(kind: str, seed: int = 0) -> dict:
    """Random float64 scenes for the parity tests (camera 0 looks along +y from y = -1)."""
    rng = np.random.default_rng(seed)
    width, height, n_cams, far = 24, 20, 1, 100.0
    if kind == "overlap":
        N = 40
        means = rng.normal(scale=0.08, size=(N, 3))
        quats = rng.normal(size=(N, 4))
        scales = rng.uniform(0.02, 0.08, size=(N, 2))
        opac = rng.uniform(0.2, 0.9, size=N)
    elif kind == "grazing":
        N = 30
        means = rng.normal(scale=0.06, size=(N, 3))
        view = means - np.array([0.0, -1.0, 0.1])
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        side = np.cross(view, rng.normal(size=(N, 3)))
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        # Normals perpendicular to the viewing ray (edge-on) or within a few degrees.
        tilt = np.where(np.arange(N) % 3 == 0, 0.0, rng.uniform(-0.1, 0.1, size=N))
        normals = side + tilt[:, None] * view
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        quats = _quats_with_normals(normals, rng)
        scales = rng.uniform(0.03, 0.1, size=(N, 2))
        opac = rng.uniform(0.3, 0.95, size=N)
    elif kind == "behind_offscreen":
        far = 1.6
        parts = [
            rng.normal(scale=0.08, size=(8, 3)),  # in view
            rng.normal(scale=0.1, size=(5, 3)) + [0.0, -1.5, 0.0],  # behind the camera
            rng.normal(scale=0.05, size=(5, 3)) + [0.45, 0.0, 0.0],  # off-screen, reaching in
            rng.normal(scale=0.02, size=(4, 3)) + [0.0, -0.95, 0.1],  # at the camera, crossing its plane
            rng.normal(scale=0.05, size=(3, 3)) + [0.0, 1.0, 0.0],  # beyond far
        ]
        means = np.concatenate(parts)
        N = len(means)
        quats = rng.normal(size=(N, 4))
        scales = rng.uniform(0.03, 0.12, size=(N, 2))
        scales[18:22] = rng.uniform(0.1, 0.3, size=(4, 2))
        opac = rng.uniform(0.3, 0.9, size=N)
    elif kind == "tiny_huge":
        N = 24
        means = rng.normal(scale=0.08, size=(N, 3))
        quats = rng.normal(size=(N, 4))
        scales = rng.uniform(0.02, 0.06, size=(N, 2))
        scales[:10] = rng.uniform(1e-6, 1e-4, size=(10, 2))  # sub-pixel: the 2D filter wins
        scales[10:13] = rng.uniform(2.0, 6.0, size=(3, 2))  # cover the whole image
        opac = rng.uniform(0.2, 0.9, size=N)
        opac[10:13] = rng.uniform(0.05, 0.2, size=3)
    elif kind == "deep":
        width, height = 16, 16
        N = 300
        means = np.stack([rng.normal(scale=0.02, size=N), rng.uniform(-0.3, 0.5, size=N),
                          rng.normal(scale=0.02, size=N)], axis=1)
        tilted = np.tile([0.0, 1.0, 0.0], (N, 1)) + rng.normal(scale=0.2, size=(N, 3))
        quats = _quats_with_normals(tilted / np.linalg.norm(tilted, axis=1, keepdims=True), rng)
        scales = rng.uniform(0.2, 0.4, size=(N, 2))
        opac = rng.uniform(0.02, 0.3, size=N)  # hundreds per pixel before T < 1e-4
    elif kind == "multicam":
        n_cams = 3
        N = 30
        means = rng.normal(scale=0.08, size=(N, 3))
        quats = rng.normal(size=(N, 4))
        scales = rng.uniform(0.02, 0.07, size=(N, 2))
        opac = rng.uniform(0.2, 0.95, size=N)
    else:
        raise ValueError(kind)
    quats = quats / np.linalg.norm(quats, axis=1, keepdims=True)
    viewmats, Ks = _cameras(n_cams, width, height)
    D = 3
    return dict(
        means=torch.tensor(means), quats=torch.tensor(quats), scales=torch.tensor(scales),
        opacities=torch.tensor(opac), colors=torch.tensor(rng.uniform(0, 1, size=(N, D))),
        viewmats=viewmats, Ks=Ks, width=width, height=height, far=far,
        background=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64),
    )


SCENES = ("overlap", "grazing", "behind_offscreen", "tiny_huge", "deep", "multicam")


def _render(scene: dict, backend: str, dtype=torch.float64, convention: str | None = None):
    params = {k: scene[k].to(dtype).clone().requires_grad_(True) for k in PARAMS}
    out = rasterize(
        **params, viewmats=scene["viewmats"].to(dtype), Ks=scene["Ks"].to(dtype),
        width=scene["width"], height=scene["height"], background=scene["background"].to(dtype),
        far=scene["far"], backend=backend, convention=convention,
    )
    return params, out


def _contract(maps, seed: int = 7) -> torch.Tensor:
    """Sum of every map times a fixed random tensor (drawn in float64 for any dtype)."""
    gen = torch.Generator().manual_seed(seed)
    total = 0.0
    for m in maps:
        g = torch.randn(m.shape, generator=gen, dtype=torch.float64).to(m.dtype)
        total = total + (m * g).sum()
    return total


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| relative to max |a| (per tensor)."""
    scale = max(float(a.abs().max()), 1e-12)
    return float((a - b).abs().max()) / scale


# ---------------------------------------------------------------- reference vs geometry


# The screen-space filter's standard deviation in pixels: 2DGS's and gsplat's
# 1/sqrt(2), in both conventions.
FILTER_SIGMA = {"gsplat": 2 ** -0.5, "projected": 2 ** -0.5}


@pytest.mark.parametrize("convention", ["projected", "gsplat"])
@pytest.mark.parametrize("s", [0.1, 0.02])  # pixel-sized (the splat decides), sub-pixel (the filter decides)
def test_reference_single_fronto_surfel_matches_closed_form(convention, s):
    """A fronto-parallel surfel: alpha and depth at each pixel from first principles."""
    f, z, o = 20.0, 2.0, 0.8
    K = torch.tensor([[[f, 0, 8.0], [0, f, 8.0], [0, 0, 1]]], dtype=torch.float64)
    out = rasterize(
        torch.tensor([[0.0, 0.0, z]], dtype=torch.float64), torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
        torch.tensor([[s, s]], dtype=torch.float64), torch.tensor([o], dtype=torch.float64),
        torch.ones(1, 1, dtype=torch.float64), torch.eye(4, dtype=torch.float64)[None], K, 16, 16,
        backend="torch", convention=convention,
    )
    xs = torch.arange(16, dtype=torch.float64) + 0.5
    # World offset of a pixel's ray on the plane z: (px - cx) z / f; in sigmas: / s.
    dx = (xs - 8.0) * z / f / s
    rho3d = dx[None, :] ** 2 + dx[:, None] ** 2
    rho2d = ((xs - 8.0)[None, :] ** 2 + (xs - 8.0)[:, None] ** 2) / FILTER_SIGMA[convention] ** 2
    alpha_max = 0.999 if convention == "gsplat" else 0.99
    alpha = torch.clamp(o * torch.exp(-0.5 * torch.minimum(rho3d, rho2d)), max=alpha_max)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    torch.testing.assert_close(out.alphas[0, ..., 0], alpha)
    hit = alpha > 0
    torch.testing.assert_close(out.depth_median[0, ..., 0][hit], torch.full_like(alpha, z)[hit])
    # Facing the camera at the origin: the camera-frame normal is -z.
    n = out.normals[0][hit] / out.alphas[0][hit]
    torch.testing.assert_close(n, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand_as(n))
    # The CPU kernel renders the same alphas.
    cpu = rasterize(
        torch.tensor([[0.0, 0.0, z]], dtype=torch.float64), torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
        torch.tensor([[s, s]], dtype=torch.float64), torch.tensor([o], dtype=torch.float64),
        torch.ones(1, 1, dtype=torch.float64), torch.eye(4, dtype=torch.float64)[None], K, 16, 16,
        backend="cpu", convention=convention,
    )
    torch.testing.assert_close(cpu.alphas[0, ..., 0], alpha)


def test_reference_tilted_surfel_depth_is_ray_plane_intersection():
    """Each pixel's depth equals the ray-plane hit computed by unprojection."""
    angle = 0.6
    q = torch.tensor([[math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0]], dtype=torch.float64)
    mean = torch.tensor([[0.05, -0.02, 1.5]], dtype=torch.float64)
    K = torch.tensor([[[30.0, 0, 8.0], [0, 30.0, 8.0], [0, 0, 1]]], dtype=torch.float64)
    out = rasterize(mean, q, torch.tensor([[0.3, 0.3]], dtype=torch.float64),
                    torch.tensor([0.9], dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64),
                    torch.eye(4, dtype=torch.float64)[None], K, 16, 16, backend="torch")
    normal = torch.tensor([0.0, -math.sin(angle), math.cos(angle)], dtype=torch.float64)
    ys, xs = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    rays = torch.stack([(xs + 0.5 - 8.0) / 30.0, (ys + 0.5 - 8.0) / 30.0, torch.ones_like(xs)], -1).double()
    depth = (mean[0] @ normal) / (rays @ normal)  # ray z = 1, so t is the depth
    torch.testing.assert_close(out.depth_median[0, ..., 0], depth.to(torch.float64))


def test_reference_stack_at_centre_pixel_matches_compositing_sums():
    """Fronto surfels centred on one pixel: alpha = o there, so every per-pixel
    output follows from the textbook sums (weights, median, pairwise distortion)."""
    z = np.array([1.0, 1.3, 1.7, 2.2])
    o = np.array([0.3, 0.4, 0.5, 0.6])
    near, far = 0.5, 10.0
    # Pixel (4, 4) has its centre at (4.5, 4.5) = the principal point.
    K = torch.tensor([[[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]]], dtype=torch.float64)
    means = torch.tensor(np.stack([np.zeros(4), np.zeros(4), z], 1))
    out = rasterize(means, torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=torch.float64),
                    torch.full((4, 2), 0.05, dtype=torch.float64), torch.tensor(o),
                    torch.tensor(z)[:, None],  # colour = depth, so colour is sum w z
                    torch.eye(4, dtype=torch.float64)[None], K, 9, 9, near=near, far=far, backend="torch")
    T = np.concatenate([[1.0], np.cumprod(1 - o)[:-1]])
    w = o * T
    m = far / (far - near) * (1 - near / z)
    pairs = sum(w[i] * w[j] * (m[i] - m[j]) ** 2 for i in range(4) for j in range(i))
    px = (0, 4, 4)
    assert float(out.alphas[px]) == pytest.approx(1 - np.prod(1 - o), rel=1e-12)
    assert float(out.colors[px]) == pytest.approx(float((w * z).sum()), rel=1e-12)
    assert float(out.depth_expected[px]) == pytest.approx(float((w * z).sum() / w.sum()), rel=1e-12)
    assert float(out.depth_median[px]) == pytest.approx(z[T > 0.5][-1], rel=1e-12)
    assert float(out.distortion[px]) == pytest.approx(pairs, rel=1e-12)


@pytest.mark.parametrize("kind", ["plain", "opaque_stack"])
def test_reference_gradcheck(kind):
    rng = np.random.default_rng(3)
    N = 4
    means = rng.normal(scale=0.05, size=(N, 3)) + [0.0, 0.0, 1.0]
    if kind == "opaque_stack":
        means[:, :2] *= 0.2
        means[:, 2] = [0.9, 1.0, 1.1, 1.2]
    args = [
        torch.tensor(means), torch.tensor(rng.normal(size=(N, 4))),
        torch.tensor(rng.uniform(0.05, 0.1, size=(N, 2))),
        torch.tensor(rng.uniform(0.3, 0.6, size=N) if kind == "plain" else [0.99, 0.98, 0.97, 0.9],
                     dtype=torch.float64),
        torch.tensor(rng.uniform(0, 1, size=(N, 2))),
    ]
    args = [a.requires_grad_(True) for a in args]
    K = torch.tensor([[[8.0, 0, 4.0], [0, 8.0, 4.0], [0, 0, 1]]], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64)[None]

    def fn(*params):
        out = rasterize(*params, vm, K, 8, 8, near=0.2, far=5.0, backend="torch")
        return tuple(getattr(out, m) for m in MAPS)

    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5)


# ---------------------------------------------------------------- kernel vs reference


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("kind", SCENES)
def test_kernel_matches_reference_float64(kind, convention):
    scene = make_scene(kind)
    ref_params, ref = _render(scene, "torch", convention=convention)
    cpu_params, cpu = _render(scene, "cpu", convention=convention)
    # Same float64 arithmetic up to summation order: 1e-10 is ~1e5 ulps of O(1) maps.
    for m in MAPS:
        torch.testing.assert_close(getattr(cpu, m), getattr(ref, m), rtol=1e-10, atol=1e-10, msg=m)
    assert torch.equal(cpu.radii, ref.radii)
    ref.means2d.retain_grad()
    _contract([getattr(ref, m) for m in MAPS]).backward()
    _contract([getattr(cpu, m) for m in MAPS]).backward()
    # Gradients sum many terms (ill-conditioned at grazing angles): 1e-8 relative.
    for name in PARAMS:
        assert _rel_err(ref_params[name].grad, cpu_params[name].grad) < 1e-8, name
    assert _rel_err(ref.means2d.grad, cpu.means2d.grad) < 1e-8


LEAVES = Projection._fields[:6]  # the differentiable fields


def _projection_leaves(
    scene: dict, dtype, convention: str = "projected"
) -> tuple[Projection, torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        proj = project_surfels(
            scene["means"].to(dtype), scene["quats"].to(dtype), scene["scales"].to(dtype),
            scene["opacities"].to(dtype), scene["viewmats"].to(dtype), scene["Ks"].to(dtype),
            scene["width"], scene["height"], 0.01, scene["far"], convention,
        )
    leaves = {k: getattr(proj, k).clone().requires_grad_(True) for k in LEAVES}
    if convention == "projected":  # the filter centre is the projected centre itself
        leaves["centres2d"] = leaves["means2d"]
    opac = scene["opacities"].to(dtype).clone().requires_grad_(True)
    colors = scene["colors"].to(dtype).clone().requires_grad_(True)
    return proj._replace(**leaves), opac, colors


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("kind", SCENES)
def test_kernel_matches_reference_float32(kind, convention):
    scene = make_scene(kind)
    proj, opac, colors = _projection_leaves(scene, torch.float32, convention)
    W, H, far = scene["width"], scene["height"], scene["far"]
    cpu = rasterize_cpu(proj, opac, colors, W, H, 0.01, far, convention)
    proj64 = proj._replace(**{k: getattr(proj, k).double() for k in LEAVES})
    ref = _rasterize_torch(proj64, opac.double(), colors.double(), W, H, 0.01, far, convention=convention)
    assert all(m.dtype == torch.float32 for m in cpu)
    # The kernel computes in float64 and rounds its outputs to float32 (6e-8
    # relative on O(1) maps); 1e-5 leaves room for that and nothing else.
    for name, a, b in zip(ref._fields, cpu, ref):
        torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-5, msg=name)
    inputs = {**{k: getattr(proj, k) for k in LEAVES}, "opacities": opac, "colors": colors}
    _contract(cpu).backward()
    grads_cpu = {k: t.grad.clone() for k, t in inputs.items()}
    for t in inputs.values():
        t.grad = None
    _contract(ref).backward()
    # Gradients are also float64 internally, rounded to float32 once: 1e-4 relative.
    for name, t in inputs.items():
        assert grads_cpu[name].dtype == torch.float32
        assert _rel_err(t.grad, grads_cpu[name]) < 1e-4, name


def test_deep_scene_terminates_early(monkeypatch):
    """The 'deep' scene really stops early: without the rule T would fall far lower."""
    from dytact_core.render import _torch

    scene = make_scene("deep")
    proj, opac, colors = _projection_leaves(scene, torch.float64)
    assert int((proj.radii > 0).sum()) > 250
    W, H = scene["width"], scene["height"]
    with torch.no_grad():
        T = _rasterize_torch(proj, opac, colors, W, H, 0.01, scene["far"]).transmittance
        monkeypatch.setattr(_torch, "T_MIN", 0.0)
        T_all = _rasterize_torch(proj, opac, colors, W, H, 0.01, scene["far"]).transmittance
    assert float(T.min()) >= 1e-4
    stopped = T_all < 1e-6
    assert int(stopped.sum()) > T.numel() // 2


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_bbox_culling_never_changes_the_image(convention):
    """Giving every surfel a full-image box (no culling) renders the same maps."""
    for kind in ("overlap", "grazing", "tiny_huge", "behind_offscreen"):
        scene = make_scene(kind, seed=5)
        proj, opac, colors = _projection_leaves(scene, torch.float64, convention)
        W, H = scene["width"], scene["height"]
        visible = proj.radii > 0
        full = torch.tensor([0, W, 0, H], dtype=torch.int32).expand_as(proj.bbox)
        unculled = proj._replace(bbox=torch.where(visible[..., None], full, proj.bbox))
        with torch.no_grad():
            a = _rasterize_torch(proj, opac, colors, W, H, 0.01, scene["far"], convention=convention)
            b = _rasterize_torch(unculled, opac, colors, W, H, 0.01, scene["far"], convention=convention)
        for name, x, y in zip(a._fields, a, b):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-12, msg=f"{kind}: {name}")


@pytest.mark.parametrize("kind", SCENES)
def test_kernel_tile_size_never_changes_maps_or_gradients(kind, monkeypatch):
    """Every pixel composites the same surfels in the same order whatever the tile
    side, so 4, 8 and 16 pixel tiles give the same maps and gradients."""
    from dytact_core.render import _cpu

    scene = make_scene(kind, seed=3)
    results = []
    for tile in (16, 8, 4):
        monkeypatch.setattr(_cpu, "TILE", tile)
        params, out = _render(scene, "cpu")
        _contract(out).backward()
        results.append((out, {k: p.grad for k, p in params.items()}))
    (ref, ref_grads), others = results[0], results[1:]
    for out, grads in others:
        for name, x, y in zip(ref._fields, ref, out):
            torch.testing.assert_close(y, x, rtol=0, atol=1e-12, msg=f"{kind}: {name}")
        for k in PARAMS:
            torch.testing.assert_close(grads[k], ref_grads[k], rtol=1e-10, atol=1e-12, msg=f"{kind}: d{k}")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind", SCENES)
def test_fused_projection_matches_reference(kind, dtype):
    """The CPU kernel's fused projection (convention "projected") against
    ``project_surfels`` in float64: every field, and the gradients of a random
    contraction of them with respect to means, quats and scales. The kernel
    computes in float64 whatever the input dtype (so float32 inputs are
    compared with the float64 reference: a float32 reference would flip the
    normals of edge-on surfels by its own rounding)."""
    scene = make_scene(kind)
    W, H, far = scene["width"], scene["height"], scene["far"]
    results = []
    for fused in (True, False):
        # The same (dtype-rounded) inputs on both sides.
        dt = dtype if fused else torch.float64
        leaves = {k: scene[k].to(dtype).to(dt).clone().requires_grad_(True) for k in ("means", "quats", "scales")}
        vm, K, opac = (scene[k].to(dtype).to(dt) for k in ("viewmats", "Ks", "opacities"))
        if fused:
            proj = project_cpu(leaves["means"], leaves["quats"], leaves["scales"], opac, vm, K, W, H, 0.01, far)
        else:
            proj = project_surfels(leaves["means"], leaves["quats"], leaves["scales"], opac, vm, K, W, H, 0.01, far)
        fields = [proj.Mu, proj.Mv, proj.means2d, proj.depths, proj.normals]
        # Culled surfels' entries are unused downstream, but both sides keep them finite and equal.
        _contract(fields).backward()
        results.append((proj, {k: t.grad for k, t in leaves.items()}))
    (fast, g_fast), (ref, g_ref) = results
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    for name in ("Mu", "Mv", "means2d", "centres2d", "depths", "normals"):
        a, b = getattr(fast, name).detach(), getattr(ref, name).detach()
        assert a.dtype == dtype
        torch.testing.assert_close(a.double(), b, rtol=tol, atol=tol * float(b.abs().max()), msg=name)
    if dtype == torch.float64:  # float32 centres may round across a pixel boundary
        assert torch.equal(fast.bbox, ref.bbox) and torch.equal(fast.radii, ref.radii)
    for name in ("means", "quats", "scales"):
        assert g_fast[name].dtype == dtype
        assert _rel_err(g_ref[name], g_fast[name].double()) < (1e-10 if dtype == torch.float64 else 1e-6), name


def test_rasterize_uses_the_reference_projection_when_cameras_need_gradients():
    """Gradients reach viewmats and Ks (the fused projection gives them none)."""
    scene = make_scene("overlap")
    vm = scene["viewmats"].clone().requires_grad_(True)
    K = scene["Ks"].clone().requires_grad_(True)
    out = rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["colors"], vm, K,
                    scene["width"], scene["height"], near=0.01, far=scene["far"], backend="cpu")
    _contract([out.colors]).backward()
    assert float(vm.grad.abs().sum()) > 0 and float(K.grad.abs().sum()) > 0


def test_means2d_gradient_is_projected_centre_gradient():
    """means2d.grad equals a finite difference that shifts one splat in the image."""
    scene = make_scene("overlap")
    params, out = _render(scene, "cpu")
    loss = _contract([out.colors])
    loss.backward()
    g = out.means2d.grad[0]
    n = int(torch.argmax(g.norm(dim=-1)))
    proj, opac, colors = _projection_leaves(scene, torch.float64)
    eps = 1e-6

    def shifted(delta):
        m2 = proj.means2d.detach().clone()
        m2[0, n, 0] += delta
        maps = rasterize_cpu(proj._replace(means2d=m2, centres2d=m2), opac, colors, scene["width"],
                             scene["height"], 0.01, scene["far"])
        T = maps.transmittance[..., None]
        return _contract([maps.features[..., :3] + T * scene["background"]])

    with torch.no_grad():
        fd = (shifted(eps) - shifted(-eps)) / (2 * eps)
    assert abs(float(fd) - float(g[n, 0])) < 1e-5 * max(1.0, abs(float(fd)))


def test_empty_scene_renders_background():
    z = torch.zeros((0, 3), dtype=torch.float64)
    bg = torch.tensor([0.5, 0.25], dtype=torch.float64)
    viewmats, Ks = _cameras(2, 8, 6)
    for backend in ("torch", "cpu"):
        out = rasterize(z, torch.zeros((0, 4), dtype=torch.float64), torch.zeros((0, 2), dtype=torch.float64),
                        torch.zeros(0, dtype=torch.float64), torch.zeros((0, 2), dtype=torch.float64),
                        viewmats, Ks, 8, 6, background=bg, backend=backend)
        assert isinstance(out, RenderOutput)
        assert out.colors.shape == (2, 6, 8, 2) and out.radii.shape == (2, 0)
        torch.testing.assert_close(out.colors, bg.expand(2, 6, 8, 2))
        assert float(out.alphas.abs().max()) == 0.0


def test_output_shapes_and_dtypes_float32():
    scene = make_scene("multicam")
    _, out = _render(scene, "cpu", torch.float32)
    C, H, W = 3, scene["height"], scene["width"]
    shapes = {"colors": (C, H, W, 3), "alphas": (C, H, W, 1), "depth_expected": (C, H, W, 1),
              "depth_median": (C, H, W, 1), "normals": (C, H, W, 3), "distortion": (C, H, W, 1),
              "radii": (C, 30), "means2d": (C, 30, 2)}
    for name, shape in shapes.items():
        assert tuple(getattr(out, name).shape) == shape, name
    assert out.colors.dtype == torch.float32 and out.radii.dtype == torch.int32


def test_normals_to_world_rotates_by_camera():
    scene = make_scene("multicam")
    _, out = _render(scene, "cpu")
    world = normals_to_world(out.normals, scene["viewmats"])
    R = scene["viewmats"][1, :3, :3]
    torch.testing.assert_close(world[1], out.normals[1] @ R)
    with pytest.raises(RenderError, match=r"viewmats: shape \(2, 4, 4\), expected \[3, 4, 4\]"):
        normals_to_world(out.normals, scene["viewmats"][:2])


# ---------------------------------------------------------------- entry checks


def _good_args():
    scene = make_scene("overlap")
    args = {k: scene[k] for k in PARAMS}
    args.update(viewmats=scene["viewmats"], Ks=scene["Ks"], width=scene["width"], height=scene["height"])
    return args


@pytest.mark.parametrize(
    "change, pattern",
    [
        (dict(means=torch.zeros(40, 2, dtype=torch.float64)), r"means: shape \(40, 2\), expected \[N, 3\]"),
        (dict(quats=torch.zeros(39, 4, dtype=torch.float64)), r"quats: shape \(39, 4\), expected \[40, 4\]"),
        (dict(scales=torch.ones(40, 3, dtype=torch.float64)), r"scales: shape \(40, 3\)"),
        (dict(opacities=torch.ones(40, 1, dtype=torch.float64)), r"opacities: shape \(40, 1\)"),
        (dict(colors=torch.ones(41, 3, dtype=torch.float64)), r"colors: shape \(41, 3\)"),
        (dict(viewmats=torch.eye(4, dtype=torch.float64)), r"viewmats: shape \(4, 4\)"),
        (dict(Ks=torch.eye(3, dtype=torch.float64)[None].expand(2, 3, 3)), r"Ks: shape \(2, 3, 3\), expected \[1, 3, 3\]"),
        (dict(colors=torch.ones(40, 3, dtype=torch.float32)), r"colors: dtype torch.float32, expected torch.float64"),
        (dict(means=torch.zeros(40, 3, dtype=torch.int64)), r"means: dtype torch.int64"),
        (dict(opacities=torch.full((40,), float("nan"), dtype=torch.float64)), r"opacities: has non-finite"),
        (dict(opacities=torch.full((40,), 1.5, dtype=torch.float64)), r"opacities: value 1.5 at 0 is outside"),
        (dict(quats=torch.zeros(40, 4, dtype=torch.float64)), r"quats: row 0 has zero norm"),
        (dict(width=0), r"width: expected a positive int, got 0"),
        (dict(height=2.5), r"height: expected a positive int, got 2.5"),
        (dict(near=1.0, far=0.5), r"near/far: expected 0 < near < far"),
        (dict(background=torch.ones(4, dtype=torch.float64)), r"background: shape \(4,\), expected \[3\] or \[1, 3\]"),
        (dict(backend="vulkan"), r"backend 'vulkan' is not one of"),
        (dict(convention="centre"), r"convention 'centre' is not one of \('projected', 'gsplat'\)"),
        (dict(means=np.zeros((40, 3))), r"means: expected a torch.Tensor, got ndarray"),
    ],
)
def test_rasterize_rejects_bad_inputs(change, pattern):
    args = _good_args()
    args.update(change)
    with pytest.raises(RenderError, match=pattern):
        rasterize(**args)


def test_device_mismatch_is_rejected():
    args = _good_args()
    args["colors"] = args["colors"].to("meta")
    with pytest.raises(RenderError, match=r"colors: device meta, expected cpu like means"):
        rasterize(**args)


def test_gsplat_backend_without_cuda_is_unavailable():
    if torch.cuda.is_available():
        pytest.skip("CUDA present: the gsplat backend may run here")
    with pytest.raises(KernelUnavailable, match="gsplat"):
        rasterize(**_good_args(), backend="gsplat")


def test_gsplat_backend_refuses_the_projected_convention():
    with pytest.raises(KernelUnavailable, match="computes convention 'gsplat' only, not 'projected'"):
        rasterize(**_good_args(), backend="gsplat", convention="projected")


def test_conventions_differ_only_where_documented():
    """Far from edges, the conventions agree where the filter centre does not
    matter: fronto-parallel surfels (the two centres coincide) with o < 0.99."""
    scene = make_scene("deep")
    _, a = _render(scene, "cpu", convention="projected")
    _, b = _render(scene, "cpu", convention="gsplat")
    for m in ("colors", "alphas", "normals"):
        torch.testing.assert_close(getattr(a, m), getattr(b, m), rtol=0, atol=1e-6, msg=m)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the gsplat backend needs CUDA")
def test_gsplat_backend_matches_cpu_kernel_on_colour_and_alpha():
    pytest.importorskip("gsplat")
    scene = make_scene("overlap")
    _, cpu = _render(scene, "cpu", torch.float32, convention="gsplat")
    params = {k: scene[k].float().cuda() for k in PARAMS}
    out = rasterize(**params, viewmats=scene["viewmats"].float().cuda(), Ks=scene["Ks"].float().cuda(),
                    width=scene["width"], height=scene["height"], background=scene["background"].float().cuda(),
                    backend="gsplat")
    # The same function (convention "gsplat") except gsplat's tile culling,
    # which can drop a fringe of a few 1/255 (see _gsplat); bench/gpu_check.py
    # measures the whole difference.
    torch.testing.assert_close(out.alphas.cpu(), cpu.alphas.detach(), atol=3e-2, rtol=0)
    torch.testing.assert_close(out.colors.cpu(), cpu.colors.detach(), atol=3e-2, rtol=0)


def test_kernels_compile_without_a_writable_cache(monkeypatch):
    """numba refuses cache=True where no cache directory is usable: fall back."""
    from dytact_core.render import _cpu

    real_njit = _cpu.numba.njit
    calls = []

    def njit(cache=False, **options):
        calls.append(cache)
        if cache:
            raise RuntimeError("cannot cache function 'f': no locator available")
        return real_njit(cache=False, **options)

    monkeypatch.setattr(_cpu.numba, "njit", njit)

    def add_one(x):
        return x + 1

    assert _cpu._jit()(add_one)(1) == 2
    assert calls == [True, False]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cpu_backends_refuse_cuda_tensors():
    args = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in _good_args().items()}
    with pytest.raises(KernelUnavailable, match="runs on CPU tensors; got device cuda"):
        rasterize(**args, backend="cpu")
