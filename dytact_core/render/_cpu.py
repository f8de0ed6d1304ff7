"""Fast CPU twin of ``_torch._rasterize_torch``: tiled numba kernels.

Pipeline per call (all cameras at once):
1. bin: every visible surfel is listed in each tile (TILE x TILE pixels, 8 x 8)
   its bounding box touches (one intersection per surfel and tile);
2. forward: parallel over (camera, tile), one parallel region: each tile
   sorts its list by centre depth (stable, so ties keep index order exactly
   like the reference's stable sort), gathers its surfels' data into packed
   rows in list order (``_P_*``), then each pixel composites the list front
   to back and stops early; it keeps only its final transmittance, the end of
   its list, its median contributor and two distortion sums;
3. backward: the same traversal back to front, recovering T before each
   surfel as T_after / (1 - alpha) (3DGS/gsplat), so memory is linear in
   pixels plus intersections, never pixels times surfels. Gradients go to a
   per-intersection buffer that only its tile's thread writes (no races);
   ``_reduce_grads`` then sums them per (camera, surfel), once per
   intersection mapping the packed coefficients' gradients back to the
   projection's outputs.

``project_cpu`` is the projection of convention "projected" (``_project``'s
``project_surfels``, its reference) as two kernels, forward and backward,
per surfel over the cameras: no autograd graph of small tensor ops. They
run serially: they take under a millisecond for 9k surfels, less than a
parallel region costs to wake its threads on a busy machine (there a
parallel projection backward measured 24 ms a step against 0.6 ms serial).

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

from dytact_core.render._project import ALPHA_MIN, BBOX_PAD, Projection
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


@_jit()
def _sort_job(ids, depths, c, start, end):
    """Sort one tile's list ids[start:end] by centre depth in place (stable merge sort)."""
    if end - start < 2:
        return
    seg = ids[start:end].copy()
    keys = np.empty(end - start, np.float64)
    for i in range(end - start):
        keys[i] = depths[c, seg[i]]
    order = np.argsort(keys, kind="mergesort")
    for i in range(end - start):
        ids[start + i] = seg[order[i]]


# Columns of the packed per-intersection inputs (colour channels follow). The
# homogeneous ray-splat point p = h_u x h_v (h_u = px c - a, h_v = py c - b, with
# a, b, c the x, y, z rows of K WH) is affine in the pixel: c x c = 0 leaves
# p = a x b + px (b x c) + py (c x a), so each intersection stores P0 = a x b,
# P1 = b x c, P2 = c x a and a pixel costs three multiply-adds per component.
_P_P0, _P_P1, _P_P2, _P_F2, _P_Z, _P_CU, _P_CV, _P_O, _P_CUT, _P_N, _P_COL = 0, 3, 6, 9, 11, 12, 13, 14, 15, 16, 19
# Columns of the per-intersection gradient buffer of the backward kernel: the
# gradients of P0, P1, P2, the filter centre, z_c, the intersection depth's
# coefficients (sum of g_zi u, g_zi v, g_zi), opacity, normal, colour.
_B_P0, _B_P1, _B_P2, _B_F2, _B_Z, _B_CU, _B_CV, _B_ZI, _B_O, _B_N, _B_COL = 0, 3, 6, 9, 11, 12, 13, 14, 15, 16, 19
# Conservative slack on the cutoff rho <= 2 ln(255 o) of alpha >= 1/255: a surfel
# is skipped before exp() only where it is certainly below ALPHA_MIN; the exact
# test follows for the rest.
_CUT_SLACK = 1e-6


@_jit()
def _pack_job(Mu, Mv, m2, f2, depths, normals, opac, colors, bbox, ids, c, start, end, packed, pbox):
    """Gather the surfel data of one tile's intersections into one row each
    (``_P_*`` columns), in list order, so the pixel loops read memory sequentially."""
    D = colors.shape[1]
    for k in range(start, end):
        n = ids[k]
        z = depths[c, n]
        ax, ay, az = Mu[c, n, 0], Mv[c, n, 0], m2[c, n, 0] * z
        bx, by, bz = Mu[c, n, 1], Mv[c, n, 1], m2[c, n, 1] * z
        cx, cy, cz = Mu[c, n, 2], Mv[c, n, 2], z
        row = packed[k]
        row[_P_P0 + 0] = ay * bz - az * by
        row[_P_P0 + 1] = az * bx - ax * bz
        row[_P_P0 + 2] = ax * by - ay * bx
        row[_P_P1 + 0] = by * cz - bz * cy
        row[_P_P1 + 1] = bz * cx - bx * cz
        row[_P_P1 + 2] = bx * cy - by * cx
        row[_P_P2 + 0] = cy * az - cz * ay
        row[_P_P2 + 1] = cz * ax - cx * az
        row[_P_P2 + 2] = cx * ay - cy * ax
        row[_P_F2 + 0] = f2[c, n, 0]
        row[_P_F2 + 1] = f2[c, n, 1]
        row[_P_Z] = z
        row[_P_CU] = cx
        row[_P_CV] = cy
        o = opac[n]
        row[_P_O] = o
        row[_P_CUT] = 2.0 * math.log(255.0 * o) + _CUT_SLACK if o > 0.0 else -1.0
        for j in range(3):
            row[_P_N + j] = normals[c, n, j]
        for d in range(D):
            row[_P_COL + d] = colors[n, d]
        for j in range(4):
            pbox[k, j] = bbox[c, n, j]


