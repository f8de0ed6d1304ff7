"""Where DyTact's contact error comes from: the oracle decomposition of one fit.

Synthesizes a capture (or loads one with ground truth), fits it (or loads a
checkpoint of a fit of it) and prints which half of the contact readout
loses F1: the fitted hand (its surfels, or the corrected mesh they are bound
to) or the fitted object; plus opacity, surface-error and object pose-error
statistics of the surfels; and where the held-out views' error lies (the
outlines of the true hand and object, their interiors), which tells what
limits the held-out PSNR.

    .venv/bin/python bench/contact_oracles.py [--object cylinder] [--scenario grasp] [--frames 16]
        [--seed 0] [--synth KEY=VALUE ...] [--fit-seed 0] [--preset cpu] [--set KEY=VALUE ...]
        [--save fit.pt] [--load fit.pt]
        [--capture DIR] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from dytact_core.capture import load_capture
from dytact_core.diagnose import decomposition, format_decomposition, format_error_regions, heldout_error_regions
from dytact_core.errors import DytactError
from dytact_core.evaluate import heldout_metrics
from dytact_core.fit import preset
from dytact_core.fit.checkpoint import load_checkpoint, save_checkpoint
from dytact_core.fit.cli import parse_overrides
from dytact_core.fit.fields import field_types, typed_value
from dytact_core.pipeline import estimate_contacts
from dytact_core.synth import SynthConfig, generate_capture


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--capture", type=Path, default=None, help="capture folder with gt.npz (default: synthesize)")
    p.add_argument("--object", default="cylinder")
    p.add_argument("--scenario", default="grasp")
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="synthetic capture seed")
    p.add_argument("--synth", action="append", default=[], metavar="KEY=VALUE",
                   help="another SynthConfig field for the synthesized capture, e.g. noise_rot_deg=0 (a perfect "
                        "tracker: what the fit makes of an exact starting pose)")
    p.add_argument("--fit-seed", type=int, default=0)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--save", type=Path, default=None, help="write the fit's checkpoint here")
    p.add_argument("--load", type=Path, default=None, help="diagnose this checkpoint instead of fitting")
    p.add_argument("--readout", action="append", default=[], metavar="KEY=VALUE",
                   help="diagnose with another readout than the fit's, e.g. readout=disks")
    p.add_argument("--stats-every", type=int, default=1,
                   help="measure the surfel statistics on every n-th frame (they render the true scene)")
    p.add_argument("--no-render", action="store_true", help="skip the rendered (MANUS) F1")
    p.add_argument("--no-regions", action="store_true", help="skip the held-out error by image region")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers as JSON")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    if args.capture is not None:
        capture = load_capture(args.capture)
    else:
        synth = _synth_overrides(p, args.synth)
        capture = generate_capture(SynthConfig(object=args.object, scenario=args.scenario, frames=args.frames,
                                               seed=args.seed, width=None, height=None, **synth))
    print(f"capture: {capture.num_frames} frames x {capture.num_cameras} views at "
          f"{capture.cameras[0].width}x{capture.cameras[0].height} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.load is not None:
        state = load_checkpoint(args.load, capture)
        seconds = state.fit_seconds
    else:
        cfg = preset(args.preset, seed=args.fit_seed, **parse_overrides(args.set))
        t0 = time.perf_counter()
        state = estimate_contacts(capture, cfg, progress=False).state
        seconds = time.perf_counter() - t0
        if args.save is not None:
            save_checkpoint(state, args.save)
    views = heldout_metrics(state.model, capture, backend=state.config.backend, convention=state.config.convention)
    t0 = time.perf_counter()
    config = state.config.override(**parse_overrides(args.readout))
    result = decomposition(capture, state.model, config, rendered=not args.no_render,
                           stats_frames=list(range(0, capture.num_frames, args.stats_every)))
    result["fit"] = {"seconds": seconds, "psnr": views["psnr"], "ssim": views["ssim"],
                     "surfels": state.model.num_surfels()}
    print(f"fit: {seconds:.0f} s, held-out PSNR {views['psnr']:.2f} dB, SSIM {views['ssim']:.3f}, "
          f"{state.model.num_surfels()} surfels (diagnosis {time.perf_counter() - t0:.0f} s)")
    print(format_decomposition(result))
    if not args.no_regions:
        result["heldout_regions"] = heldout_error_regions(capture, state.model, backend=state.config.backend,
                                                          convention=state.config.convention)
        print()
        print(format_error_regions(result["heldout_regions"]))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


def _synth_overrides(parser: argparse.ArgumentParser, items: list[str]) -> dict:
    """--synth KEY=VALUE pairs as SynthConfig fields, each parsed by its field's type."""
    # The script sets these itself (flags, or the benchmark's automatic resolution).
    keys = sorted(set(field_types(SynthConfig)) - {"object", "scenario", "frames", "seed", "width", "height"})
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in keys:
            parser.error(f"--synth {item!r}: expected KEY=VALUE with KEY one of {keys}")
        out[key] = typed_value(SynthConfig, key, value, "--synth", key, text=True)
    return out


if __name__ == "__main__":
    try:
        sys.exit(main())
    except DytactError as exc:
        sys.exit(f"contact_oracles: {exc}")
