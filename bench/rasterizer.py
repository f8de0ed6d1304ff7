"""Benchmark: numba CPU kernel vs a tiled PyTorch renderer and the dense reference.

    .venv/bin/python bench/rasterizer.py            # all scenes, all three
    .venv/bin/python bench/rasterizer.py --scenes S1 --repeats 5
    .venv/bin/python bench/rasterizer.py --impls kernel anchor --profile

Scenes (surfels sampled on a hand-like cluster next to a ball, normals along
the surface, spacing-sized scales):
  S1  10k surfels, 1 camera, 128 x 128
  S2  10k surfels, 1 camera, 256 x 256
  S3  50k surfels, 1 camera, 256 x 256
  S4  S1 seen by 8 cameras (dome), 128 x 128 each

Implementations:
  kernel     ``rasterize(backend="cpu")``, the numba kernel;
  anchor     ``tile_anchor`` below: a competent tiled PyTorch renderer, the
             anchor for the kernel's speed. Per 16 x 16 tile, the surfels
             whose box touches it in centre-depth order (one global stable
             sort, filtered per tile), composited against the tile's pixels in
             one vectorised [P, K] pass (the reference's ``_composite``, so
             the images are the kernel's), autograd backward, each tile
             checkpointed so memory holds one tile's graph;
  reference  the dense reference (every surfel at every pixel).
``--profile`` also splits the kernel's time into projection, binning,
the forward kernel (sorting, packing, compositing), the backward kernel,
the gradient sum and the rest (conversions, autograd).

Each (scene, implementation) runs in a fresh process: one untimed warm-up
for the kernel and the anchor (numba loads or compiles its kernels there;
the reference has nothing to warm up), then `repeats` timed iterations
of forward (``rasterize`` with grad-requiring inputs), backward (of a loss
that uses every output map) and their sum; medians are printed. Peak memory
is the growth of the process's max RSS (``resource.getrusage``) over its RSS
just before the warm-up, so it covers torch, numpy and numba allocations.
The reference composites every surfel at every pixel in chunks of
``--ref-chunk`` pixels with activation checkpointing (otherwise its autograd
graph alone would need tens of GB); it is timed with ``--ref-repeats``
iterations. It renders only a band of R rows through the middle of the
image (R = ``--ref-rows``, default per scene in ``SCENES``; 0 = all rows), and
its printed times are scaled by H / R: being dense, its cost per pixel does
not depend on what the pixel sees, so the cost is linear in pixels (on S1,
the full image once took 263.9 s forward+backward; its 16-row band, scaled,
278.8 s on a busier machine). A full S1 reference run takes about 5 minutes,
S3 would take an hour or more.
The kernel always renders the full image; its peak memory is for the full
image, the reference's for its band.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import statistics
import time

import numpy as np
import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

# ref_rows: the band of rows the reference renders by default (see --ref-rows).
SCENES = {
    "S1": dict(n=10_000, cams=1, size=128, ref_rows=16),
    "S2": dict(n=10_000, cams=1, size=256, ref_rows=8),
    "S3": dict(n=50_000, cams=1, size=256, ref_rows=2),
    "S4": dict(n=10_000, cams=8, size=128, ref_rows=2),
}


def hand_object_cluster(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """n surfels on a palm, five fingers and a ball, in metres around the origin."""
    rng = np.random.default_rng(seed)
    # (centre, half-axes) ellipsoids: palm, five fingers, and the held ball.
    parts = [((0.0, 0.0, 0.0), (0.045, 0.015, 0.05))]
    for i, x in enumerate(np.linspace(-0.035, 0.035, 4)):
        parts.append(((x, 0.0, 0.085 + 0.005 * (i % 2)), (0.009, 0.009, 0.04)))
    parts.append(((0.06, 0.0, 0.02), (0.03, 0.01, 0.01)))  # thumb
    parts.append(((0.0, 0.06, 0.06), (0.04, 0.04, 0.04)))  # ball
    area = np.array([a[0] * a[1] + a[1] * a[2] + a[0] * a[2] for _, a in parts])
    counts = rng.multinomial(n, area / area.sum())
    points, normals = [], []
    for (centre, axes), k in zip(parts, counts):
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        axes = np.asarray(axes)
        points.append(np.asarray(centre) + d * axes)
        g = d / axes  # gradient of the ellipsoid's implicit function
        normals.append(g / np.linalg.norm(g, axis=1, keepdims=True))
    points, normals = np.concatenate(points), np.concatenate(normals)
    # Quaternion rotating +z onto the normal (half-way vector construction).
    z = np.array([0.0, 0.0, 1.0])
    half = normals + z
    bad = np.linalg.norm(half, axis=1) < 1e-6
    half[bad] = [1.0, 0.0, 0.0]
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    quats = np.concatenate([(half @ z)[:, None], np.cross(z, half)], axis=1)
    spacing = np.sqrt(4 * np.pi * area.sum() / 3 / n)
    scales = spacing * rng.uniform(0.6, 1.2, size=(n, 2))
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return dict(
        means=f32(points), quats=f32(quats), scales=f32(scales),
        opacities=f32(rng.uniform(0.5, 0.95, size=n)), colors=f32(rng.uniform(0, 1, size=(n, 3))),
    )


def cameras(n: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    from dytact_core.cameras import dome_rig, look_at, intrinsics

    if n == 1:
        cams = [look_at("c0", (0.05, -0.35, 0.15), (0.0, 0.02, 0.04), intrinsics(40.0, size, size), size, size)]
    else:
        cams = dome_rig(n, 0.3, target=(0.0, 0.02, 0.04), width=size, height=size, fov_x_deg=40.0,
                        elevation_deg=(-30.0, 60.0))
    viewmats = torch.tensor(np.stack([c.viewmat for c in cams]), dtype=torch.float32)
    Ks = torch.tensor(np.stack([c.K for c in cams]), dtype=torch.float32)
    return viewmats, Ks


def tile_anchor(proj, opacities: Tensor, colors: Tensor, width: int, height: int, near: float, far: float,
                tile: int = 16):
    """Tiled PyTorch compositing with the contract of ``_torch._rasterize_torch``."""
    from dytact_core.render._torch import RasterMaps, _composite

    C = proj.depths.shape[0]
    tiles_x, tiles_y = -(-width // tile), -(-height // tile)
    per_camera = []
    for c in range(C):
        bbox = proj.bbox[c]  # [N, 4] half-open pixel ranges
        visible = (bbox[:, 0] < bbox[:, 1]) & (bbox[:, 2] < bbox[:, 3])
        tx0, tx1 = bbox[:, 0] // tile, (bbox[:, 1] - 1) // tile  # [N] tile ranges, inclusive
        ty0, ty1 = bbox[:, 2] // tile, (bbox[:, 3] - 1) // tile
        order = torch.sort(proj.depths[c], stable=True).indices  # [N]
        pixel_ids, outputs = [], []
        for ty in range(tiles_y):
            for tx in range(tiles_x):
                hit = visible & (tx0 <= tx) & (tx1 >= tx) & (ty0 <= ty) & (ty1 >= ty)
                ids = order[hit[order]]  # this tile's list, front to back
                ys, xs = torch.meshgrid(torch.arange(ty * tile, min(ty * tile + tile, height)),
                                        torch.arange(tx * tile, min(tx * tile + tile, width)), indexing="ij")
                x, y = xs.reshape(-1), ys.reshape(-1)  # [P]
                pixel_ids.append(y * width + x)
                if ids.numel() == 0:  # nothing here: no features, T = 1
                    zero = colors.new_zeros(x.shape[0])
                    outputs.append((colors.new_zeros((x.shape[0], colors.shape[1] + 4)), zero + 1, zero, zero))
                    continue
                surfels = (proj.Mu[c, ids], proj.Mv[c, ids], proj.means2d[c, ids], proj.centres2d[c, ids],
                           proj.depths[c, ids], proj.normals[c, ids], opacities[ids], colors[ids], bbox[ids])
                outputs.append(checkpoint(_composite, x, y, *surfels, near, far, False, use_reentrant=False))
        index = torch.cat(pixel_ids)  # [H W] in tile order
        maps = []
        for part in zip(*outputs):
            flat = torch.cat(part, dim=0)  # [H W, ...] in tile order
            maps.append(torch.zeros_like(flat).index_copy(0, index, flat))
        per_camera.append(maps)
    features, trans, median, dist = (torch.stack([cam[k] for cam in per_camera]) for k in range(4))
    return RasterMaps(features.reshape(C, height, width, -1), trans.reshape(C, height, width),
                      median.reshape(C, height, width), dist.reshape(C, height, width))


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _profiled(stages: dict[str, float]) -> None:
    """Wrap the kernel's stages so that each call adds its seconds to ``stages``."""
    from dytact_core import render
    from dytact_core.render import _cpu

    def timed(module, name: str, key: str) -> None:
        fn = getattr(module, name)

        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            result = fn(*args, **kwargs)
            stages[key] = stages.get(key, 0.0) + time.perf_counter() - t0
            return result

        setattr(module, name, wrapper)

    for module, name, key in ((render, "project_surfels", "projection"), (_cpu, "project_cpu", "projection (fused)"),
                              (_cpu, "_bin_tiles", "binning"),
                              (_cpu, "_forward", "forward kernel (sort, pack, composite)"),
                              (_cpu, "_backward", "backward kernel"), (_cpu, "_reduce_grads", "gradient sum")):
        timed(module, name, key)


