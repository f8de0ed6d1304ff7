"""Seconds per frame of the cpu preset at a real rig's size, and how they grow.

A window of W frames costs its steps (FitConfig.iterations of them, each
rendering cameras_per_step views) plus what is done once per window or per
re-tracking (the object poses chosen for every frame, the fit's health).
This times both on synthetic captures of W frames: the median of --steps
single steps after a warm-up, and one re-tracking of every frame, then
prints seconds per frame = (iterations x step + (len(retrack) + 1) x
re-tracking) / W, and what a 100-frame sequence takes on one machine and on
N machines (`dytact batch --chunk`, one chunk per machine). Rows vary the
cameras, the image size and the surfels per face against the first row.

    .venv/bin/python bench/real_size.py [--sizes 640x480x8 640x480x4 320x240x8] [--surfels-per-face 3 9]
        [--window 8] [--steps 4] [--machines 4]
"""
from __future__ import annotations

import argparse
import statistics
import time

from dytact_core.fit import fit_window, init_state, preset
from dytact_core.fit.data import FitData
from dytact_core.fit.tracking import retrack_objects
from dytact_core.synth import SynthConfig, generate_capture


def measure(width: int, height: int, views: int, surfels_per_face: int, window: int, steps: int) -> dict:
    capture = generate_capture(SynthConfig(frames=window, views=views, heldout_views=0, width=width, height=height))
    cfg = preset("cpu", surfels_per_face=surfels_per_face)
    state = init_state(capture, cfg.override(iterations=10**6))
    data = FitData.from_capture(capture, cfg)
    fit_window(capture, (0, window), state, data=data, progress=False, stop_after=2)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fit_window(capture, (0, window), state, data=data, progress=False, stop_after=1)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    retrack_objects(state, data, 0, window)
    retrack = time.perf_counter() - t0
    step = statistics.median(times)
    per_frame = (cfg.iterations * step + (len(cfg.retrack) + 1) * retrack) / window
    return {"step": step, "retrack": retrack, "per_frame": per_frame, "surfels": state.model.num_surfels(),
            "iterations": cfg.iterations, "cameras_per_step": cfg.cameras_per_step}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=["640x480x8", "640x480x4", "320x240x8"],
                   help="WxHxC: image size and cameras of the capture")
    p.add_argument("--surfels-per-face", type=int, nargs="+", default=[3, 9])
    p.add_argument("--window", type=int, default=8, help="frames per window (dytact process's default)")
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--machines", type=int, default=4, help="machines for the chunked estimate")
    args = p.parse_args(argv)
    rows = []
    for size in args.sizes:
        w, h, c = (int(x) for x in size.split("x"))
        for spf in args.surfels_per_face if size == args.sizes[0] else args.surfels_per_face[:1]:
            r = measure(w, h, c, spf, args.window, args.steps)
            rows.append((f"{w}x{h}", c, spf, r))
            print(f"measured {w}x{h} x {c} cameras, {spf} surfels per face: {r['step']:.3f} s/step", flush=True)
    base = rows[0][3]["per_frame"]
    cfg = rows[0][3]
    print(f"\ncpu preset: {cfg['iterations']} steps per window of {args.window} frames, "
          f"{cfg['cameras_per_step']} camera(s) per step; 100 frames on {args.machines} machines = "
          f"{-(-100 // args.machines)} frames each")
    print("| size | cameras | surfels per face (surfels) | s/step | re-tracking s | s/frame | vs first "
          f"| 100 frames, 1 machine | 100 frames, {args.machines} machines |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size, c, spf, r in rows:
        one = 100 * r["per_frame"] / 60
        many = -(-100 // args.machines) * r["per_frame"] / 60
        print(f"| {size} | {c} | {spf} ({r['surfels']}) | {r['step']:.3f} | {r['retrack']:.1f} | "
              f"{r['per_frame']:.1f} | {r['per_frame'] / base:.2f}x | {one:.0f} min | {many:.0f} min |")


if __name__ == "__main__":
    main()
