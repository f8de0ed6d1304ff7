"""`dytact synth`: write a synthetic capture with ground truth and print its summary."""
from __future__ import annotations

import argparse
from pathlib import Path

from dytact_core.errors import ConfigError


def _resolution(text: str) -> tuple[int, int] | None:
    """'auto', 'N' (square) or 'WxH'."""
    if text == "auto":
        return None
    try:
        if "x" in text:
            w, h = text.lower().split("x")
            return int(w), int(h)
        n = int(text)
        return n, n
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be 'auto', N or WxH, got {text!r}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="synthesize a capture with exact ground truth",
        description="Render a hand grasping (or handing over) an object on a camera dome, with exact "
                    "ground-truth contact, tracker-noised MANO input and a noisy object sample.",
    )
    p.add_argument("--out", required=True, type=Path, help="output capture folder")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists (atomically)")
    p.add_argument("--views", type=int, default=8, help="training cameras (default 8)")
    p.add_argument("--heldout-views", type=int, default=2, help="held-out cameras (default 2)")
    p.add_argument("--frames", type=int, default=16, help="frames (default 16)")
    p.add_argument("--resolution", type=_resolution, default=None,
                   help="'auto' (default: smallest size with <= 1.4 mm per pixel at the hand), N or WxH")
    p.add_argument("--object", default="sphere", help="sphere | box | cylinder | mug (default sphere)")
    p.add_argument("--scenario", default="grasp", help="grasp | handover (default grasp)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-rot-deg", type=float, default=3.0, help="tracker rotation noise per joint (deg)")
    p.add_argument("--noise-transl-mm", type=float, default=3.0, help="tracker translation noise (mm)")
    p.add_argument("--noise-betas", type=float, default=0.5, help="tracker shape error (std per beta)")
    p.add_argument("--realism", default="clean", metavar="NAME",
                   help="a named set of realism options: clean (default) | rig (what a real rig adds: a cluttered "
                        "background, masks up to 3 px off, read noise, JPEG, exposure and white balance, "
                        "calibration error, a drifting tracker)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="set any SynthConfig field, after --realism and the options above (repeatable), e.g. "
                        "--set background=texture --set mask_error_px=2 --set masks=false --set jpeg_quality=85")
    p.set_defaults(func=run)


def _overrides(items: list[str]) -> dict:
    """--set KEY=VALUE pairs as SynthConfig fields, each parsed by its field's type."""
    from dytact_core.fit.fields import field_types, typed_value
    from dytact_core.synth.generate import SynthConfig

    keys = sorted(field_types(SynthConfig))
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in keys:
            raise ConfigError(f"synth: --set {item!r}: expected KEY=VALUE with KEY one of {keys}")
        out[key] = typed_value(SynthConfig, key, value, "synth", key, text=True)
    return out


def _folder_size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from dytact_core.capture import save_capture, write_png
    from dytact_core.paths import atomic_output, refuse_existing
    from dytact_core.synth.generate import REALISM_FIELDS, SynthConfig, generate_capture, mm_per_pixel
    from dytact_core.viz.sheet import contact_sheet, grasp_frame

    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"synth: field '--out' is {str(args.out)!r}, which exists and is not a folder")
    refuse_existing(args.out, args.overwrite)  # before synthesizing, which takes a while
    width, height = args.resolution if args.resolution else (None, None)
    fields = dict(views=args.views, heldout_views=args.heldout_views, frames=args.frames, width=width,
                  height=height, object=args.object, scenario=args.scenario, seed=args.seed,
                  noise_rot_deg=args.noise_rot_deg, noise_transl_mm=args.noise_transl_mm,
                  noise_betas=args.noise_betas)
    cfg = SynthConfig.preset(args.realism, **{**fields, **_overrides(args.overrides)})
    cfg.validate()
    start = time.perf_counter()
    capture = generate_capture(cfg)
    t_gen = time.perf_counter() - start
    frame = grasp_frame(capture)
    with atomic_output(args.out, args.overwrite) as staged:
        save_capture(capture, staged)
        t_total = time.perf_counter() - start
        sheet = contact_sheet(capture, frame)
        # write_png, not cv2.imwrite (which returns False on a full disk): a failed write raises.
        write_png(staged / "contact_sheet.png", sheet)

    cam = capture.cameras[0]
    gt = capture.gt
    hand_points = np.concatenate([v.mean(axis=1) for v in gt.hand_vertices.values()])
    footprint = mm_per_pixel(capture.cameras, hand_points)
    print(f"synthetic capture -> {args.out}")
    print(f"  scenario {cfg.scenario}, object {cfg.object}, seed {cfg.seed}, hands {sorted(capture.hands)}")
    print(f"  frames {capture.num_frames}, views {capture.num_cameras} training + {len(gt.heldout_cameras)} held out, "
          f"resolution {cam.width}x{cam.height}")
    print(f"  mm per pixel at the hand: max {footprint.max():.3f}, median {np.median(footprint):.3f}")
    realism = {k: v for k, v in capture.meta["config"].items() if k in REALISM_FIELDS}
    print("  realism: " + (", ".join(f"{k}={v}" for k, v in realism.items()) if realism else "none (clean)"))
    print(f"  contact (tau = {gt.tau * 1e3:.1f} mm), fraction of hand vertices per frame:")
    phases = capture.meta["phases"]
    sides = sorted(gt.distance)
    print("    frame  phase            " + "  ".join(f"{s:>6}" for s in sides))
    for t in range(capture.num_frames):
        fr = "  ".join(f"{(gt.distance[s][t] < gt.tau).mean():6.3f}" for s in sides)
        print(f"    {t:5d}  {phases[t]:<15}  {fr}")
    for s in sides:
        acc = gt.accumulated[s]
        print(f"  {s}: {int((gt.contact_frames[s] > 0).sum())} vertices touch in some frame, "
              f"max accumulated contact {acc.max():.2f}")
    size = _folder_size(args.out)
    print(f"  time: {t_gen:.1f} s to synthesize, {t_total:.1f} s with writing")
    print(f"  size on disk: {size / 2**20:.2f} MiB")
    print(f"  contact sheet (frame {frame}): {args.out / 'contact_sheet.png'}")
    return 0