def _measure(scene: str, impl: str, repeats: int, ref_chunk: int, ref_rows: int | None, profile: bool,
             queue) -> None:
    from dytact_core.render import _assemble, _torch, rasterize
    from dytact_core.render._project import project_surfels

    cfg = SCENES[scene]
    params = hand_object_cluster(cfg["n"])
    viewmats, Ks = cameras(cfg["cams"], cfg["size"])
    W = H = cfg["size"]
    rows = H if impl != "reference" or not ref_rows else min(ref_rows, H)
    if rows < H:  # shift the principal point so the band is the middle rows
        Ks = Ks.clone()
        Ks[:, 1, 2] -= (H - rows) // 2

    def step():
        leaves = {k: v.clone().requires_grad_(True) for k, v in params.items()}
        t0 = time.perf_counter()
        if impl == "kernel":
            out = rasterize(**leaves, viewmats=viewmats, Ks=Ks, width=W, height=rows, backend="cpu")
        else:
            proj = project_surfels(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"],
                                   viewmats, Ks, W, rows, 0.01, 100.0)
            if impl == "anchor":
                maps = tile_anchor(proj, leaves["opacities"], leaves["colors"], W, rows, 0.01, 100.0)
            else:
                maps = _torch._rasterize_torch(proj, leaves["opacities"], leaves["colors"], W, rows, 0.01, 100.0,
                                               pixel_chunk=ref_chunk, recompute=True)
            out = _assemble(maps, proj, torch.zeros(len(viewmats), 3), 3)
        t1 = time.perf_counter()
        loss = sum((m * 0.5).sum() for m in (out.colors, out.alphas, out.depth_expected,
                                              out.depth_median, out.normals, out.distortion))
        loss.backward()
        t2 = time.perf_counter()
        return t1 - t0, t2 - t1, t2 - t0

    base_rss = _rss_mb()
    if impl != "reference":
        step()  # warm-up: numba loads (or compiles) its kernels here
    stages: dict[str, float] = {}
    if profile and impl == "kernel":
        _profiled(stages)
    times = [step() for _ in range(repeats)]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_rss
    scale = H / rows
    fwd, bwd, tot = (statistics.median(t[i] for t in times) * scale for i in range(3))
    stages = {k: v / repeats for k, v in stages.items()}  # means per iteration
    if stages:
        stages["the rest"] = sum(t[2] for t in times) / repeats - sum(stages.values())
    queue.put(dict(fwd=fwd, bwd=bwd, tot=tot, peak=peak, rows=rows, stages=stages))