@_jit(inline="always")
def _evaluate(row, px, py, near, gsplat, alpha_max):
    """One surfel (its packed row) at one pixel, exactly as ``_torch._composite`` does it.

    ``gsplat`` selects that convention (centre depth, skip where p_z = 0).
    Returns (valid, alpha, unclamped alpha, depth, use3d, u, v, p_z); valid is
    False, and the rest unset, where rho is past the surfel's cutoff.
    """
    p_x = row[_P_P0 + 0] + px * row[_P_P1 + 0] + py * row[_P_P2 + 0]
    p_y = row[_P_P0 + 1] + px * row[_P_P1 + 1] + py * row[_P_P2 + 1]
    p_z = row[_P_P0 + 2] + px * row[_P_P1 + 2] + py * row[_P_P2 + 2]
    dx, dy = row[_P_F2 + 0] - px, row[_P_F2 + 1] - py
    rho2d = 2.0 * (dx * dx + dy * dy)
    u = 0.0
    v = 0.0
    use3d = False
    rho = rho2d
    if p_z != 0.0:
        u, v = p_x / p_z, p_y / p_z
        rho3d = u * u + v * v
        if rho3d <= rho2d:
            use3d = True
            rho = rho3d
    zc = row[_P_Z]
    if rho > row[_P_CUT]:
        return False, 0.0, 0.0, zc, use3d, u, v, p_z
    depth = u * row[_P_CU] + v * row[_P_CV] + zc if use3d and not gsplat else zc
    raw = row[_P_O] * math.exp(-0.5 * rho)
    alpha = min(raw, alpha_max)
    valid = alpha >= ALPHA_MIN and depth > near and (p_z != 0.0 or not gsplat)
    return valid, alpha, raw, depth, use3d, u, v, p_z


@_jit(parallel=True)
def _forward(
    Mu, Mv, m2, f2, depths, normals, opac, colors, bbox, offsets, ids, width, height, tiles_x, tile, n_tiles,
    near, far, gsplat, alpha_max, packed, pbox, features, trans, median, distortion, last, median_at, sum_wm,
    sum_wm2,
):
    """Per tile (one parallel region for all three): sort its list, pack it, composite its pixels.

    The list is the outer loop and the pixels its box covers the inner one, each
    pixel keeping its own running state, so a surfel costs nothing at the
    pixels it misses; every pixel still sees its surfels front to back, the
    same operations in the same order as a per-pixel loop.
    """
    n_jobs = offsets.shape[0] - 1
    D = colors.shape[1]
    scale = far / (far - near)
    for job in numba.prange(n_jobs):
        c = job // n_tiles
        ty, tx = (job % n_tiles) // tiles_x, (job % n_tiles) % tiles_x
        start, end = offsets[job], offsets[job + 1]
        _sort_job(ids, depths, c, start, end)
        _pack_job(Mu, Mv, m2, f2, depths, normals, opac, colors, bbox, ids, c, start, end, packed, pbox)
        x0, y0 = tx * tile, ty * tile
        tw, th = min(tile, width - x0), min(tile, height - y0)
        T = np.ones(tw * th)
        d1 = np.zeros(tw * th)
        d2 = np.zeros(tw * th)
        dist = np.zeros(tw * th)
        med = np.zeros(tw * th)
        med_k = np.full(tw * th, -1, np.int64)
        stop = np.full(tw * th, start, np.int64)
        done = np.zeros(tw * th, np.bool_)
        feat = np.zeros((tw * th, D + 4))
        alive = tw * th
        for k in range(start, end):
            row = packed[k]
            for y in range(max(pbox[k, 2], y0), min(pbox[k, 3], y0 + th)):
                for x in range(max(pbox[k, 0], x0), min(pbox[k, 1], x0 + tw)):
                    i = (y - y0) * tw + (x - x0)
                    if done[i]:
                        continue
                    valid, alpha, _, depth, _, _, _, _ = _evaluate(row, x + 0.5, y + 0.5, near, gsplat, alpha_max)
                    if not valid:
                        continue
                    Ti = T[i]
                    T_next = Ti * (1.0 - alpha)
                    if T_next < T_MIN or (gsplat and T_next == T_MIN):
                        done[i] = True
                        alive -= 1
                        continue
                    w = alpha * Ti
                    for d in range(D):
                        feat[i, d] += w * row[_P_COL + d]
                    feat[i, D] += w * depth
                    for j in range(3):
                        feat[i, D + 1 + j] += w * row[_P_N + j]
                    if gsplat:
                        m = depth
                        dist[i] += 2.0 * w * (m * (1.0 - Ti) - d1[i])
                    else:
                        m = scale * (1.0 - near / depth)
                        dist[i] += w * (m * m * (1.0 - Ti) + d2[i] - 2.0 * m * d1[i])
                    d1[i] += w * m
                    d2[i] += w * m * m
                    if Ti > MEDIAN_T:
                        med[i] = depth
                        med_k[i] = k
                    T[i] = T_next
                    stop[i] = k + 1
            if alive == 0:
                break
        for y in range(y0, y0 + th):
            for x in range(x0, x0 + tw):
                i = (y - y0) * tw + (x - x0)
                for f in range(D + 4):
                    features[c, y, x, f] = feat[i, f]
                trans[c, y, x] = T[i]
                median[c, y, x] = med[i]
                distortion[c, y, x] = dist[i]
                last[c, y, x] = stop[i]
                median_at[c, y, x] = med_k[i]
                sum_wm[c, y, x] = d1[i]
                sum_wm2[c, y, x] = d2[i]


