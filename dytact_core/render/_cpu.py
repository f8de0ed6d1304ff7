"""Fast CPU twin of ``_torch._rasterize_torch``: tiled numba kernels.

Pipeline per call (all cameras at once):
1. bin: every visible surfel is listed in each tile (TILE x TILE pixels, 8 x 8)
   its bounding box touches (one intersection per surfel and tile);
2. sort: each tile's list by centre depth, stable, so ties keep index order
   exactly like the reference's stable sort;
3. forward: parallel over (camera, tile); each pixel composites its tile's
   list front to back and stops early; it keeps only its final transmittance,
   the end of its list, its median contributor and two distortion sums;
4. backward: the same traversal back to front, recovering T before each
   surfel as T_after / (1 - alpha) (3DGS/gsplat), so memory is linear in
   pixels plus intersections, never pixels times surfels. Gradients go to a
   per-intersection buffer that only its tile's thread writes (no races),
   then ``index_add_`` reduces them per surfel.

The ``gsplat`` flag selects that convention (filter centre, clamp, centre
depth, gsplat's distortion; see ``_torch``) at run time, in the same kernels.
The kernels compute in float64 whatever the input dtype, so they compile
once. They are compiled on first use and cached on disk by numba
(``cache=True``); where no cache directory is writable they are compiled in
every process instead.
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch
from torch import Tensor

from dytact_core.render._project import ALPHA_MIN, Projection
from dytact_core.render._torch import ALPHA_MAX, ALPHA_MAX_GSPLAT, MEDIAN_T, T_MIN, RasterMaps

# Tile side in pixels, read at each call (bench/fit_step.py --tiles compares sizes).
# 8 against 16: the same images (every pixel composites the same surfels in
# the same order), and each pixel walks a shorter list.
TILE = 8
# Columns of the per-intersection gradient buffer (colour channels follow).
_G_MU, _G_MV, _G_M2, _G_F2, _G_Z, _G_N, _G_O, _G_COL = 0, 3, 6, 8, 10, 11, 14, 15


def _jit(**options):
    """numba.njit with an on-disk cache, or without one where none is writable."""

    def wrap(fn):
        try:
            return numba.njit(cache=True, **options)(fn)
        except RuntimeError:
            # numba raises this at decoration when no cache locator is usable.
            return numba.njit(cache=False, **options)(fn)

    return wrap


@_jit()
def _bin_tiles(bbox, tiles_x, tiles_y, tile):
    """Tile lists: offsets [C * tiles + 1] and surfel ids, in index order per tile."""
    C, N = bbox.shape[0], bbox.shape[1]
    n_tiles = tiles_x * tiles_y
    counts = np.zeros(C * n_tiles + 1, np.int64)
    for c in range(C):
        for n in range(N):
            x0, x1, y0, y1 = bbox[c, n, 0], bbox[c, n, 1], bbox[c, n, 2], bbox[c, n, 3]
            if x0 >= x1 or y0 >= y1:
                continue
            for ty in range(y0 // tile, (y1 - 1) // tile + 1):
                for tx in range(x0 // tile, (x1 - 1) // tile + 1):
                    counts[c * n_tiles + ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    ids = np.empty(offsets[-1], np.int64)
    cursor = offsets[:-1].copy()
    for c in range(C):
        for n in range(N):
            x0, x1, y0, y1 = bbox[c, n, 0], bbox[c, n, 1], bbox[c, n, 2], bbox[c, n, 3]
            if x0 >= x1 or y0 >= y1:
                continue
            for ty in range(y0 // tile, (y1 - 1) // tile + 1):
                for tx in range(x0 // tile, (x1 - 1) // tile + 1):
                    job = c * n_tiles + ty * tiles_x + tx
                    ids[cursor[job]] = n
                    cursor[job] += 1
    return offsets, ids


@_jit(parallel=True)
def _sort_tiles(offsets, ids, depths, n_tiles):
    """Sort each tile's list by centre depth in place (stable merge sort)."""
    for job in numba.prange(offsets.shape[0] - 1):
        start, end = offsets[job], offsets[job + 1]
        if end - start < 2:
            continue
        c = job // n_tiles
        seg = ids[start:end].copy()
        keys = np.empty(end - start, np.float64)
        for i in range(end - start):
            keys[i] = depths[c, seg[i]]
        order = np.argsort(keys, kind="mergesort")
        for i in range(end - start):
            ids[start + i] = seg[order[i]]


