"""Benchmark: numba CPU kernel vs the dense PyTorch reference rasterizer.

    .venv/bin/python bench/rasterizer.py            # all scenes
    .venv/bin/python bench/rasterizer.py --scenes S1 --repeats 5

Scenes (surfels sampled on a hand-like cluster next to a ball, normals along
the surface, spacing-sized scales):
  S1  10k surfels, 1 camera, 128 x 128
  S2  10k surfels, 1 camera, 256 x 256
  S3  50k surfels, 1 camera, 256 x 256
  S4  S1 seen by 8 cameras (dome), 128 x 128 each

Each (scene, implementation) runs in a fresh process: for the kernel one
untimed warm-up (numba loads or compiles its kernels there; the reference
has nothing to warm up), then `repeats` timed iterations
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


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _measure(scene: str, impl: str, repeats: int, ref_chunk: int, ref_rows: int | None, queue) -> None:
    from dytact_core.render import _torch, rasterize
    from dytact_core.render._project import project_surfels
    from dytact_core.render import _assemble

    cfg = SCENES[scene]
    params = hand_object_cluster(cfg["n"])
    viewmats, Ks = cameras(cfg["cams"], cfg["size"])
    W = H = cfg["size"]
    rows = H if impl == "cpu" or not ref_rows else min(ref_rows, H)
    if rows < H:  # shift the principal point so the band is the middle rows
        Ks = Ks.clone()
        Ks[:, 1, 2] -= (H - rows) // 2

    def step():
        leaves = {k: v.clone().requires_grad_(True) for k, v in params.items()}
        t0 = time.perf_counter()
        if impl == "cpu":
            out = rasterize(**leaves, viewmats=viewmats, Ks=Ks, width=W, height=rows, backend="cpu")
        else:
            proj = project_surfels(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"],
                                   viewmats, Ks, W, rows, 0.01, 100.0)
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
    if impl == "cpu":
        step()  # warm-up: numba loads (or compiles) its kernels here
    times = [step() for _ in range(repeats)]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_rss
    scale = H / rows
    fwd, bwd, tot = (statistics.median(t[i] for t in times) * scale for i in range(3))
    queue.put(dict(fwd=fwd, bwd=bwd, tot=tot, peak=peak, rows=rows))


def measure(scene: str, impl: str, repeats: int, ref_chunk: int, ref_rows: int | None) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_measure, args=(scene, impl, repeats, ref_chunk, ref_rows, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--repeats", type=int, default=7, help="timed iterations of the kernel")
    parser.add_argument("--ref-repeats", type=int, default=1, help="timed iterations of the reference")
    parser.add_argument("--ref-chunk", type=int, default=1024, help="pixels per reference chunk")
    parser.add_argument("--ref-rows", type=int, default=None,
                        help="rows the reference renders (times scaled to the full image); 0 = all")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; times in ms (median), "
          f"peak = max-RSS growth in MB")
    header = (f"{'scene':5} {'impl':9} {'forward':>10} {'backward':>10} {'fwd+bwd':>10} {'peak MB':>9} "
              f"{'speed-up fwd+bwd':>17}")
    print(header)
    print("-" * len(header))
    for scene in args.scenes:
        cpu = measure(scene, "cpu", args.repeats, args.ref_chunk, None)
        rows = SCENES[scene]["ref_rows"] if args.ref_rows is None else args.ref_rows
        ref = measure(scene, "reference", args.ref_repeats, args.ref_chunk, rows)
        for name, r in (("kernel", cpu), ("reference", ref)):
            note = "" if r["rows"] == SCENES[scene]["size"] else f"  ({r['rows']}-row band, scaled)"
            ratio = f"{ref['tot'] / cpu['tot']:.1f}x" if name == "kernel" else ""
            print(f"{scene:5} {name:9} {r['fwd'] * 1e3:10.1f} {r['bwd'] * 1e3:10.1f} {r['tot'] * 1e3:10.1f} "
                  f"{r['peak']:9.0f} {ratio:>17}{note}", flush=True)


if __name__ == "__main__":
    main()
