"""Seconds per fitting step on a default-resolution capture, and what sets them.

Times single optimisation steps (median of --steps, after a warm-up that
compiles the kernel) for torch intra-op thread counts and the CPU kernel's
tile sizes side by side, with the "cpu" preset at the benchmark's resolution
(one pixel <= 1.4 mm at the hand). Every row fits the same capture from the
same start, so the rows differ only in the setting.

    .venv/bin/python bench/fit_step.py [--steps 8] [--cameras 1] [--threads 1 2] [--tiles 8 16]
"""
from __future__ import annotations

import argparse
import statistics
import time

from dytact_core.fit import fit_window, init_state, preset
from dytact_core.fit.window import FitData
from dytact_core.render import _cpu
from dytact_core.synth import SynthConfig, generate_capture


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--cameras", type=int, default=1, help="cameras rendered per step (the cpu preset: 1)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--tiles", type=int, nargs="+", default=[_cpu.TILE],
                   help="tile sides of the CPU kernel to compare (default: the kernel's)")
    p.add_argument("--warmup", type=int, default=2, help="steps before timing (more: a denser model)")
    args = p.parse_args()
    capture = generate_capture(SynthConfig(frames=5, views=8, heldout_views=0, width=None, height=None))
    w = capture.cameras[0].width
    print(f"capture: {capture.num_frames} frames, {capture.num_cameras} views at {w}x{w}; "
          f"{args.cameras} cameras per step")
    rows = []
    for threads in args.threads:
        for tile in args.tiles:
            _cpu.TILE = tile
            cfg = preset("cpu", iterations=10**6, cameras_per_step=args.cameras, threads=threads)
            state = init_state(capture, cfg)
            data = FitData.from_capture(capture, cfg)
            fit_window(capture, (0, capture.num_frames), state, data=data, progress=False, stop_after=args.warmup)
            times = []
            for _ in range(args.steps):
                t0 = time.perf_counter()
                fit_window(capture, (0, capture.num_frames), state, data=data, progress=False, stop_after=1)
                times.append(time.perf_counter() - t0)
            rows.append((threads, tile, statistics.median(times), state.model.num_surfels()))
    base = rows[0][2]
    print("| torch threads | tile | s/step (median) | vs first | surfels |")
    print("|---|---|---|---|---|")
    for threads, tile, sec, n in rows:
        print(f"| {threads} | {tile} | {sec:.3f} | {sec / base:.2f}x | {n} |")


if __name__ == "__main__":
    main()