@_jit(parallel=True)
def _backward(
    packed, pbox, offsets, width, height, tiles_x, tile, n_tiles, D,
    near, far, gsplat, alpha_max, trans, last, median_at, sum_wm, sum_wm2,
    g_features, g_trans, g_median, g_distortion, g_isect,
):
    """The forward's traversal back to front, the list outside and the pixels inside
    (each pixel sees its surfels in the same order as a per-pixel loop, and each
    intersection's gradient sums its pixels in the same row-major order)."""
    n_jobs = offsets.shape[0] - 1
    scale = far / (far - near)
    for job in numba.prange(n_jobs):
        c = job // n_tiles
        ty, tx = (job % n_tiles) // tiles_x, (job % n_tiles) % tiles_x
        start = offsets[job]
        x0, y0 = tx * tile, ty * tile
        tw, th = min(tile, width - x0), min(tile, height - y0)
        n_px = tw * th
        T = np.empty(n_px)
        behind = np.empty(n_px)  # suffix sum over surfels behind: sum_j w_j dL/dw_j + T_final dL/dT_final
        behind_wm = np.zeros(n_px)  # sum of w m over the surfels behind (gsplat's distortion)
        end_k = np.empty(n_px, np.int64)
        top = start
        for y in range(y0, y0 + th):
            for x in range(x0, x0 + tw):
                i = (y - y0) * tw + (x - x0)
                T[i] = trans[c, y, x]
                behind[i] = trans[c, y, x] * g_trans[c, y, x]
                end_k[i] = last[c, y, x]
                top = max(top, end_k[i])
        for k in range(top - 1, start - 1, -1):
            row = packed[k]
            g = g_isect[k]
            for y in range(max(pbox[k, 2], y0), min(pbox[k, 3], y0 + th)):
                for x in range(max(pbox[k, 0], x0), min(pbox[k, 1], x0 + tw)):
                    i = (y - y0) * tw + (x - x0)
                    if k >= end_k[i]:
                        continue
                    px, py = x + 0.5, y + 0.5
                    valid, alpha, raw, depth, use3d, u, v, p_z = _evaluate(row, px, py, near, gsplat, alpha_max)
                    if not valid:
                        continue
                    A_final = 1.0 - trans[c, y, x]
                    d1, d2 = sum_wm[c, y, x], sum_wm2[c, y, x]
                    g_dist = g_distortion[c, y, x]
                    g_depth = g_features[c, y, x, D]
                    T_before = T[i] / (1.0 - alpha)
                    w = alpha * T_before
                    # Distortion: dD/dw and dD/dm for this surfel's pairs, dm/ddepth.
                    if gsplat:
                        # D = sum_{j<i} 2 w_i w_j (m_i - m_j), m = depth; in front of
                        # this surfel weigh A = 1 - T_before, behind it A_final - A - w.
                        m = depth
                        A = 1.0 - T_before
                        w_behind = A_final - A - w
                        d1_front = d1 - behind_wm[i] - w * m
                        g_w_dist = 2.0 * (m * A - d1_front + behind_wm[i] - m * w_behind)
                        g_m = 2.0 * w * (A - w_behind)
                        dm_ddepth = 1.0
                    else:
                        # D = sum_{j<i} w_i w_j (m_i - m_j)^2, m = far / (far - near) (1 - near / depth).
                        m = scale * (1.0 - near / depth)
                        g_w_dist = m * m * A_final - 2.0 * m * d1 + d2
                        g_m = 2.0 * w * (m * A_final - d1)
                        dm_ddepth = scale * near / (depth * depth)
                    behind_wm[i] += w * m
                    # dL/dw for this surfel: its features and its distortion pairs.
                    g_w = depth * g_depth + g_dist * g_w_dist
                    for d in range(D):
                        gf = g_features[c, y, x, d]
                        g_w += row[_P_COL + d] * gf
                        g[_B_COL + d] += w * gf
                    for j in range(3):
                        gf = g_features[c, y, x, D + 1 + j]
                        g_w += row[_P_N + j] * gf
                        g[_B_N + j] += w * gf
                    g_alpha = T_before * g_w - behind[i] / (1.0 - alpha)
                    behind[i] += w * g_w
                    g_z = w * g_depth + g_dist * g_m * dm_ddepth
                    if k == median_at[c, y, x]:
                        g_z += g_median[c, y, x]
                    g_rho = 0.0
                    if raw <= alpha_max:
                        g[_B_O] += g_alpha * raw / row[_P_O]
                        g_rho = -0.5 * alpha * g_alpha
                    if use3d and not gsplat:
                        g_zi = g_z  # depth = c . (u, v, 1), the intersection
                        g[_B_CU] += g_zi * u
                        g[_B_CV] += g_zi * v
                        g[_B_ZI] += g_zi
                    else:
                        g_zi = 0.0
                        g[_B_Z] += g_z  # depth = z_c
                    if use3d:
                        # rho3d = u^2 + v^2; g_zi carries the intersection depth.
                        g_u = 2.0 * u * g_rho + g_zi * row[_P_CU]
                        g_v = 2.0 * v * g_rho + g_zi * row[_P_CV]
                        gpx, gpy = g_u / p_z, g_v / p_z
                        gpz = -(g_u * u + g_v * v) / p_z
                        # p = P0 + px P1 + py P2.
                        g[_B_P0 + 0] += gpx
                        g[_B_P0 + 1] += gpy
                        g[_B_P0 + 2] += gpz
                        g[_B_P1 + 0] += px * gpx
                        g[_B_P1 + 1] += px * gpy
                        g[_B_P1 + 2] += px * gpz
                        g[_B_P2 + 0] += py * gpx
                        g[_B_P2 + 1] += py * gpy
                        g[_B_P2 + 2] += py * gpz
                    else:
                        # rho2d = 2 |(px, py) - f|^2.
                        g[_B_F2 + 0] += 4.0 * (row[_P_F2 + 0] - px) * g_rho
                        g[_B_F2 + 1] += 4.0 * (row[_P_F2 + 1] - py) * g_rho
                    T[i] = T_before


