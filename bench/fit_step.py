"""Seconds per fitting step on a default-resolution capture, and what sets them.

Times single optimisation steps (median of --steps, after a warm-up that
compiles the kernel) for torch intra-op thread counts and the CPU kernel's
tile sizes side by side, with the "cpu" preset at the benchmark's resolution
(one pixel <= 1.4 mm at the hand). Every row fits the same capture from the
same start, so the rows differ only in the setting.

    .venv/bin/python bench/fit_step.py [--steps 8] [--cameras 1] [--threads 1 2] [--tiles 8 16]

``--profile`` instead splits the timed steps (first thread count and tile)
into their stages, at the benchmark's resolution and at 640 x 480 with 8
cameras per step (``--profile-sizes`` picks others):

    .venv/bin/python bench/fit_step.py --profile --threads 1

Each stage is a set of functions wrapped with a timer; a stage's seconds are
exclusive (a stage called inside another is subtracted from the outer one),
so the rows add up to the whole step. "autograd, rest" is ``loss.backward``
less the rasterizer's backward: the backward of the projection, the posing,
the losses and the regularisers, which autograd runs as one graph.
"""
from __future__ import annotations

import argparse
import statistics
import time

from dytact_core.fit import fit_window, init_state, preset
from dytact_core.fit.data import FitData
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
    p.add_argument("--profile", action="store_true", help="split a step into its stages instead (see above)")
    p.add_argument("--profile-sizes", nargs="+", default=["bench", "640x480x8"],
                   help="captures to profile: 'bench' (the benchmark's resolution, --cameras per step) "
                        "or WxHxC (C cameras per step, all of the capture's views)")
    args = p.parse_args()
    if args.profile:
        for size in args.profile_sizes:
            _profile(size, args)
        return
    capture = generate_capture(SynthConfig(frames=5, views=8, heldout_views=0, width=None, height=None))
    w = capture.cameras[0].width
    print(f"capture: {capture.num_frames} frames, {capture.num_cameras} views at {w}x{w}; "
          f"{args.cameras} cameras per step")
    rows = []
    for threads in args.threads:
        for tile in args.tiles:
            _cpu.TILE = tile
            times, n = _time_steps(capture, threads, args.cameras, args.warmup, args.steps)
            rows.append((threads, tile, statistics.median(times), n))
    base = rows[0][2]
    print("| torch threads | tile | s/step (median) | vs first | surfels |")
    print("|---|---|---|---|---|")
    for threads, tile, sec, n in rows:
        print(f"| {threads} | {tile} | {sec:.3f} | {sec / base:.2f}x | {n} |")


def _time_steps(capture, threads: int, cameras: int, warmup: int, steps: int,
                before=None) -> tuple[list[float], int]:
    """Seconds of each of `steps` single steps after `warmup` steps; the final surfel count.
    `before` (if given) is called once, before the first timed step."""
    cfg = preset("cpu", iterations=10**6, cameras_per_step=cameras, threads=threads)
    state = init_state(capture, cfg)
    data = FitData.from_capture(capture, cfg)
    fit_window(capture, (0, capture.num_frames), state, data=data, progress=False, stop_after=warmup)
    if before is not None:
        before()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fit_window(capture, (0, capture.num_frames), state, data=data, progress=False, stop_after=1)
        times.append(time.perf_counter() - t0)
    return times, state.model.num_surfels()