@_jit()
def _evaluate(px, py, Mu, Mv, m2, f2, depths, opac, c, n, near, gsplat, alpha_max):
    """One surfel at one pixel, exactly as ``_torch._composite`` does it.

    ``gsplat`` selects that convention (centre depth, skip where p_z = 0).
    Returns (valid, alpha, unclamped alpha, depth, use3d, u, v, p_z, h_u, h_v).
    """
    zc = depths[c, n]
    # h_u = px c - a, h_v = py c - b with a, b, c the x, y, z rows of K WH.
    cu, cv = Mu[c, n, 2], Mv[c, n, 2]
    hux, huy, huz = px * cu - Mu[c, n, 0], px * cv - Mv[c, n, 0], px * zc - m2[c, n, 0] * zc
    hvx, hvy, hvz = py * cu - Mu[c, n, 1], py * cv - Mv[c, n, 1], py * zc - m2[c, n, 1] * zc
    p_x = huy * hvz - huz * hvy
    p_y = huz * hvx - hux * hvz
    p_z = hux * hvy - huy * hvx
    dx, dy = f2[c, n, 0] - px, f2[c, n, 1] - py
    rho2d = 2.0 * (dx * dx + dy * dy)
    u = 0.0
    v = 0.0
    use3d = False
    if p_z != 0.0:
        u, v = p_x / p_z, p_y / p_z
        use3d = u * u + v * v <= rho2d
    rho = u * u + v * v if use3d else rho2d
    depth = u * Mu[c, n, 2] + v * Mv[c, n, 2] + zc if use3d and not gsplat else zc
    raw = opac[n] * math.exp(-0.5 * rho)
    alpha = min(raw, alpha_max)
    valid = alpha >= ALPHA_MIN and depth > near and (p_z != 0.0 or not gsplat)
    return valid, alpha, raw, depth, use3d, u, v, p_z, (hux, huy, huz), (hvx, hvy, hvz)


@_jit(parallel=True)
def _forward(
    Mu, Mv, m2, f2, depths, normals, opac, colors, bbox, offsets, ids, width, height, tiles_x, tile,
    near, far, gsplat, alpha_max, features, trans, median, distortion, last, median_at, sum_wm, sum_wm2,
):
    C = depths.shape[0]
    D = colors.shape[1]
    n_jobs = offsets.shape[0] - 1
    n_tiles = n_jobs // C
    scale = far / (far - near)
    for job in numba.prange(n_jobs):
        c = job // n_tiles
        ty, tx = (job % n_tiles) // tiles_x, (job % n_tiles) % tiles_x
        start, end = offsets[job], offsets[job + 1]
        for y in range(ty * tile, min(ty * tile + tile, height)):
            for x in range(tx * tile, min(tx * tile + tile, width)):
                px, py = x + 0.5, y + 0.5
                T = 1.0
                d1 = 0.0
                d2 = 0.0
                dist = 0.0
                med = 0.0
                med_k = -1
                stop = start
                for k in range(start, end):
                    n = ids[k]
                    if x < bbox[c, n, 0] or x >= bbox[c, n, 1] or y < bbox[c, n, 2] or y >= bbox[c, n, 3]:
                        continue
                    valid, alpha, _, depth, _, _, _, _, _, _ = _evaluate(
                        px, py, Mu, Mv, m2, f2, depths, opac, c, n, near, gsplat, alpha_max
                    )
                    if not valid:
                        continue
                    T_next = T * (1.0 - alpha)
                    if T_next < T_MIN or (gsplat and T_next == T_MIN):
                        break
                    w = alpha * T
                    for d in range(D):
                        features[c, y, x, d] += w * colors[n, d]
                    features[c, y, x, D] += w * depth
                    for j in range(3):
                        features[c, y, x, D + 1 + j] += w * normals[c, n, j]
                    if gsplat:
                        m = depth
                        dist += 2.0 * w * (m * (1.0 - T) - d1)
                    else:
                        m = scale * (1.0 - near / depth)
                        dist += w * (m * m * (1.0 - T) + d2 - 2.0 * m * d1)
                    d1 += w * m
                    d2 += w * m * m
                    if T > MEDIAN_T:
                        med = depth
                        med_k = k
                    T = T_next
                    stop = k + 1
                trans[c, y, x] = T
                median[c, y, x] = med
                distortion[c, y, x] = dist
                last[c, y, x] = stop
                median_at[c, y, x] = med_k
                sum_wm[c, y, x] = d1
                sum_wm2[c, y, x] = d2