@_jit()
def _reduce_grads(Mu, Mv, m2, depths, offsets, ids, n_tiles, g_isect, grads):
    """Per-intersection gradients (``_B_*``) to per (camera, surfel) ones (``_G_*``),
    through P0 = a x b, P1 = b x c, P2 = c x a back to a, b, c, i.e. to Mu, Mv,
    m2 and z_c; summed in intersection order (serial: no races)."""
    D = grads.shape[2] - _G_COL
    for job in range(offsets.shape[0] - 1):
        c = job // n_tiles
        for k in range(offsets[job], offsets[job + 1]):
            n = ids[k]
            g = g_isect[k]
            out = grads[c, n]
            z = depths[c, n]
            mx, my = m2[c, n, 0], m2[c, n, 1]
            ax, ay, az = Mu[c, n, 0], Mv[c, n, 0], mx * z
            bx, by, bz = Mu[c, n, 1], Mv[c, n, 1], my * z
            cx, cy, cz = Mu[c, n, 2], Mv[c, n, 2], z
            q0x, q0y, q0z = g[_B_P0], g[_B_P0 + 1], g[_B_P0 + 2]
            q1x, q1y, q1z = g[_B_P1], g[_B_P1 + 1], g[_B_P1 + 2]
            q2x, q2y, q2z = g[_B_P2], g[_B_P2 + 1], g[_B_P2 + 2]
            # d(p x q) . g = dp . (q x g) + dq . (g x p).
            # a: from P0 = a x b (b x q0) and P2 = c x a (q2 x c).
            gax = (by * q0z - bz * q0y) + (q2y * cz - q2z * cy)
            gay = (bz * q0x - bx * q0z) + (q2z * cx - q2x * cz)
            gaz = (bx * q0y - by * q0x) + (q2x * cy - q2y * cx)
            # b: from P0 (q0 x a) and P1 = b x c (c x q1).
            gbx = (q0y * az - q0z * ay) + (cy * q1z - cz * q1y)
            gby = (q0z * ax - q0x * az) + (cz * q1x - cx * q1z)
            gbz = (q0x * ay - q0y * ax) + (cx * q1y - cy * q1x)
            # c: from P1 (q1 x b) and P2 (a x q2).
            gcx = (q1y * bz - q1z * by) + (ay * q2z - az * q2y)
            gcy = (q1z * bx - q1x * bz) + (az * q2x - ax * q2z)
            gcz = (q1x * by - q1y * bx) + (ax * q2y - ay * q2x)
            # a = (Mu_x, Mv_x, z m_x), b = (Mu_y, Mv_y, z m_y), c = (Mu_z, Mv_z, z).
            out[_G_MU + 0] += gax
            out[_G_MV + 0] += gay
            out[_G_MU + 1] += gbx
            out[_G_MV + 1] += gby
            out[_G_MU + 2] += gcx + g[_B_CU]
            out[_G_MV + 2] += gcy + g[_B_CV]
            out[_G_M2 + 0] += gaz * z
            out[_G_M2 + 1] += gbz * z
            out[_G_F2 + 0] += g[_B_F2]
            out[_G_F2 + 1] += g[_B_F2 + 1]
            out[_G_Z] += g[_B_Z] + g[_B_ZI] + gcz + gaz * mx + gbz * my
            for j in range(3):
                out[_G_N + j] += g[_B_N + j]
            out[_G_O] += g[_B_O]
            for d in range(D):
                out[_G_COL + d] += g[_B_COL + d]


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
        n_tiles = tiles_x * tiles_y
        offsets, ids = _bin_tiles(bbox_np, tiles_x, tiles_y, tile)
        packed = np.empty((ids.shape[0], _P_COL + D))
        pbox = np.empty((ids.shape[0], 4), np.int64)
        features = np.empty((C, height, width, D + 4))
        trans = np.empty((C, height, width))
        median = np.empty((C, height, width))
        distortion = np.empty((C, height, width))
        last = np.empty((C, height, width), np.int64)
        median_at = np.empty((C, height, width), np.int64)
        sum_wm = np.empty((C, height, width))
        sum_wm2 = np.empty((C, height, width))
        alpha_max = ALPHA_MAX_GSPLAT if gsplat else ALPHA_MAX
        _forward(
            *arrays, bbox_np, offsets, ids, width, height, tiles_x, tile, n_tiles, near, far, gsplat, alpha_max,
            packed, pbox, features, trans, median, distortion, last, median_at, sum_wm, sum_wm2,
        )
        ctx.state = (arrays, packed, pbox, offsets, ids, tiles_x, tile, trans, last, median_at, sum_wm, sum_wm2)
        ctx.config = (width, height, near, far, gsplat, alpha_max)
        # Copies: the outputs must not alias the arrays saved for backward.
        out = (features, trans, median, distortion)
        return tuple(torch.from_numpy(a).to(dtype=colors.dtype, copy=True) for a in out)

    @staticmethod
    def backward(ctx, g_features, g_trans, g_median, g_distortion):
        arrays, packed, pbox, offsets, ids, tiles_x, tile, trans, last, median_at, sum_wm, sum_wm2 = ctx.state
        width, height, near, far, gsplat, alpha_max = ctx.config
        C, N = arrays[4].shape
        D = arrays[7].shape[1]
        n_tiles = (offsets.shape[0] - 1) // C
        g_isect = np.zeros((ids.shape[0], _B_COL + D))
        _backward(
            packed, pbox, offsets, width, height, tiles_x, tile, n_tiles, D, near, far, gsplat, alpha_max,
            trans, last, median_at, sum_wm, sum_wm2,
            _numpy64(g_features), _numpy64(g_trans), _numpy64(g_median), _numpy64(g_distortion),
            g_isect,
        )
        grads = np.zeros((C, N, _G_COL + D))
        _reduce_grads(arrays[0], arrays[1], arrays[2], arrays[4], offsets, ids, n_tiles, g_isect, grads)
        grads = torch.from_numpy(grads).to(g_features.dtype)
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


