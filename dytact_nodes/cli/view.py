"""`dytact view INPUT [--out FILE.rrd] [--spawn | --serve]`: a Rerun recording of a fit or a processed bag.

INPUT is a ``dytact fit`` output folder (contacts.npz, checkpoint.pt,
summary.json; the capture summary.json names, or ``--capture``) or an
output bag of ``dytact process`` / ``dytact replay`` (``--input`` adds the
input bag's cameras, images, tracked hands and ground truth). What the
recording holds: :mod:`dytact_core.viz.recording`. Needs the ``viz`` extra.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

RRD_MAGIC = b"RRF2"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="write a Rerun recording (.rrd) of a fit or a processed bag, and optionally open it",
        description="Write a Rerun recording of a `dytact fit` output folder or a processed bag: cameras and "
                    "images, the corrected hand mesh coloured by the instant contact, the tracked mesh (hidden), "
                    "object surfels and poses, contact points and normals, the accumulated map on the canonical "
                    "hand, and the ground truth of a synthetic capture. Needs rerun-sdk (pip install "
                    "'dytact[viz]').")
    p.add_argument("input", type=Path, help="`dytact fit` output folder, or an output bag (.mcap or rosbag2 folder)")
    p.add_argument("--out", type=Path, default=None, help="recording to write (default: INPUT with .rrd)")
    p.add_argument("--capture", type=Path, default=None,
                   help="fit folder: the capture it was fitted on (default: the one summary.json names)")
    p.add_argument("--input", dest="input_bag", type=Path, default=None,
                   help="output bag: the input bag it was made from, for cameras, images, tracked hands and truth")
    show = p.add_mutually_exclusive_group()
    show.add_argument("--spawn", action="store_true", help="then open it in the Rerun viewer (needs a display)")
    show.add_argument("--serve", action="store_true",
                      help="then serve it to a browser (Rerun's web viewer; Ctrl-C stops it)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it is an earlier recording")
    p.set_defaults(func=run)


def is_recording(path: Path) -> bool:
    """Whether `path` is a file ``view --overwrite`` may replace: a Rerun recording."""
    try:
        with open(path, "rb") as f:
            return f.read(len(RRD_MAGIC)) == RRD_MAGIC
    except OSError:
        return False


def default_out(src: Path) -> Path:
    """fit_dir -> fit_dir.rrd, out.mcap -> out.rrd (beside the input, never inside a fit folder)."""
    return src.with_name((src.stem if src.suffix == ".mcap" else src.name) + ".rrd")


def view_data(args: argparse.Namespace):
    """The ViewData of INPUT: a fit folder, or a bag."""
    from dytact_core.errors import ConfigError
    from dytact_core.viz.recording import fit_view_data

    src = args.input
    if not src.exists():
        raise ConfigError(f"{src}: does not exist (expected a `dytact fit` output folder or a bag)")
    if src.is_dir() and not (src / "metadata.yaml").is_file():
        if args.input_bag is not None:
            raise ConfigError(f"{src}: --input is for an output bag; for a fit folder pass --capture")
        return fit_view_data(src, args.capture)
    if (src.is_file() and src.suffix == ".mcap") or src.is_dir():
        from ..bag.view import bag_view_data

        if args.capture is not None:
            raise ConfigError(f"{src}: --capture is for a fit folder; for a bag pass --input INPUT_BAG")
        return bag_view_data(src, args.input_bag)
    raise ConfigError(f"{src}: neither a `dytact fit` output folder nor a bag (.mcap file or rosbag2 folder)")


def run(args: argparse.Namespace) -> int:
    from dytact_core.errors import ConfigError
    from dytact_core.paths import atomic_output, refuse_existing
    from dytact_core.viz.recording import require_rerun, write_recording

    require_rerun()  # before reading anything
    out = args.out if args.out is not None else default_out(args.input)
    if args.spawn and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                           or sys.platform in ("darwin", "win32")):
        raise ConfigError("view --spawn: this machine has no display (DISPLAY is unset); use --serve, "
                          f"or copy {out} to a machine with the Rerun viewer")
    replaceable = dict(kind="file", replaces=is_recording, what="a Rerun recording")
    refuse_existing(out, args.overwrite, **replaceable)  # before reading the fit, which takes a while
    data = view_data(args)
    inputs = [p for p in (args.input, args.capture, args.input_bag) if p is not None]
    with atomic_output(out, args.overwrite, inputs=inputs, **replaceable) as staged:
        write_recording(data, staged)
    print(f"wrote {out}: {len(data.stamps_ns)} frames, sides {data.sides}, {len(data.cameras)} cameras"
          + (", with ground truth" if data.truth else ""))
    if args.spawn or args.serve:
        command = [sys.executable, "-m", "rerun", *(["--serve-web"] if args.serve else []), str(out)]
        if args.spawn:
            subprocess.Popen(command, start_new_session=True)
            print(f"opened {out} in the Rerun viewer")
        else:
            print(f"serving {out} to a browser (Ctrl-C stops it)")
            return subprocess.call(command)
    return 0
