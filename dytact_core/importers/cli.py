"""`dytact import FORMAT SRC --out CAPTURE`: a dataset sequence as a capture folder."""
from __future__ import annotations

import argparse
from pathlib import Path

_HELP = {
    "dexycb": "DexYCB (NVlabs/dex-ycb-toolkit): SRC is a sequence folder <subject>/<seq> or the dataset "
              "root with --sequence",
    "hocap": "HO-Cap (IRVLUTD/HO-Cap): SRC is a sequence folder subject_N/<date> or the dataset root "
             "with --sequence",
    "manus": "MANUS-Grasps (brown-ivl/manus): SRC is a grasp folder <subject>/grasps/<seq>; the images "
             "come from --videos and the object from --object-mesh",
}


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must be WxH, got {text!r}") from None


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import",
        help="convert a DexYCB, HO-Cap or MANUS-Grasps sequence into a capture folder",
        description="Read one sequence of a multi-view hand-object dataset and write it as a capture "
                    "folder (the format `dytact fit` and `dytact bag from-capture` take). The official "
                    "MANO files are needed (--mano-dir) to turn the datasets' PCA hand poses into "
                    "axis-angle.",
    )
    fsub = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    for fmt, text in _HELP.items():  # the keys are importers.FORMATS (checked by a test)
        f = fsub.add_parser(fmt, help=text, description=text)
        f.add_argument("src", type=Path, help="sequence folder, or the dataset root with --sequence")
        f.add_argument("--out", required=True, type=Path, help="output capture folder")
        f.add_argument("--overwrite", action="store_true", help="replace --out if it exists (atomically)")
        f.add_argument("--sequence", default=None, help="sequence inside SRC when SRC is the dataset root")
        f.add_argument("--frames", default=None, metavar="A:B",
                       help="frames A..B-1 (default: the longest run of frames with hand annotations)")
        f.add_argument("--cameras", nargs="+", default=None, metavar="CAM",
                       help="camera serials / names (or indices) to keep (default: all)")
        f.add_argument("--mano-dir", default=None,
                       help="folder with MANO_RIGHT.pkl / MANO_LEFT.pkl (default: $DYTACT_MANO_DIR)")
        size = f.add_mutually_exclusive_group()
        size.add_argument("--scale", type=float, default=None, help="downsample the images by this factor")
        size.add_argument("--resolution", type=_resolution, default=None, metavar="WxH",
                          help="downsample the images to this size")
        f.add_argument("--no-masks", action="store_true", help="do not import the dataset's masks")
        f.add_argument("--fps", type=float, default=None, help="frame rate for the stamps (default: the dataset's)")
        f.add_argument("--object-points", type=int, default=3000,
                       help="points sampled on the object mesh for object_init.ply (default 3000)")
        f.add_argument("--seed", type=int, default=0, help="seed of that sampling")
        if fmt == "hocap":
            f.add_argument("--object", default=None,
                           help="object id to import (default: the one nearest the hands)")
        if fmt == "manus":
            f.add_argument("--videos", type=Path, default=None,
                           help="folder of the raw synced videos, one folder per camera (required)")
            f.add_argument("--calib", type=Path, default=None,
                           help="optim_params.txt (default: <subject>/calib.object/optim_params.txt)")
            f.add_argument("--object-mesh", type=Path, default=None,
                           help="the object's mesh in world coordinates (required: the dataset has none)")
        f.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from dytact_core.errors import ConfigError
    from dytact_core.importers import ImportOptions, import_capture

    if args.object_points < 1:
        raise ConfigError(f"import: field '--object-points' is {args.object_points}, expected >= 1")
    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"import: field '--out' is {str(args.out)!r}, which exists and is not a folder")
    options = ImportOptions(sequence=args.sequence, frames=args.frames, cameras=args.cameras,
                            mano_dir=args.mano_dir, scale=args.scale, resolution=args.resolution,
                            masks=not args.no_masks, fps=args.fps, object_points=args.object_points,
                            seed=args.seed, object=getattr(args, "object", None),
                            videos=getattr(args, "videos", None), calib=getattr(args, "calib", None),
                            object_mesh=getattr(args, "object_mesh", None))
    t0 = time.perf_counter()
    imported = import_capture(args.format, args.src, args.out, options, overwrite=args.overwrite)
    cap = imported.capture
    cam = cap.cameras[0]
    src = cap.meta.get("source", {})
    frames = src.get("frames", [])
    print(f"{args.format} {args.src} -> {args.out}")
    print(f"  frames {cap.num_frames} (source {frames[0]}..{frames[-1]}), cameras {cap.num_cameras} "
          f"({cam.width}x{cam.height}), hands {sorted(cap.hands)}, masks {'yes' if cap.meta['has_masks'] else 'no'}")
    print(f"  object {src.get('object')}: {len(cap.object_points)} points, colours "
          f"{cap.meta['object_init']['colours']}; lens undistorted: {cap.meta['lens']['undistorted']}")
    print(f"  the hands are MANO parameters: fit with --mano-dir (the same MANO files)")
    print(f"  took {time.perf_counter() - t0:.1f} s")
    return 0