# -- --profile ---------------------------------------------------------------------------
# Stage -> (module path, attribute path) of the functions it covers.
STAGES = {
    "posing (LBS, binding, object poses)": [("dytact_core.fit.model", "DyTactModel.scene")],
    "projection": [("dytact_core.render", "project_surfels"), ("dytact_core.render._cpu", "_ProjectCPU.forward")],
    "raster fwd: numba kernels": [("dytact_core.render._cpu", "_bin_tiles"), ("dytact_core.render._cpu", "_forward")],
    "raster fwd: glue (checks, conversions, maps)": [("dytact_core.fit.window", "rasterize"),
                                                     ("dytact_core.fit.views", "rasterize"),
                                                     ("dytact_core.render._cpu", "_RasterizeCPU.forward")],
    "raster bwd: numba kernels": [("dytact_core.render._cpu", "_backward"),
                                  ("dytact_core.render._cpu", "_reduce_grads")],
    "projection bwd (fused)": [("dytact_core.render._cpu", "_ProjectCPU.backward")],
    "raster bwd: glue (conversions, gradient sums)": [("dytact_core.render._cpu", "_RasterizeCPU.backward")],
    "losses: photometric (L1 + SSIM), compositing": [
        ("dytact_core.fit.window", "photometric_loss"), ("dytact_core.fit.data", "FitData.composite")],
    "losses: mask, distortion, normal": [
        ("dytact_core.fit.window", "mask_loss"), ("dytact_core.fit.window", "distortion_loss"),
        ("dytact_core.fit.window", "normal_consistency_loss")],
    "losses: penetration": [("dytact_core.fit.window", "_penetration")],
    "losses: regularisers, smoothness, sum": [
        ("dytact_core.fit.window", n) for n in ("position_regularizer", "scale_regularizer", "isotropy_loss",
                                                "visible_from_radii", "pose_smoothness", "combine_losses")],
    "autograd, rest (backward of all but the raster)": [("torch", "Tensor.backward")],
    "contact voxels": [("dytact_core.fit.window", "_contact_masks")],
    "density control (statistics, grow, prune)": [
        ("dytact_core.surfels.strategy", f"{c}.{m}") for c in ("ContactGuidedStrategy", "DefaultStrategy")
        for m in ("step_pre_backward", "step_post_backward")] + [("dytact_core.fit.window", "slice_info")],
    "optimizer (Adam, zero_grad)": [("torch.optim", "Adam.step"), ("torch.optim", "Optimizer.zero_grad")],
    "step: Python and small tensor ops": [("dytact_core.fit.window", "_train_step")],
}
OUTSIDE = "fit_window around the step"


class _StageClock:
    """Exclusive seconds per stage: time spent inside a nested stage's call is
    charged to it, not to the stage that called it."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[list] = []  # [stage, start, nested seconds]

    def wrap(self, stage: str, fn):
        def timed(*args, **kwargs):
            self._stack.append([stage, time.perf_counter(), 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                _, t0, nested = self._stack.pop()
                total = time.perf_counter() - t0
                self.seconds[stage] = self.seconds.get(stage, 0.0) + total - nested
                if self._stack:
                    self._stack[-1][2] += total

        return timed

    def install(self) -> None:
        import importlib

        for stage, targets in STAGES.items():
            for module_name, attr in targets:
                owner = importlib.import_module(module_name)
                *path, name = attr.split(".")
                for part in path:
                    owner = getattr(owner, part, None)
                fn = None if owner is None else (owner.__dict__ if isinstance(owner, type) else vars(owner)).get(name)
                if fn is None:  # not in this version of the code (the table is for comparing trees)
                    continue
                if isinstance(fn, staticmethod):
                    setattr(owner, name, staticmethod(self.wrap(stage, fn.__func__)))
                else:
                    setattr(owner, name, self.wrap(stage, fn))


def _profile(size: str, args) -> None:
    if size == "bench":
        capture = generate_capture(SynthConfig(frames=5, views=8, heldout_views=0, width=None, height=None))
        cameras = args.cameras
    else:
        try:
            w, h, cameras = (int(v) for v in size.split("x"))
        except ValueError:
            raise SystemExit(f"--profile-sizes: {size!r} is neither 'bench' nor WxHxC") from None
        capture = generate_capture(SynthConfig(frames=5, views=cameras, heldout_views=0, width=w, height=h))
    cam = capture.cameras[0]
    _cpu.TILE = args.tiles[0]
    clock = _StageClock()
    clock.install()
    times, n = _time_steps(capture, args.threads[0], cameras, args.warmup, args.steps, before=clock.seconds.clear)
    # The clock holds the timed steps only (cleared after the warm-up): mean seconds per step.
    mean = sum(times) / len(times)
    stages = {k: v / len(times) for k, v in clock.seconds.items()}
    stages[OUTSIDE] = mean - sum(stages.values())
    print(f"\nprofile: {cam.width}x{cam.height}, {cameras} cameras per step, {n} surfels, "
          f"{args.threads[0]} torch thread(s), tile {args.tiles[0]}; {len(times)} steps, "
          f"mean {mean:.3f} s, median {statistics.median(times):.3f} s")
    print("| stage | s/step (mean) | share |")
    print("|---|---|---|")
    for stage in list(STAGES) + [OUTSIDE]:
        sec = stages.get(stage, 0.0)
        print(f"| {stage} | {sec:.4f} | {100 * sec / mean:.1f}% |")


if __name__ == "__main__":
    main()
