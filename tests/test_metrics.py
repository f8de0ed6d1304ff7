from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from dytact_core.cameras import Camera, intrinsics, look_at
from dytact_core.errors import ConfigError
from dytact_core.metrics import (
    binary_iou_f1,
    manus_contact_metrics,
    psnr,
    render_vertex_values,
    ssim,
    vertex_contact_metrics,
)


def _pair(shape=(32, 40, 3), seed=0):
    rng = np.random.default_rng(seed)
    a = rng.random(shape)
    return a, np.clip(a + 0.1 * rng.normal(size=shape), 0, 1)


def test_psnr_matches_skimage():
    a, b = _pair()
    assert psnr(b, a) == pytest.approx(peak_signal_noise_ratio(a, b, data_range=1.0), rel=1e-12)
    assert psnr(torch.from_numpy(b * 255), a * 255, data_range=255.0) == pytest.approx(
        peak_signal_noise_ratio(a * 255, b * 255, data_range=255.0), rel=1e-12
    )
    assert psnr(a, a) == math.inf


@pytest.mark.parametrize("shape", [(32, 40, 3), (11, 11, 1), (20, 17)])
def test_ssim_matches_skimage(shape):
    a, b = _pair(shape, seed=1)
    ref = structural_similarity(
        a, b, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
        channel_axis=-1 if len(shape) == 3 else None,
    )
    assert ssim(a, b) == pytest.approx(ref, abs=1e-10)


def test_ssim_data_range():
    a, b = _pair(seed=2)
    ref = structural_similarity(a * 255, b * 255, data_range=255.0, gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False, channel_axis=-1)
    assert ssim(a * 255, b * 255, data_range=255.0) == pytest.approx(ref, abs=1e-10)


def test_binary_iou_f1_by_hand():
    p = np.array([1, 1, 0, 0, 1], bool)
    g = np.array([1, 0, 0, 1, 1], bool)
    # TP 2, |P| 3, |G| 3: IoU 2/4, F1 4/6.
    assert binary_iou_f1(p, g) == pytest.approx((0.5, 2 / 3))
    assert binary_iou_f1(np.zeros(3), np.zeros(3)) == (1.0, 1.0)
    iou, f1 = binary_iou_f1(np.zeros(3), np.zeros(3), both_empty=math.nan)
    assert math.isnan(iou) and math.isnan(f1)
    assert binary_iou_f1(np.ones(3), np.zeros(3)) == (0.0, 0.0)


def test_vertex_metrics_clip_and_threshold():
    pred = np.array([2.0, 0.5, 0.49, 0.0])
    gt = np.array([0.6, 0.0, 0.7, 0.0])
    # Binarized: pred [1, 1, 0, 0], gt [1, 0, 1, 0]: TP 1, |P| 2, |G| 2.
    assert vertex_contact_metrics(pred, gt) == pytest.approx({"iou": 1 / 3, "f1": 0.5})


def _camera(w=24, h=20, eye=(0.0, -0.3, 0.05)):
    return look_at("eval", eye, (0, 0, 0), intrinsics(40.0, w, h), w, h)


def _render_reference(verts, faces, values, cam):
    """Every pixel against every face: barycentrics of all pairs, nearest covering face wins."""
    uv, z = cam.project(verts)
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    p = np.stack([xs + 0.5, ys + 0.5], -1).reshape(-1, 1, 2)
    a, b, c = uv[faces[:, 0]][None], uv[faces[:, 1]][None], uv[faces[:, 2]][None]

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    area = cross(b - a, c - a)
    w0 = cross(b - p, c - p) / area
    w1 = cross(c - p, a - p) / area
    w2 = 1 - w0 - w1
    bary = np.stack([w0, w1, w2], -1)  # [HW, F, 3]
    zf = z[faces][None]
    inside = np.all(bary >= -1e-9, -1)
    inv_z = (bary / zf).sum(-1)
    depth = np.where(inside, 1 / inv_z, np.inf)
    best = depth.argmin(1)
    hit = np.isfinite(depth.min(1))
    rows = np.arange(len(best))
    val = (bary[rows, best] * values[faces[best]] / zf[0, best]).sum(-1) / inv_z[rows, best]
    return np.where(hit, val, 0.0).reshape(cam.height, cam.width), hit.reshape(cam.height, cam.width)


def test_render_matches_brute_force_reference():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    values = np.random.default_rng(0).random(len(verts))
    cam = _camera()
    image, coverage = render_vertex_values(verts, faces, values, cam, return_coverage=True)
    ref_image, ref_cov = _render_reference(verts, faces, values, cam)
    assert np.array_equal(coverage, ref_cov) and coverage.sum() > 50 and not coverage.all()
    np.testing.assert_allclose(image, ref_image, atol=1e-12)


def test_render_several_maps_at_once():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    values = np.random.default_rng(1).random((len(verts), 2))
    cam = _camera()
    both = render_vertex_values(verts, faces, values, cam)
    assert both.shape == (cam.height, cam.width, 2)
    for d in range(2):
        np.testing.assert_array_equal(both[..., d], render_vertex_values(verts, faces, values[:, d], cam))


