"""`dytact fit CAPTURE_DIR --out DIR`: fit a capture and write its contacts."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from dytact_core.errors import ConfigError


def parse_overrides(items: list[str]) -> dict[str, str]:
    """["iterations=100", "density.enabled=false"] -> {"iterations": "100", "density.enabled": "false"}.

    The values stay text: :func:`dytact_core.fit.config.apply_overrides`
    parses each by the type of the field it sets, and refuses what does not
    fit (``tau=inf``, ``iterations=1.5``, ``density.enabled=maybe``, ``lr=5``).
    """
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set: expected KEY=VALUE, got {item!r}")
        out[key.strip()] = text
    return out


def add_fit_options(p: argparse.ArgumentParser, window: int | None = None) -> None:
    """Options shared by every command that fits (fit, eval, demo, nodes).

    `window`: the command's own frames per window, where it differs from the
    presets' 0 (`process` and `replay` fit a stream in windows of 8); the
    help states it, so it says what runs (tests/test_cli_help.py)."""
    p.add_argument("--preset", default="cpu", help="paper | cpu | tiny (default cpu)")
    p.add_argument("--iterations", type=int, default=None, help="steps per window (default: the preset's)")
    p.add_argument("--window", type=int, default=window,
                   help=f"frames per window, 0 = all (default {0 if window is None else window})")
    p.add_argument("--stride", type=int, default=None, help="frames between window starts (default: window)")
    p.add_argument("--mano-dir", default=None, help="folder with MANO_*.pkl (uses the official MANO model)")
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config field, e.g. --set density.contact_guided=false")


def config_from_args(args: argparse.Namespace):
    from dytact_core.fit import preset

    overrides = parse_overrides(args.set)
    for name in ("iterations", "window", "stride"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.mano_dir is not None:
        overrides.update(hand_model="mano", mano_dir=args.mano_dir)
    if args.device is not None:
        overrides["device"] = args.device
    if args.seed is not None:
        overrides["seed"] = args.seed
    return preset(args.preset, **overrides)


def verdict(warnings: list[str], reasons: bool = True) -> list[str]:
    """The last lines of a fit's report: whether to trust its contacts, in plain words.

    The fit health's warnings (:mod:`dytact_core.fit.health`) go to stderr
    when the fit ends, which can be many lines of contact counts above the
    end of the report, where a user looks; so the verdict comes last, with
    each failed check's gist (the warning up to its first colon) unless
    `reasons` is False (where the WARNING lines are printed right above)."""
    if not warnings:
        return ["fit quality: OK (the training-view PSNR, per-frame residual, hand correction and foreground "
                "checks passed)"]
    lines = [f"DO NOT TRUST these contacts: the fit failed {len(warnings)} quality check(s)"
             + (":" if reasons else "; the WARNING lines say which")]
    return lines + ([f"  - {w.split(': ')[0]}" for w in warnings] if reasons else [])


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit a capture and write its contacts",
        description="Fit hand and object surfels to a capture folder (see `dytact synth`) window by "
                    "window, then write contacts.npz (schema in dytact_core/export.py), the model "
                    "checkpoint and a summary.",
    )
    p.add_argument("capture", type=Path, help="capture folder")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists (atomically)")
    add_fit_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from dytact_core.capture import load_capture
    from dytact_core.export import contacts_to_arrays, save_contacts
    from dytact_core.fit import save_checkpoint
    from dytact_core.paths import atomic_output
    from dytact_core.pipeline import estimate_contacts

    config = config_from_args(args)
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"fit: field '--out' is {str(args.out)!r}, which exists and is not a folder")
    capture = load_capture(args.capture)
    capture.validate()
    # Entered before fitting: an existing or unwritable --out fails now, not after the fit.
    with atomic_output(args.out, args.overwrite, inputs=[args.capture]) as staged:
        staged.mkdir()
        print(f"fitting {args.capture}: {capture.num_frames} frames, {capture.num_cameras} cameras, "
              f"hands {sorted(capture.hands)}, preset {config.preset}, {config.iterations} steps per window")
        t0 = time.perf_counter()
        result = estimate_contacts(capture, config)
        seconds = time.perf_counter() - t0
        save_contacts(staged / "contacts.npz",
                      contacts_to_arrays(result.instant, result.accumulated, result.stamps_ns, config.tau,
                                         config=config))
        save_checkpoint(result.state, staged / "checkpoint.pt")
        counts = [{side: len(c) for side, c in frame.items()} for frame in result.instant]
        summary = {
            "capture": str(args.capture), "frames": capture.num_frames, "config": config.to_dict(),
            "fit_seconds": seconds, "fit_seconds_per_frame": seconds / capture.num_frames,
            "surfels": result.state.model.num_surfels(),
            "model_mb": result.state.model.size_bytes() / 2**20,
            "contact_points_per_frame": counts,
            "health": result.health,
        }
        (staged / "summary.json").write_text(json.dumps(summary, indent=1))
    for j, c in enumerate(counts):
        print(f"  frame {j:3d}  stamp {int(result.stamps_ns[j])}  contact points " +
              "  ".join(f"{s}={n}" for s, n in c.items()))
    health = result.health
    caveat = " (do not trust: see the fit quality below)" if health["warnings"] else ""
    for side, acc in result.accumulated.items():
        print(f"  {side}: {int(np.count_nonzero(acc.frames_in_contact))} template vertices ever in contact{caveat}")
    print(f"fit took {seconds:.1f} s ({seconds / capture.num_frames:.2f} s per frame), "
          f"{summary['surfels']} surfels, {summary['model_mb']:.2f} MB -> {args.out}")
    print(f"fit quality: training-view PSNR {health['training_psnr']:.2f} dB, corrected hands from the tracker "
          + ", ".join(f"{s} {mm:.1f} mm" for s, mm in health["hand_offset_mm"].items())
          + f", foreground from {health['foreground']}")
    for line in verdict(health["warnings"]):
        print(line)
    return 0
