from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage

from dytact_core.errors import ConfigError
from dytact_core.losses import (
    mesh_vertex_normals,
    penetration_loss,
    temporal_smoothness,
    SSIM_C1,
    SSIM_C2,
    LossWeights,
    combine_losses,
    depth_to_normals,
    distortion_loss,
    gaussian_window,
    isotropy_loss,
    l1_loss,
    mask_loss,
    normal_consistency_loss,
    photometric_loss,
    position_regularizer,
    scale_regularizer,
    ssim_map,
    visible_from_radii,
)


def _ssim_reference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM map with scipy's correlate and zero padding, one channel at a time."""
    win = gaussian_window(11, 1.5, torch.float64).numpy()
    out = np.zeros_like(a)
    for ch in range(a.shape[-1]):
        x, y = a[..., ch], b[..., ch]

        def blur(t):
            return ndimage.correlate(t, win, mode="constant", cval=0.0)

        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
        out[..., ch] = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / (
            (mx**2 + my**2 + SSIM_C1) * (sxx + syy + SSIM_C2)
        )
    return out


def test_gaussian_window_by_hand():
    w = gaussian_window(3, 1.0, torch.float64)
    g = np.exp(-np.array([1.0, 0.0, 1.0]) / 2)
    g /= g.sum()
    np.testing.assert_allclose(w.numpy(), np.outer(g, g))


def test_ssim_same_padding_matches_scipy_reference():
    rng = np.random.default_rng(0)
    a, b = rng.random((17, 13, 3)), rng.random((17, 13, 3))
    ours = ssim_map(torch.from_numpy(a), torch.from_numpy(b))[0].numpy()
    np.testing.assert_allclose(ours, _ssim_reference(a, b), atol=1e-10)