def measure(scene: str, impl: str, repeats: int, ref_chunk: int, ref_rows: int | None,
            profile: bool = False) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_measure, args=(scene, impl, repeats, ref_chunk, ref_rows, profile, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


IMPLS = ("kernel", "anchor", "reference")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--impls", nargs="+", default=list(IMPLS), choices=IMPLS,
                        help="what to time; the kernel always runs, the ratios are against it")
    parser.add_argument("--repeats", type=int, default=7, help="timed iterations of the kernel and the anchor")
    parser.add_argument("--ref-repeats", type=int, default=1, help="timed iterations of the reference")
    parser.add_argument("--ref-chunk", type=int, default=1024, help="pixels per reference chunk")
    parser.add_argument("--ref-rows", type=int, default=None,
                        help="rows the reference renders (times scaled to the full image); 0 = all")
    parser.add_argument("--profile", action="store_true", help="split the kernel's time into its stages")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; times in ms (median), "
          f"peak = max-RSS growth in MB; speed-up = its fwd+bwd / the kernel's")
    header = (f"{'scene':5} {'impl':9} {'forward':>10} {'backward':>10} {'fwd+bwd':>10} {'peak MB':>9} "
              f"{'speed-up fwd+bwd':>17}")
    print(header)
    print("-" * len(header))
    for scene in args.scenes:
        results = {"kernel": measure(scene, "kernel", args.repeats, args.ref_chunk, None, args.profile)}
        if "anchor" in args.impls:
            results["anchor"] = measure(scene, "anchor", args.repeats, args.ref_chunk, None)
        if "reference" in args.impls:
            rows = SCENES[scene]["ref_rows"] if args.ref_rows is None else args.ref_rows
            results["reference"] = measure(scene, "reference", args.ref_repeats, args.ref_chunk, rows)
        kernel = results["kernel"]
        for name, r in results.items():
            note = "" if r["rows"] == SCENES[scene]["size"] else f"  ({r['rows']}-row band, scaled)"
            ratio = "" if name == "kernel" else f"{r['tot'] / kernel['tot']:.1f}x"
            print(f"{scene:5} {name:9} {r['fwd'] * 1e3:10.1f} {r['bwd'] * 1e3:10.1f} {r['tot'] * 1e3:10.1f} "
                  f"{r['peak']:9.0f} {ratio:>17}{note}", flush=True)
        if kernel["stages"]:
            total = sum(kernel["stages"].values())
            print(f"{scene:5} kernel stages (mean ms per fwd+bwd): " + ", ".join(
                f"{k} {v * 1e3:.1f} ({100 * v / total:.0f}%)" for k, v in kernel["stages"].items()), flush=True)


if __name__ == "__main__":
    main()