# -- projection (convention "projected"), fused forward and backward ---------------------
@_jit(inline="always")
def _rotmat(q, R):
    """Rotation matrix (into R) of a wxyz quaternion, normalised here (as
    ``_project.quat_to_rotmat``); returns |q| and the unit quaternion."""
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return norm, w, x, y, z


@_jit(inline="always")
def _cstar(p0, p1, p2, q0, q1, q2, r2):
    """<p, q> under the dual conic diag(r2, r2, -1), summed as ``_project._footprint_bbox`` does."""
    return p0 * r2 * q0 + p1 * r2 * q1 + p2 * -1.0 * q2


@_jit(inline="always")
def _to_camera(V, mean, R, mc, Rc):
    """The surfel's centre mc and rotation Rc in the camera of view matrix V (in place)."""
    for i in range(3):
        mc[i] = V[i, 0] * mean[0] + V[i, 1] * mean[1] + V[i, 2] * mean[2] + V[i, 3]
        for j in range(3):
            Rc[i, j] = V[i, 0] * R[0, j] + V[i, 1] * R[1, j] + V[i, 2] * R[2, j]


@_jit(inline="always")
def _footprint(Mu, Mv, m2, z, o, c, n, width, height, near, far, bbox, radii):
    """``_project._footprint_bbox`` for one surfel in one camera (convention
    "projected": the filter centre is the projected centre), same operations."""
    r2 = 2.0 * math.log(max(255.0 * o, 1e-30))
    ax, ay, az = Mu[c, n, 0], Mv[c, n, 0], m2[c, n, 0] * z
    bx, by, bz = Mu[c, n, 1], Mv[c, n, 1], m2[c, n, 1] * z
    cx_, cy_, cz_ = Mu[c, n, 2], Mv[c, n, 2], z
    c22 = _cstar(cx_, cy_, cz_, cx_, cy_, cz_, r2)
    bounded = False
    cx = cy = hx = hy = 0.0
    if c22 != 0.0:
        cx = _cstar(ax, ay, az, cx_, cy_, cz_, r2) / c22
        cy = _cstar(bx, by, bz, cx_, cy_, cz_, r2) / c22
        hx = math.sqrt(max(cx * cx - _cstar(ax, ay, az, ax, ay, az, r2) / c22, 0.0))
        hy = math.sqrt(max(cy * cy - _cstar(bx, by, bz, bx, by, bz, r2) / c22, 0.0))
        bounded = c22 < 0 and math.isfinite(cx + cy + hx + hy)
    x0, x1, y0, y1 = (cx - hx, cx + hx, cy - hy, cy + hy) if bounded else (0.0, float(width), 0.0, float(height))
    rf = math.sqrt(max(r2 / 2.0, 0.0))
    fx, fy = m2[c, n, 0], m2[c, n, 1]
    x0 = min(x0, fx - rf) - BBOX_PAD
    x1 = max(x1, fx + rf) + BBOX_PAD
    y0 = min(y0, fy - rf) - BBOX_PAD
    y1 = max(y1, fy + rf) + BBOX_PAD
    big = float(max(width, height) + 1)
    x_lo = min(max(np.ceil(min(max(x0 - 0.5, -1.0), big)), 0.0), float(width))
    x_hi = min(max(np.floor(min(max(x1 - 0.5, -1.0), big)) + 1, 0.0), float(width))
    y_lo = min(max(np.ceil(min(max(y0 - 0.5, -1.0), big)), 0.0), float(height))
    y_hi = min(max(np.floor(min(max(y1 - 0.5, -1.0), big)) + 1, 0.0), float(height))
    visible = near < z < far and r2 > 0 and x_lo < x_hi and y_lo < y_hi
    if visible:
        bbox[c, n, 0], bbox[c, n, 1], bbox[c, n, 2], bbox[c, n, 3] = x_lo, x_hi, y_lo, y_hi
        reach = max(max(x1 - fx, fx - x0), max(y1 - fy, fy - y0))
        radii[c, n] = np.ceil(min(max(reach, 0.0), math.hypot(width, height)))
    else:
        bbox[c, n, 0] = bbox[c, n, 1] = bbox[c, n, 2] = bbox[c, n, 3] = 0
        radii[c, n] = 0