def test_render_single_triangle_by_hand():
    # Fronto-parallel triangle at depth 1 with f = 10: pixel-space linear values are exact.
    K = np.array([[10.0, 0, 5.0], [0, 10.0, 5.0], [0, 0, 1]])
    cam = Camera("c", K, np.eye(3), np.zeros(3), 10, 10)
    verts = np.array([[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [-0.5, 0.5, 1.0]])
    values = np.array([0.0, 1.0, 0.0])  # = (x - 0) / 10 in pixels
    image, cov = render_vertex_values(verts, [[0, 1, 2]], values, cam, return_coverage=True)
    ys, xs = np.nonzero(cov)
    assert cov.sum() == 55  # pixel centres with x + y <= 9 (edge pixels included)
    np.testing.assert_allclose(image[ys, xs], (xs + 0.5) / 10.0, atol=1e-12)
    assert np.all(image[~cov] == 0)


def test_render_behind_camera_is_empty():
    cam = _camera()
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    image = render_vertex_values(mesh.vertices + np.array([0.0, -1.0, 0.0]), mesh.faces, np.ones(len(mesh.vertices)), cam)
    assert np.count_nonzero(image) == 0


def test_manus_metrics_by_hand_and_empty_views():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    verts, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    gt = (verts[:, 2] > 0.02).astype(float)  # a cap at the top
    front, back = _camera(40, 40, (0, -0.3, 0.3)), _camera(40, 40, (0, 0.0, -0.3))
    same = manus_contact_metrics(gt * 3.0, gt, verts, faces, [front])
    assert same["iou"] == 1.0 and same["f1"] == 1.0 and same["vertex_f1"] == 1.0
    # The bottom camera sees no part of the cap in either map: that view is left out of the average.
    res = manus_contact_metrics(gt, gt, verts, faces, [front, back])
    assert math.isnan(res["per_view_iou"][1]) and res["iou"] == 1.0
    none = manus_contact_metrics(np.zeros(len(verts)), np.zeros(len(verts)), verts, faces, [front])
    assert none["iou"] == 1.0 and none["vertex_iou"] == 1.0
    # Against a direct per-view computation on the rendered masks.
    pred = (verts[:, 0] > 0.0).astype(float)
    res = manus_contact_metrics(pred, gt, verts, faces, [front])
    p = render_vertex_values(verts, faces, pred, front) >= 0.5
    g = render_vertex_values(verts, faces, gt, front) >= 0.5
    tp = np.count_nonzero(p & g)
    assert res["iou"] == pytest.approx(tp / (p.sum() + g.sum() - tp))
    assert res["f1"] == pytest.approx(2 * tp / (p.sum() + g.sum()))
    assert 0 < res["f1"] < 1


def test_metric_errors():
    with pytest.raises(ConfigError, match="image shapes differ"):
        psnr(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(ConfigError, match="at least 11 x 11"):
        ssim(np.zeros((10, 12)), np.zeros((10, 12)))
    with pytest.raises(ConfigError, match="mask shapes differ"):
        binary_iou_f1(np.zeros(3), np.zeros(4))
    with pytest.raises(ConfigError, match=r"values must be \[3\] or \[3, D\]"):
        render_vertex_values(np.zeros((3, 3)), [[0, 1, 2]], np.zeros(2), _camera())
    with pytest.raises(ConfigError, match="no evaluation cameras"):
        manus_contact_metrics(np.zeros(3), np.zeros(3), np.zeros((3, 3)), [[0, 1, 2]], [])
    with pytest.raises(ConfigError, match=r"expected two \[V\] maps"):
        vertex_contact_metrics(np.zeros(3), np.zeros(4))


def test_more_metric_errors():
    with pytest.raises(ConfigError, match=r"image must be \[H, W\] or \[H, W, D\]"):
        psnr(np.zeros(4), np.zeros(4))
    with pytest.raises(ConfigError, match="ssim: image shapes differ"):
        ssim(np.zeros((12, 12)), np.zeros((12, 13)))
    with pytest.raises(ConfigError, match="data_range must be positive"):
        ssim(np.zeros((12, 12)), np.zeros((12, 12)), data_range=0.0)
    with pytest.raises(ConfigError, match=r"vertices must be \[V, 3\]"):
        render_vertex_values(np.zeros((3, 2)), [[0, 1, 2]], np.zeros(3), _camera())
    with pytest.raises(ConfigError, match=r"faces must be \[F, 3\]"):
        render_vertex_values(np.zeros((3, 3)), [0, 1, 2], np.zeros(3), _camera())
    with pytest.raises(ConfigError, match=r"manus_contact_metrics: expected two \[V\] maps"):
        manus_contact_metrics(np.zeros(3), np.zeros(4), np.zeros((3, 3)), [[0, 1, 2]], [_camera()])