@_jit(parallel=True)
def _backward(
    Mu, Mv, m2, f2, depths, normals, opac, colors, bbox, offsets, ids, width, height, tiles_x, tile,
    near, far, gsplat, alpha_max, trans, last, median_at, sum_wm, sum_wm2,
    g_features, g_trans, g_median, g_distortion, g_isect,
):
    C = depths.shape[0]
    D = colors.shape[1]
    n_jobs = offsets.shape[0] - 1
    n_tiles = n_jobs // C
    scale = far / (far - near)
    for job in numba.prange(n_jobs):
        c = job // n_tiles
        ty, tx = (job % n_tiles) // tiles_x, (job % n_tiles) % tiles_x
        start = offsets[job]
        for y in range(ty * tile, min(ty * tile + tile, height)):
            for x in range(tx * tile, min(tx * tile + tile, width)):
                px, py = x + 0.5, y + 0.5
                T_final = trans[c, y, x]
                T = T_final
                # Suffix sum over surfels behind: sum_j w_j dL/dw_j + T_final dL/dT_final.
                behind = T_final * g_trans[c, y, x]
                A_final = 1.0 - T_final
                d1, d2 = sum_wm[c, y, x], sum_wm2[c, y, x]
                behind_wm = 0.0  # sum of w m over the surfels behind (gsplat's distortion)
                g_dist = g_distortion[c, y, x]
                g_depth = g_features[c, y, x, D]
                med_k = median_at[c, y, x]
                for k in range(last[c, y, x] - 1, start - 1, -1):
                    n = ids[k]
                    if x < bbox[c, n, 0] or x >= bbox[c, n, 1] or y < bbox[c, n, 2] or y >= bbox[c, n, 3]:
                        continue
                    valid, alpha, raw, depth, use3d, u, v, p_z, hu, hv = _evaluate(
                        px, py, Mu, Mv, m2, f2, depths, opac, c, n, near, gsplat, alpha_max
                    )
                    if not valid:
                        continue
                    T_before = T / (1.0 - alpha)
                    w = alpha * T_before
                    # Distortion: dD/dw and dD/dm for this surfel's pairs, dm/ddepth.
                    if gsplat:
                        # D = sum_{j<i} 2 w_i w_j (m_i - m_j), m = depth; in front of
                        # this surfel weigh A = 1 - T_before, behind it A_final - A - w.
                        m = depth
                        A = 1.0 - T_before
                        w_behind = A_final - A - w
                        d1_front = d1 - behind_wm - w * m
                        g_w_dist = 2.0 * (m * A - d1_front + behind_wm - m * w_behind)
                        g_m = 2.0 * w * (A - w_behind)
                        dm_ddepth = 1.0
                    else:
                        # D = sum_{j<i} w_i w_j (m_i - m_j)^2, m = far / (far - near) (1 - near / depth).
                        m = scale * (1.0 - near / depth)
                        g_w_dist = m * m * A_final - 2.0 * m * d1 + d2
                        g_m = 2.0 * w * (m * A_final - d1)
                        dm_ddepth = scale * near / (depth * depth)
                    behind_wm += w * m
                    # dL/dw for this surfel: its features and its distortion pairs.
                    g_w = depth * g_depth + g_dist * g_w_dist
                    for d in range(D):
                        g_w += colors[n, d] * g_features[c, y, x, d]
                        g_isect[k, _G_COL + d] += w * g_features[c, y, x, d]
                    for j in range(3):
                        g_w += normals[c, n, j] * g_features[c, y, x, D + 1 + j]
                        g_isect[k, _G_N + j] += w * g_features[c, y, x, D + 1 + j]
                    g_alpha = T_before * g_w - behind / (1.0 - alpha)
                    behind += w * g_w
                    g_z = w * g_depth + g_dist * g_m * dm_ddepth
                    if k == med_k:
                        g_z += g_median[c, y, x]
                    g_rho = 0.0
                    if raw <= alpha_max:
                        g_isect[k, _G_O] += g_alpha * raw / opac[n]
                        g_rho = -0.5 * alpha * g_alpha
                    zc = depths[c, n]
                    if use3d and not gsplat:
                        g_zi = g_z  # depth = c . (u, v, 1), the intersection
                    else:
                        g_zi = 0.0
                        g_isect[k, _G_Z] += g_z  # depth = z_c
                    if use3d:
                        # rho3d = u^2 + v^2; g_zi carries the intersection depth.
                        g_u = 2.0 * u * g_rho + g_zi * Mu[c, n, 2]
                        g_v = 2.0 * v * g_rho + g_zi * Mv[c, n, 2]
                        gpx, gpy = g_u / p_z, g_v / p_z
                        gpz = -(g_u * u + g_v * v) / p_z
                        # p = h_u x h_v: dL/dh_u = h_v x g_p, dL/dh_v = g_p x h_u.
                        ghu0 = hv[1] * gpz - hv[2] * gpy
                        ghu1 = hv[2] * gpx - hv[0] * gpz
                        ghu2 = hv[0] * gpy - hv[1] * gpx
                        ghv0 = gpy * hu[2] - gpz * hu[1]
                        ghv1 = gpz * hu[0] - gpx * hu[2]
                        ghv2 = gpx * hu[1] - gpy * hu[0]
                        # Row a = (Mu_x, Mv_x, z m_x), b = (Mu_y, Mv_y, z m_y),
                        # c = (Mu_z, Mv_z, z); h_u = px c - a, h_v = py c - b.
                        g_isect[k, _G_MU + 0] -= ghu0
                        g_isect[k, _G_MV + 0] -= ghu1
                        g_isect[k, _G_MU + 1] -= ghv0
                        g_isect[k, _G_MV + 1] -= ghv1
                        g_isect[k, _G_MU + 2] += px * ghu0 + py * ghv0 + g_zi * u
                        g_isect[k, _G_MV + 2] += px * ghu1 + py * ghv1 + g_zi * v
                        g_isect[k, _G_M2 + 0] -= ghu2 * zc
                        g_isect[k, _G_M2 + 1] -= ghv2 * zc
                        g_isect[k, _G_Z] += (
                            px * ghu2 + py * ghv2 + g_zi - ghu2 * m2[c, n, 0] - ghv2 * m2[c, n, 1]
                        )
                    else:
                        # rho2d = 2 |(px, py) - f|^2.
                        g_isect[k, _G_F2 + 0] += 4.0 * (f2[c, n, 0] - px) * g_rho
                        g_isect[k, _G_F2 + 1] += 4.0 * (f2[c, n, 1] - py) * g_rho
                    T = T_before