@_jit()
def _project_forward(means, quats, scales, viewmats, Ks, near, far, opac, width, height,
                     Mu, Mv, means2d, depths, normals, bbox, radii):
    """``_project.project_surfels`` with convention "projected", per surfel and
    camera in float64."""
    C, N = viewmats.shape[0], means.shape[0]
    # Scratch rows, one per surfel (no allocation inside the parallel loop).
    R_ws, Rc_ws, mc_ws = np.empty((N, 3, 3)), np.empty((N, 3, 3)), np.empty((N, 3))
    for n in range(N):
        R, Rc, mc = R_ws[n], Rc_ws[n], mc_ws[n]
        _rotmat(quats[n], R)
        for c in range(C):
            V, K = viewmats[c], Ks[c]
            _to_camera(V, means[n], R, mc, Rc)
            for i in range(3):
                Mu[c, n, i] = (K[i, 0] * Rc[0, 0] + K[i, 1] * Rc[1, 0] + K[i, 2] * Rc[2, 0]) * scales[n, 0]
                Mv[c, n, i] = (K[i, 0] * Rc[0, 1] + K[i, 1] * Rc[1, 1] + K[i, 2] * Rc[2, 1]) * scales[n, 1]
            z = mc[2]
            safe_z = z if z > near else 1.0
            for i in range(2):
                means2d[c, n, i] = (K[i, 0] * mc[0] + K[i, 1] * mc[1] + K[i, 2] * mc[2]) / safe_z
            depths[c, n] = z
            # The normal faces the camera: it must point against the viewing ray.
            towards = Rc[0, 2] * mc[0] + Rc[1, 2] * mc[1] + Rc[2, 2] * mc[2]
            sign = -1.0 if towards > 0 else 1.0
            for i in range(3):
                normals[c, n, i] = sign * Rc[i, 2]
            _footprint(Mu, Mv, means2d, z, opac[n], c, n, width, height, near, far, bbox, radii)