def _ssim_autograd(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The SSIM map as plain differentiable tensor ops (a 2D window, zero "same"
    padding): the slow twin whose autograd gradient the fast backward must match."""
    win = gaussian_window(11, 1.5, a.dtype)
    d = a.shape[-1]
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)

    def blur(t):
        return torch.nn.functional.conv2d(t, win.expand(d, 1, 11, 11), padding=5, groups=d)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    out = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx**2 + my**2 + SSIM_C1) * (sxx + syy + SSIM_C2))
    return out.permute(0, 2, 3, 1)


@pytest.mark.parametrize("grad_of", ["render", "both"])
def test_ssim_backward_matches_autograd_of_the_plain_formula(grad_of):
    gen = torch.Generator().manual_seed(1)
    a = torch.rand((2, 19, 23, 3), generator=gen, dtype=torch.float64)
    b = (a + 0.3 * torch.rand(a.shape, generator=gen, dtype=torch.float64)).clamp(0, 1)
    weight = torch.rand(a.shape, generator=gen, dtype=torch.float64)
    grads = []
    for fn in (ssim_map, _ssim_autograd):
        x, y = a.clone().requires_grad_(True), b.clone().requires_grad_(grad_of == "both")
        out = fn(x, y)
        (out * weight).sum().backward()
        grads.append((out.detach(), x.grad, y.grad))
    (fast, gx, gy), (ref, rx, ry) = grads
    torch.testing.assert_close(fast, ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(gx, rx, rtol=1e-9, atol=1e-12)
    if grad_of == "both":
        torch.testing.assert_close(gy, ry, rtol=1e-9, atol=1e-12)
    else:
        assert gy is None


def test_ssim_gradcheck():
    gen = torch.Generator().manual_seed(2)
    a = torch.rand((1, 7, 6, 2), generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.rand((1, 7, 6, 2), generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: ssim_map(x, y), (a, b), eps=1e-6, atol=1e-7)


def test_ssim_float32_gradient_matches_float64():
    gen = torch.Generator().manual_seed(3)
    a = torch.rand((1, 32, 30, 3), generator=gen, dtype=torch.float64)
    b = (a + 0.2 * torch.rand(a.shape, generator=gen, dtype=torch.float64)).clamp(0, 1)
    grads = []
    for dtype in (torch.float32, torch.float64):
        x = a.to(dtype).requires_grad_(True)
        ssim_map(x, b.to(dtype)).mean().backward()
        grads.append(x.grad.double())
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-3, atol=1e-7)


def test_ssim_of_constant_images_by_hand():
    a, b = 0.3, 0.7
    ours = ssim_map(torch.full((1, 11, 11, 1), a, dtype=torch.float64), torch.full((1, 11, 11, 1), b, dtype=torch.float64),
                    padding="valid")
    assert ours.shape == (1, 1, 1, 1)
    # Zero variances: SSIM = (2ab + C1) / (a^2 + b^2 + C1).
    np.testing.assert_allclose(float(ours), (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1), rtol=1e-9)


def test_l1_and_photometric_by_hand():
    render = torch.zeros(1, 2, 2, 1, dtype=torch.float64)
    target = torch.tensor([[[[1.0], [0.0]], [[0.5], [0.0]]]], dtype=torch.float64)
    assert float(l1_loss(render, target)) == pytest.approx(1.5 / 4)
    mask = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]], dtype=torch.float64)
    assert float(l1_loss(render, target, mask)) == pytest.approx(1.5 / 2)
    ssim = _ssim_reference(render[0].numpy(), target[0].numpy())
    expected = 0.8 * 1.5 / 2 + 0.2 * (1 - (ssim[0, 0, 0] + ssim[1, 0, 0]) / 2)
    assert float(photometric_loss(render, target, mask)) == pytest.approx(expected, rel=1e-9)
    same = torch.rand(1, 12, 12, 3)
    assert float(photometric_loss(same, same)) == pytest.approx(0.0, abs=1e-6)


def test_distortion_loss_is_the_mean():
    d = torch.arange(6.0).reshape(1, 2, 3, 1)
    assert float(distortion_loss(d)) == pytest.approx(2.5)
    assert float(distortion_loss(d, torch.tensor([[[1.0, 0, 0], [0, 0, 1.0]]]))) == pytest.approx(2.5)


def test_mask_loss_by_hand():
    alphas = torch.tensor([0.0, 0.25, 1.0, 0.5]).reshape(1, 2, 2, 1)
    mask = torch.tensor([0.0, 1.0, 1.0, 0.0]).reshape(1, 2, 2, 1)
    assert float(mask_loss(alphas, mask)) == pytest.approx((0 + 0.75 + 0 + 0.5) / 4)
    assert float(mask_loss(mask, mask)) == 0.0
    with pytest.raises(ConfigError, match="mask_loss: shapes differ"):
        mask_loss(alphas, mask[:, :1])


def test_depth_to_normals_fronto_parallel_and_tilted_plane():
    K = torch.tensor([[50.0, 0, 8.0], [0, 40.0, 6.0], [0, 0, 1]], dtype=torch.float64)
    n = depth_to_normals(torch.full((12, 16, 1), 2.0, dtype=torch.float64), K)
    torch.testing.assert_close(n[1:-1, 1:-1], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand(10, 14, 3))
    assert torch.count_nonzero(n[0]) == 0 and torch.count_nonzero(n[:, -1]) == 0
    # Plane m . X = c with m = normalize(0.3, -0.2, -1), c = -2: depth along each ray is c / (m . ray).
    m = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    m = m / m.norm()
    ys, xs = torch.meshgrid(torch.arange(12.0, dtype=torch.float64) + 0.5,
                            torch.arange(16.0, dtype=torch.float64) + 0.5, indexing="ij")
    rays = torch.stack([(xs - 8.0) / 50.0, (ys - 6.0) / 40.0, torch.ones_like(xs)], dim=-1)
    depth = (-2.0 / (rays @ m))[..., None]
    n = depth_to_normals(torch.stack([depth, depth]), K.expand(2, 3, 3))
    # m points towards the camera (m . X = -2 < 0 at the plane), the convention of depth_to_normals.
    torch.testing.assert_close(n[:, 1:-1, 1:-1], m.expand(2, 10, 14, 3))


def test_normal_consistency_by_hand():
    K = torch.tensor([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
    depth = torch.full((1, 3, 3, 1), 1.0)
    alphas = torch.full((1, 3, 3, 1), 0.5)
    normals = torch.zeros(1, 3, 3, 3)
    normals[0, 1, 1] = torch.tensor([0.0, 0.6, -0.8])
    # Only the centre has a depth normal (0, 0, -1): 1 - 0.5 * 0.8 there, 1 at the 8 border pixels.
    expected = (8 * 1.0 + (1 - 0.4)) / 9
    assert float(normal_consistency_loss(normals, depth, alphas, K[None])) == pytest.approx(expected)
    # The same normal given in the world frame of a camera rotated 90 degrees about x.
    rot = torch.tensor([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    view = torch.eye(4)
    view[:3, :3] = rot
    world = normals.clone()
    world[0, 1, 1] = rot.T @ normals[0, 1, 1]
    assert float(normal_consistency_loss(world, depth, alphas, K[None], view[None])) == pytest.approx(expected)


def test_normal_consistency_gradient_reaches_depth_not_alpha():
    K = torch.tensor([[10.0, 0, 2.0], [0, 10.0, 2.0], [0, 0, 1]])
    depth = (1.0 + 0.1 * torch.rand(1, 4, 4, 1)).requires_grad_(True)
    alphas = torch.rand(1, 4, 4, 1, requires_grad=True)
    normals = torch.randn(1, 4, 4, 3, requires_grad=True)
    normal_consistency_loss(normals, depth, alphas, K[None]).backward()
    assert depth.grad.abs().sum() > 0 and normals.grad.abs().sum() > 0
    assert alphas.grad is None


def test_rigging_regularizers_by_hand():
    x = torch.tensor([[3.0, 4.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 2.0]])
    visible = torch.tensor([True, True, False])
    assert float(position_regularizer(x, visible)) == pytest.approx((4.0 + 0.0) / 2)
    assert float(position_regularizer(x)) == pytest.approx((4.0 + 0.0 + 1.0) / 3)
    s = torch.log(torch.tensor([[1.0, 0.5], [0.7, 0.1]]))
    assert float(scale_regularizer(s)) == pytest.approx((0.4 + 0.0 + 0.1 + 0.0) / 4)
    assert float(scale_regularizer(s, torch.tensor([False, True]))) == pytest.approx(0.1 / 2)
    zero = position_regularizer(x.requires_grad_(True), torch.zeros(3, dtype=torch.bool))
    assert float(zero.detach()) == 0.0 and zero.requires_grad
    radii = torch.tensor([[0, 3, 0], [0, 0, 1]])
    assert visible_from_radii(radii).tolist() == [False, True, True]


def test_isotropy_by_hand():
    s = torch.tensor([[1.0, 2.0], [3.0, 3.0], [0.4, 1.0]])
    assert float(isotropy_loss(s)) == pytest.approx(((0.5 - 0.4) ** 2 + 0.6**2 + 0.0) / 3)
    assert float(isotropy_loss(s, torch.tensor([False, True, False]))) == pytest.approx(0.36)
    assert float(isotropy_loss(s, torch.zeros(3, dtype=torch.bool))) == 0.0


def test_loss_weights_defaults_and_warmup():
    w = LossWeights()
    assert (w.rgb, w.distortion, w.normal, w.position, w.scale, w.isotropy) == (1, 100, 0.005, 0.01, 1, 0.1)
    assert w.start_step("normal", 30000) == 7000 and w.start_step("distortion", 30000) == 3000
    assert w.weight("normal", 7000, 30000) == 0.0 and w.weight("normal", 7001, 30000) == 0.005
    assert w.start_step("normal", 300) == 70 and w.weight("rgb", 0, 300) == 1.0
    total, logged = combine_losses(
        {"rgb": torch.tensor(0.5), "distortion": torch.tensor(0.01), "isotropy": torch.tensor(2.0)}, w, 10, 300
    )
    # Distortion starts after step 30 of 300: off at step 10.
    assert float(total) == pytest.approx(0.5 + 0.2) and logged["distortion"] == 0.0
    total, _ = combine_losses({"distortion": torch.tensor(0.01)}, w, 31, 300)
    assert float(total) == pytest.approx(1.0)


def test_loss_errors():
    with pytest.raises(ConfigError, match="unknown loss term 'colour'"):
        combine_losses({"colour": torch.tensor(1.0)}, LossWeights(), 0, 10)
    with pytest.raises(ConfigError, match="no loss terms"):
        combine_losses({}, LossWeights(), 0, 10)
    with pytest.raises(ConfigError, match="'normal' must be >= 0"):
        LossWeights(normal=-1.0)
    with pytest.raises(ConfigError, match="'normal_start' must be <= 1"):
        LossWeights(normal_start=2.0)
    with pytest.raises(ConfigError, match="image shapes differ"):
        l1_loss(torch.zeros(2, 2, 3), torch.zeros(2, 3, 3))
    with pytest.raises(ConfigError, match="does not match image shape"):
        l1_loss(torch.zeros(2, 2, 3), torch.zeros(2, 2, 3), torch.zeros(3, 3))
    with pytest.raises(ConfigError, match=r"mask must be bool \[2\]"):
        isotropy_loss(torch.ones(2, 2), torch.ones(2))
    with pytest.raises(ConfigError, match=r"depth must be \[H, W, 1\]"):
        depth_to_normals(torch.zeros(3, 3), torch.eye(3))
    with pytest.raises(ConfigError, match="padding must be"):
        ssim_map(torch.zeros(3, 3, 1), torch.zeros(3, 3, 1), padding="full")
    with pytest.raises(ConfigError, match=r"viewmats must be \[1, 4, 4\]"):
        normal_consistency_loss(torch.zeros(1, 3, 3, 3), torch.ones(1, 3, 3, 1), torch.ones(1, 3, 3, 1),
                                torch.eye(3)[None], torch.eye(3)[None])
    assert math.isfinite(float(scale_regularizer(torch.zeros(0, 2))))


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: gaussian_window(4), "size must be odd and positive"),
        (lambda: l1_loss(torch.zeros(3), torch.zeros(3)), r"expected \[B, H, W, D\] or \[H, W, D\]"),
        (lambda: ssim_map(torch.zeros(4, 4, 1), torch.zeros(4, 5, 1)), "ssim: image shapes differ"),
        (lambda: depth_to_normals(torch.ones(3, 3, 1), torch.eye(4)), r"K must be \[3, 3\] or \[1, 3, 3\]"),
        (lambda: normal_consistency_loss(torch.zeros(1, 3, 3, 3), torch.ones(1, 3, 4, 1), torch.ones(1, 3, 3, 1),
                                         torch.eye(3)[None]), r"expected normals \[C, H, W, 3\]"),
        (lambda: visible_from_radii(torch.ones(3)), r"radii must be \[C, N\]"),
        (lambda: position_regularizer(torch.zeros(3, 2)), r"local_means must be \[N, 3\]"),
        (lambda: scale_regularizer(torch.zeros(3, 3)), r"local_log_scales must be \[N, 2\]"),
        (lambda: isotropy_loss(torch.zeros(3, 3)), r"scales must be \[N, 2\]"),
    ],
)
def test_more_loss_errors(call, match):
    with pytest.raises(ConfigError, match=match):
        call()


# -- non-penetration and temporal prior ------------------------------------------
def _box_mesh(half: float = 0.01):
    box = trimesh.creation.box(extents=(2 * half,) * 3)
    return torch.from_numpy(np.asarray(box.vertices)).float(), torch.from_numpy(np.asarray(box.faces)).long()


def test_mesh_vertex_normals_point_outward():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.02)
    v = torch.from_numpy(np.asarray(sphere.vertices)).double()
    n = mesh_vertex_normals(v, torch.from_numpy(np.asarray(sphere.faces)).long())
    # On a sphere about the origin the outward normal is the position's direction;
    # the facets' unequal areas tilt the weighted sum by up to about 1.5 degrees.
    torch.testing.assert_close(n, v / v.norm(dim=-1, keepdim=True), atol=3e-2, rtol=0)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(len(v), dtype=torch.float64))


def test_penetration_loss_by_hand():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    v = torch.from_numpy(np.asarray(sphere.vertices)).double()
    f = torch.from_numpy(np.asarray(sphere.faces)).long()
    n = mesh_vertex_normals(v, f)
    # Through a vertex: 2 mm inside, 1 mm outside, and one point too far to judge.
    vid = 5
    d = n[vid]
    pts = torch.stack([v[vid] - 0.002 * d, v[vid] + 0.001 * d, v[vid] + 0.05 * d]).requires_grad_(True)
    loss = penetration_loss(pts, v, n, radius=0.006, scale=0.004)
    # Mean over the two judged points of the depth inside (2 mm and 0) in units of 4 mm.
    torch.testing.assert_close(loss, torch.tensor(0.002 / 2 / 0.004, dtype=torch.float64), atol=1e-9, rtol=0)
    loss.backward()
    # Only the inside point is pushed, outward along the normal.
    assert float(pts.grad[0] @ d) < 0 and torch.count_nonzero(pts.grad[1:]) == 0
    # With a 1.5 mm margin only the 0.5 mm beyond it counts.
    margin = penetration_loss(pts.detach(), v, n, radius=0.006, scale=0.004, margin=0.0015)
    torch.testing.assert_close(margin, torch.tensor(0.0005 / 2 / 0.004, dtype=torch.float64), atol=1e-9, rtol=0)
    # Weighted (opacities): each judged point's depth times its weight, over the same two points.
    w = torch.tensor([0.25, 0.9, 1.0], dtype=torch.float64, requires_grad=True)
    weighted = penetration_loss(pts.detach(), v, n, radius=0.006, scale=0.004, weights=w)
    torch.testing.assert_close(weighted, torch.tensor(0.25 * 0.002 / 2 / 0.004, dtype=torch.float64),
                               atol=1e-9, rtol=0)
    assert not weighted.requires_grad  # the weights steer the points, they are not pushed themselves


def _penetration_brute(points, vertices, normals, radius, scale, margin, weights):
    """Every point against every vertex (no box prefilter): the slow twin."""
    with torch.no_grad():
        dist, idx = torch.cdist(points.detach(), vertices.detach()).min(dim=1)
        near = dist < radius
    signed = ((points[near] - vertices[idx[near]]) * normals[idx[near]]).sum(-1)
    depth = torch.relu(-signed - margin)
    if weights is not None:
        depth = depth * weights.detach()[near]
    return depth.mean() / scale


@pytest.mark.parametrize("weighted", [False, True])
def test_penetration_loss_matches_all_pairs_reference(weighted):
    gen = torch.Generator().manual_seed(4)
    verts = torch.rand((300, 3), generator=gen, dtype=torch.float64) * 0.05
    normals = torch.nn.functional.normalize(torch.randn((300, 3), generator=gen, dtype=torch.float64), dim=1)
    # Points around the mesh and far outside its box, some within the radius.
    pts = torch.rand((2000, 3), generator=gen, dtype=torch.float64) * 0.2 - 0.075
    weights = torch.rand(2000, generator=gen, dtype=torch.float64) if weighted else None
    results = []
    for fn in (penetration_loss, _penetration_brute):
        p, v = pts.clone().requires_grad_(True), verts.clone().requires_grad_(True)
        loss = fn(p, v, normals, 0.006, 0.004, 0.001, weights)
        loss.backward()
        results.append((loss.detach(), p.grad, v.grad))
    assert float(results[1][0]) > 0  # some points are judged, so the check has teeth
    for fast, ref in zip(*results):
        torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-15)


def test_penetration_loss_empty_and_outside_are_zero_with_a_graph():
    v, f = _box_mesh()
    n = mesh_vertex_normals(v, f)
    far = torch.full((4, 3), 1.0, requires_grad=True)
    for pts in (far, far[:0]):
        loss = penetration_loss(pts, v, n, radius=0.006, scale=0.004)
        assert float(loss.detach()) == 0.0 and loss.requires_grad
    with pytest.raises(ConfigError, match=r"penetration_loss: expected points \[M, 3\]"):
        penetration_loss(far[:, :2], v, n, 0.006, 0.004)


def test_temporal_smoothness_by_hand():
    x = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    # Squared steps 1 and 4, mean 2.5.
    assert float(temporal_smoothness(x)) == pytest.approx(2.5)
    assert float(temporal_smoothness(x[:1])) == 0.0
    with pytest.raises(ConfigError, match=r"temporal_smoothness: values must be \[T, D\]"):
        temporal_smoothness(torch.zeros(3))
