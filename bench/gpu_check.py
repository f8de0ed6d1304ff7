"""GPU check: gsplat's CUDA backend against the CPU kernel, timings, and a short fit.

    .venv/bin/python bench/gpu_check.py                  # every part, < 8 min on one H100
    .venv/bin/python bench/gpu_check.py --parts parity timing --repeats 5
    .venv/bin/python bench/gpu_check.py --parts fit --steps 300

Parts:
  parity  the parity scenes of tests/test_render.py in float32: the gsplat
          backend against the CPU kernel with convention "gsplat" (the same
          function, see dytact_core/render/_gsplat.py): the largest error per
          map (the expected depth times alpha), the share of pixels beyond
          1e-5 in any map, the largest relative gradient
          error per parameter; "ok" where the CPU tests' tolerances hold
          (forward 1e-5, gradients 1e-4 relative). gsplat's tile culling can
          drop a faint fringe the CPU kernel keeps: the share shows its size.
  timing  scenes S1-S4 of bench/rasterizer.py, forward + backward medians
          (after one warm-up), gsplat on CUDA against the CPU kernel.
  fit     the "paper" preset on the benchmark's sphere capture on CUDA with
          the gsplat backend for --steps steps: seconds per step (median)
          and the held-out PSNR at the end.

It needs a CUDA build of torch and gsplat 1.5.3 with its dependencies
(`pip install gsplat==1.5.3`; the make test install has --no-deps and lacks
rich and ninja, which the build uses). gsplat compiles its CUDA extension on
first use (minutes, with the CUDA toolkit; cached afterwards): that build is
timed apart, before the parts, and counts against --budget like the rest.
Without CUDA it says so and exits 0; a failing part is reported and the
others still run (exit 1).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
import traceback
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
PARTS = ("parity", "timing", "fit")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    p.add_argument("--repeats", type=int, default=5, help="timed fwd+bwd iterations per scene and device")
    p.add_argument("--steps", type=int, default=300, help="fitting steps of the paper preset")
    p.add_argument("--budget", type=float, default=450.0,
                   help="seconds for everything; the fit stops early to stay within it")
    args = p.parse_args(argv)
    for name in ("repeats", "steps", "budget"):
        if getattr(args, name) <= 0:
            p.error(f"--{name} must be positive, got {getattr(args, name)}")
    return args


def _sync() -> None:
    torch.cuda.synchronize()


# -- parity ---------------------------------------------------------------------------------
def parity() -> bool:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_render import MAPS, PARAMS, SCENES, _contract, _rel_err, make_scene

    from dytact_core.render import rasterize

    def render(scene: dict, device: str, backend: str):
        params = {k: scene[k].float().to(device).clone().requires_grad_(True) for k in PARAMS}
        out = rasterize(
            **params, viewmats=scene["viewmats"].float().to(device), Ks=scene["Ks"].float().to(device),
            width=scene["width"], height=scene["height"], background=scene["background"].float().to(device),
            far=scene["far"], backend=backend, convention="gsplat",
        )
        _contract([getattr(out, m).cpu() for m in MAPS]).backward()
        return out, {k: v.grad.cpu() for k, v in params.items()}

    ok = True
    print("parity: gsplat (CUDA) against the CPU kernel, convention 'gsplat', float32")
    for kind in SCENES:
        scene = make_scene(kind)
        cpu, g_cpu = render(scene, "cpu", "cpu")
        gpu, g_gpu = render(scene, "cuda", "gsplat")
        errs, beyond = {}, 0.0
        for m in MAPS:
            a, b = getattr(gpu, m).detach().cpu().double(), getattr(cpu, m).detach().double()
            if m == "depth_expected":  # compare what is composited: dividing by a small alpha
                a = a * gpu.alphas.detach().cpu().double()  # magnifies float32 rounding
                b = b * cpu.alphas.detach().double()
            diff = (a - b).abs()
            errs[m] = float(diff.max())
            beyond = max(beyond, float((diff > 1e-5).double().mean()))
        grads = {k: _rel_err(g_cpu[k].double(), g_gpu[k].double()) for k in PARAMS}
        good = max(errs.values()) < 1e-5 and max(grads.values()) < 1e-4
        ok &= good
        print(f"  {kind:16} {'ok' if good else 'DIFFERS'}  forward max "
              + " ".join(f"{m} {e:.1e}" for m, e in errs.items())
              + f"; pixels > 1e-5: {100 * beyond:.2f}%; gradients max rel "
              + " ".join(f"{k} {e:.1e}" for k, e in grads.items()), flush=True)
    return ok


# -- timing ---------------------------------------------------------------------------------
def timing(repeats: int) -> bool:
    sys.path.insert(0, str(ROOT / "bench"))
    from rasterizer import SCENES, cameras, hand_object_cluster

    from dytact_core.render import rasterize

    def fwd_bwd(params: dict, viewmats, Ks, size: int, device: str, backend: str) -> float:
        leaves = {k: v.to(device).clone().requires_grad_(True) for k, v in params.items()}
        if device == "cuda":
            _sync()
        t0 = time.perf_counter()
        out = rasterize(**leaves, viewmats=viewmats.to(device), Ks=Ks.to(device), width=size, height=size,
                        backend=backend)
        loss = sum((m * 0.5).sum() for m in (out.colors, out.alphas, out.depth_expected,
                                              out.depth_median, out.normals, out.distortion))
        loss.backward()
        if device == "cuda":
            _sync()
        return time.perf_counter() - t0

    print(f"timing: fwd+bwd medians of {repeats} after one warm-up, ms; CPU kernel with "
          f"{torch.get_num_threads()} torch threads")
    print(f"  {'scene':5} {'gsplat CUDA':>12} {'CPU kernel':>12} {'ratio':>8}")
    for name, cfg in SCENES.items():
        params = hand_object_cluster(cfg["n"])
        viewmats, Ks = cameras(cfg["cams"], cfg["size"])
        row = {}
        for device, backend in (("cuda", "gsplat"), ("cpu", "cpu")):
            fwd_bwd(params, viewmats, Ks, cfg["size"], device, backend)
            row[backend] = statistics.median(
                fwd_bwd(params, viewmats, Ks, cfg["size"], device, backend) for _ in range(repeats)
            )
        print(f"  {name:5} {row['gsplat'] * 1e3:12.2f} {row['cpu'] * 1e3:12.1f} "
              f"{row['cpu'] / row['gsplat']:7.1f}x", flush=True)
    return True


# -- fit ------------------------------------------------------------------------------------
def fit(steps: int, deadline: float) -> bool:
    from dytact_core.benchmark import default_cases
    from dytact_core.evaluate import heldout_metrics
    from dytact_core.fit import fit_window, init_state, preset
    from dytact_core.fit.data import FitData
    from dytact_core.synth import generate_capture

    t0 = time.perf_counter()
    case = default_cases()[0]
    capture = generate_capture(case.synth)
    cam = capture.cameras[0]
    print(f"fit: {case.name}, {capture.num_frames} frames x {capture.num_cameras} views at "
          f"{cam.width}x{cam.height}, synthesized in {time.perf_counter() - t0:.1f} s", flush=True)
    cfg = preset("paper", iterations=10**6, device="cuda", backend="gsplat")
    state = init_state(capture, cfg)
    data = FitData.from_capture(capture, cfg)
    times = []
    for _ in range(steps):
        if time.perf_counter() > deadline:
            print(f"  stopped after {len(times)} steps to stay within --budget")
            break
        t = time.perf_counter()
        fit_window(capture, (0, capture.num_frames), state, data=data, progress=False, stop_after=1)
        _sync()
        times.append(time.perf_counter() - t)
    heldout = heldout_metrics(state.model, capture, backend="gsplat")
    print(f"  {len(times)} steps, {statistics.median(times[1:] or times):.3f} s/step (median, first "
          f"{times[0]:.1f} s), {state.model.num_surfels()} surfels; held-out PSNR "
          f"{heldout['psnr']:.2f} dB", flush=True)
    return True


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        print(f"bench/gpu_check.py: no CUDA device here (torch {torch.__version__}, "
              f"torch.cuda.is_available() is False); nothing to check. Run it on a machine with a GPU, "
              f"a CUDA build of torch and gsplat 1.5.3.")
        return 0
    start = time.perf_counter()
    print(f"device: {torch.cuda.get_device_name()}, torch {torch.__version__}")
    try:
        import gsplat
        from gsplat.cuda._backend import _C  # builds the extension on first use

        if _C is None:  # gsplat leaves it unset where it finds no CUDA toolkit
            raise ImportError("gsplat found no CUDA toolkit to build its extension with")
    except Exception:
        traceback.print_exc()
        print("bench/gpu_check.py: gsplat's CUDA extension is not usable: pip install gsplat==1.5.3")
        return 1
    print(f"gsplat {gsplat.__version__}: extension ready in {time.perf_counter() - start:.1f} s", flush=True)
    ok = True
    for part in args.parts:
        try:
            if part == "parity":
                ok &= parity()
            elif part == "timing":
                ok &= timing(args.repeats)
            else:
                ok &= fit(args.steps, start + args.budget)
        except Exception:
            traceback.print_exc()
            print(f"part {part!r} failed")
            ok = False
    print(f"total {time.perf_counter() - start:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