@_jit()
def _project_backward(means, quats, scales, viewmats, Ks, near, g_Mu, g_Mv, g_m2, g_z, g_n,
                      g_means, g_quats, g_scales):
    """Gradients of ``_project_forward``'s outputs back to means, quats and scales
    (summed over cameras; the cameras are constants)."""
    C, N = viewmats.shape[0], means.shape[0]
    # Scratch rows, one per surfel (no allocation inside the parallel loop).
    R_ws, Rc_ws, gR_ws, gRc_ws = np.empty((N, 3, 3)), np.empty((N, 3, 3)), np.zeros((N, 3, 3)), np.empty((N, 3, 3))
    mc_ws, gm_ws, gw_ws, gmc_ws = np.empty((N, 3)), np.zeros((N, 3)), np.empty((N, 3)), np.empty((N, 3))
    for n in range(N):
        R, Rc, gR, gRc = R_ws[n], Rc_ws[n], gR_ws[n], gRc_ws[n]  # gR: dL/dR, the surfel's world rotation
        mc, gm, g_w, g_mc = mc_ws[n], gm_ws[n], gw_ws[n], gmc_ws[n]
        norm, w, x, y, z = _rotmat(quats[n], R)
        gs0 = 0.0
        gs1 = 0.0
        for c in range(C):
            V, K = viewmats[c], Ks[c]
            _to_camera(V, means[n], R, mc, Rc)
            zc = mc[2]
            safe_z = zc if zc > near else 1.0
            # means2d = (K mc)[:2] / safe_z; depth = mc[2]. g_w = dL/d(K mc).
            g_w[2] = 0.0
            for i in range(2):
                g_w[i] = g_m2[c, n, i] / safe_z
            g_mc[0] = g_mc[1] = g_mc[2] = 0.0
            if zc > near:
                for i in range(2):
                    Mw_i = K[i, 0] * mc[0] + K[i, 1] * mc[1] + K[i, 2] * mc[2]
                    g_mc[2] -= g_m2[c, n, i] * Mw_i / (safe_z * safe_z)
            g_mc[2] += g_z[c, n]
            for j in range(3):
                g_mc[j] += K[0, j] * g_w[0] + K[1, j] * g_w[1] + K[2, j] * g_w[2]
            # Mu = K Rc[:, 0] s_u, Mv = K Rc[:, 1] s_v; normals = sign Rc[:, 2].
            towards = Rc[0, 2] * mc[0] + Rc[1, 2] * mc[1] + Rc[2, 2] * mc[2]
            sign = -1.0 if towards > 0 else 1.0
            for j in range(3):
                gtu = K[0, j] * g_Mu[c, n, 0] + K[1, j] * g_Mu[c, n, 1] + K[2, j] * g_Mu[c, n, 2]
                gtv = K[0, j] * g_Mv[c, n, 0] + K[1, j] * g_Mv[c, n, 1] + K[2, j] * g_Mv[c, n, 2]
                gRc[j, 0] = gtu * scales[n, 0]
                gRc[j, 1] = gtv * scales[n, 1]
                gRc[j, 2] = sign * g_n[c, n, j]
                gs0 += gtu * Rc[j, 0]
                gs1 += gtv * Rc[j, 1]
            # mc = V[:3, :3] mean + t, Rc = V[:3, :3] R.
            for j in range(3):
                gm[j] += V[0, j] * g_mc[0] + V[1, j] * g_mc[1] + V[2, j] * g_mc[2]
                for k in range(3):
                    gR[j, k] += V[0, j] * gRc[0, k] + V[1, j] * gRc[1, k] + V[2, j] * gRc[2, k]
        for j in range(3):
            g_means[n, j] = gm[j]
        g_scales[n, 0] = gs0
        g_scales[n, 1] = gs1
        # R(w, x, y, z) of the unit quaternion, then the normalisation q / |q|.
        gw = 2 * (-z * gR[0, 1] + y * gR[0, 2] + z * gR[1, 0] - x * gR[1, 2] - y * gR[2, 0] + x * gR[2, 1])
        gx = 2 * (y * gR[0, 1] + z * gR[0, 2] + y * gR[1, 0] - 2 * x * gR[1, 1] - w * gR[1, 2]
                  + z * gR[2, 0] + w * gR[2, 1] - 2 * x * gR[2, 2])
        gy = 2 * (-2 * y * gR[0, 0] + x * gR[0, 1] + w * gR[0, 2] + x * gR[1, 0] + z * gR[1, 2]
                  - w * gR[2, 0] + z * gR[2, 1] - 2 * y * gR[2, 2])
        gz = 2 * (-2 * z * gR[0, 0] - w * gR[0, 1] + x * gR[0, 2] + w * gR[1, 0] - 2 * z * gR[1, 1]
                  + y * gR[1, 2] + x * gR[2, 0] + y * gR[2, 1])
        dot = w * gw + x * gx + y * gy + z * gz
        g_quats[n, 0] = (gw - w * dot) / norm
        g_quats[n, 1] = (gx - x * dot) / norm
        g_quats[n, 2] = (gy - y * dot) / norm
        g_quats[n, 3] = (gz - z * dot) / norm