def _numpy64(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().to(torch.float64).numpy())


class _RasterizeCPU(torch.autograd.Function):
    """Compositing stage on the numba kernels with an explicit backward pass."""

    @staticmethod
    def forward(ctx, Mu, Mv, means2d, centres2d, depths, normals, opacities, colors, bbox, width, height,
                near, far, gsplat):
        C, N = depths.shape
        D = colors.shape[1]
        arrays = tuple(_numpy64(t) for t in (Mu, Mv, means2d, centres2d, depths, normals, opacities, colors))
        bbox_np = np.ascontiguousarray(bbox.detach().cpu().numpy().astype(np.int64))
        tile = TILE
        tiles_x, tiles_y = -(-width // tile), -(-height // tile)
        offsets, ids = _bin_tiles(bbox_np, tiles_x, tiles_y, tile)
        _sort_tiles(offsets, ids, arrays[4], tiles_x * tiles_y)
        features = np.zeros((C, height, width, D + 4))
        trans = np.empty((C, height, width))
        median = np.empty((C, height, width))
        distortion = np.empty((C, height, width))
        last = np.empty((C, height, width), np.int64)
        median_at = np.empty((C, height, width), np.int64)
        sum_wm = np.empty((C, height, width))
        sum_wm2 = np.empty((C, height, width))
        alpha_max = ALPHA_MAX_GSPLAT if gsplat else ALPHA_MAX
        _forward(
            *arrays, bbox_np, offsets, ids, width, height, tiles_x, tile, near, far, gsplat, alpha_max,
            features, trans, median, distortion, last, median_at, sum_wm, sum_wm2,
        )
        ctx.state = (arrays, bbox_np, offsets, ids, tiles_x, tile, trans, last, median_at, sum_wm, sum_wm2)
        ctx.config = (width, height, near, far, gsplat, alpha_max)
        # Copies: the outputs must not alias the arrays saved for backward.
        out = (features, trans, median, distortion)
        return tuple(torch.from_numpy(a).to(dtype=colors.dtype, copy=True) for a in out)

    @staticmethod
    def backward(ctx, g_features, g_trans, g_median, g_distortion):
        arrays, bbox_np, offsets, ids, tiles_x, tile, trans, last, median_at, sum_wm, sum_wm2 = ctx.state
        width, height, near, far, gsplat, alpha_max = ctx.config
        C, N = arrays[4].shape
        D = arrays[7].shape[1]
        g_isect = np.zeros((ids.shape[0], _G_COL + D))
        _backward(
            *arrays, bbox_np, offsets, ids, width, height, tiles_x, tile, near, far, gsplat, alpha_max,
            trans, last, median_at, sum_wm, sum_wm2,
            _numpy64(g_features), _numpy64(g_trans), _numpy64(g_median), _numpy64(g_distortion),
            g_isect,
        )
        # Intersection k of job j belongs to camera j // tiles; reduce per (camera, surfel).
        n_tiles = (offsets.shape[0] - 1) // C
        per_camera = np.diff(offsets[::n_tiles])
        keys = np.repeat(np.arange(C, dtype=np.int64) * N, per_camera) + ids
        grads = torch.zeros((C * N, _G_COL + D), dtype=torch.float64)
        grads.index_add_(0, torch.from_numpy(keys), torch.from_numpy(g_isect))
        grads = grads.reshape(C, N, -1).to(g_features.dtype)
        return (
            grads[..., _G_MU:_G_MU + 3], grads[..., _G_MV:_G_MV + 3], grads[..., _G_M2:_G_M2 + 2],
            grads[..., _G_F2:_G_F2 + 2], grads[..., _G_Z], grads[..., _G_N:_G_N + 3],
            grads[..., _G_O].sum(0), grads[..., _G_COL:].sum(0), None, None, None, None, None, None,
        )


def rasterize_cpu(
    proj: Projection,
    opacities: Tensor,  # [N]
    colors: Tensor,  # [N, D]
    width: int,
    height: int,
    near: float,
    far: float,
    convention: str = "projected",
) -> RasterMaps:
    """Same contract as ``_torch._rasterize_torch``, on the numba kernels."""
    out = _RasterizeCPU.apply(
        proj.Mu, proj.Mv, proj.means2d, proj.centres2d, proj.depths, proj.normals, opacities, colors,
        proj.bbox, width, height, float(near), float(far), convention == "gsplat",
    )
    return RasterMaps(*out)