class _ProjectCPU(torch.autograd.Function):
    """The projection's differentiable outputs (convention "projected") on the numba
    kernels: Mu, Mv, means2d, depths, normals."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near, far):
        C, N = viewmats.shape[0], means.shape[0]
        arrays = tuple(_numpy64(t) for t in (means, quats, scales, viewmats, Ks))
        Mu, Mv = np.empty((C, N, 3)), np.empty((C, N, 3))
        means2d, depths, normals = np.empty((C, N, 2)), np.empty((C, N)), np.empty((C, N, 3))
        bbox, radii = np.empty((C, N, 4), np.int32), np.empty((C, N), np.int32)
        _project_forward(*arrays, near, far, _numpy64(opacities), width, height,
                         Mu, Mv, means2d, depths, normals, bbox, radii)
        ctx.arrays, ctx.near = arrays, near
        out = tuple(torch.from_numpy(a).to(means.dtype) for a in (Mu, Mv, means2d, depths, normals))
        fixed = (torch.from_numpy(bbox), torch.from_numpy(radii))
        ctx.mark_non_differentiable(*fixed)
        return out + fixed

    @staticmethod
    def backward(ctx, g_Mu, g_Mv, g_m2, g_z, g_n, _g_bbox, _g_radii):
        means = ctx.arrays[0]
        N = means.shape[0]
        grads = tuple(np.zeros((N, k)) for k in (3, 4, 2))
        _project_backward(*ctx.arrays, ctx.near, *(_numpy64(g) for g in (g_Mu, g_Mv, g_m2, g_z, g_n)), *grads)
        out = tuple(torch.from_numpy(g).to(g_Mu.dtype) for g in grads)
        return out[0], out[1], out[2], None, None, None, None, None, None, None


def project_cpu(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor, Ks: Tensor,
                width: int, height: int, near: float, far: float) -> Projection:
    """``_project.project_surfels`` with convention "projected" (its reference), on
    the numba kernels, footprint included. The cameras get no gradient (callers
    whose viewmats or Ks require one use the reference), nor do the opacities
    (they only set the footprint)."""
    Mu, Mv, means2d, depths, normals, bbox, radii = _ProjectCPU.apply(
        means, quats, scales, opacities, viewmats, Ks, width, height, float(near), float(far))
    return Projection(Mu, Mv, means2d, means2d, depths, normals, bbox, radii)
