"""`dytact replay | process | node | export | demo`: the ROS pipeline from the command line.

    dytact replay BAG --out OUT.mcap [--processes]   # player, fitting, contact, recorder nodes over DDS
    dytact process BAG --out OUT.mcap                # the same stages reading the bag directly (no DDS)
    dytact node play|fit|contact|record|bridge [ARGS] [--ros-args -p NAME:=VALUE ...]
    dytact export OUT.mcap --format npz|hdf5|parquet [--out FILE]
    dytact demo                                      # the sample bag through the nodes, F1, heatmap

Heavy imports (rclpy, torch) happen inside the handlers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

NODES = {
    "play": "dytact_nodes.nodes.player",
    "fit": "dytact_nodes.nodes.fit",
    "contact": "dytact_nodes.nodes.contact",
    "record": "dytact_nodes.nodes.recorder",
    "bridge": "dytact_nodes.nodes.bridge",
}


WINDOW = 8  # frames per window of `replay` and `process`: a stream is fitted as its frames arrive


def _pipeline_options(p: argparse.ArgumentParser) -> None:
    from dytact_core.fit.cli import add_fit_options

    p.add_argument("bag", type=Path, help="input bag (.mcap file or rosbag2 folder)")
    p.add_argument("--out", required=True, type=Path, help="output bag (.mcap); must not exist")
    p.add_argument("--tau", type=float, default=None, help="contact threshold in metres (default 0.004)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: the preset's, 1 for cpu "
                   "and tiny; fix it to compare runs)")
    p.add_argument("--allow-drops", action="store_true",
                   help="exit 0 even when input frames never reach the output (default: exit 1)")
    add_fit_options(p, window=WINDOW)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="replay a bag through the DyTact nodes and record the contact topics",
        description="Run the player, fitting, contact and recorder nodes over DDS (one process with a "
                    "multi-threaded executor, or --processes for one process per node) and write the "
                    "output topics to OUT.mcap. Prints a line per fitted window and a summary.")
    _pipeline_options(p)
    p.add_argument("--processes", action="store_true", help="one process per node")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--timeout", type=float, default=3600.0, help="give up after this many seconds")
    p.set_defaults(func=run_replay)

    p = subparsers.add_parser(
        "process", help="run the DyTact pipeline over a bag offline (no DDS)",
        description="Read the bag directly, fit it window by window and write the same topics as "
                    "`dytact replay` to OUT.mcap. Deterministic for a fixed --seed and --threads.")
    _pipeline_options(p)
    p.set_defaults(func=run_process)

    p = subparsers.add_parser(
        "node", help="run one DyTact ROS node (play, fit, contact, record, bridge)",
        description="Run one node in your own ROS graph. Everything after the node name goes to it: "
                    "its own options (see `dytact node NAME --help`) and --ros-args -p NAME:=VALUE.")
    p.add_argument("name", choices=sorted(NODES))
    p.add_argument("node_args", nargs=argparse.REMAINDER, help="arguments for the node")
    p.set_defaults(func=run_node_command)

    p = subparsers.add_parser(
        "export", help="export a DyTact output bag as per-frame arrays (npz, hdf5 or parquet)",
        description="Per-frame arrays for robot learning: stamps, contact points, values, normals, "
                    "per-vertex contact, hand and object poses. Schema in dytact_core/export.py; the Parquet "
                    "table (one row per frame) in dytact_core/learn/parquet.py. Also converts the "
                    "contacts.npz of `dytact fit` to another format.")
    p.add_argument("bag", type=Path, help="output bag of `dytact replay` / `dytact process`, or a contacts .npz")
    p.add_argument("--format", choices=("npz", "hdf5", "parquet"), default="npz",
                   help="npz (default), hdf5 (needs h5py) or parquet (needs pyarrow: pip install 'dytact[parquet]')")
    p.add_argument("--out", type=Path, default=None, help="output file (default: BAG with .npz / .h5 / .parquet)")
    p.add_argument("--tau", type=float, default=float("nan"), help="contact threshold the bag was made with, "
                   "for bags that do not record it (default: the bag's; NaN when it has none)")
    p.add_argument("--input", type=Path, default=None,
                   help="the input bag, for hand (MANO) poses; object poses come from the object surfels")
    p.add_argument("--overwrite", action="store_true", help="replace the output file if it exists (atomically)")
    p.set_defaults(func=run_export)

    p = subparsers.add_parser(
        "demo", help="replay the sample bag through the nodes and score the contacts",
        description="Replay bags/sample.mcap (synthesized when missing) through the player, fitting, "
                    "contact and recorder nodes, print per-frame contact counts and the accumulated "
                    "contact F1 against the ground truth, write the output bag and a heatmap PNG.")
    p.add_argument("--bag", type=Path, default=None, help="input bag (default bags/sample.mcap)")
    p.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder (default demo_out)")
    p.add_argument("--offline", action="store_true", help="use `process` (no DDS) instead of the nodes")
    p.set_defaults(func=run_demo)


def _config(args: argparse.Namespace):
    from dytact_core.fit.cli import config_from_args

    config = config_from_args(args)
    if args.threads is not None:
        config = config.override(threads=args.threads)
    if args.tau is not None:
        config = config.override(tau=args.tau)
    return config


def _print_summary(summary) -> None:
    for stamp, n in zip(summary.stamps_ns, summary.contact_points):
        print(f"  frame stamp {stamp}: {n} contact points")
    for line in summary.lines():
        print(line)
    for warning in summary.warnings:
        print(f"WARNING: {warning}", file=sys.stderr)
    from dytact_core.fit.cli import verdict

    for line in verdict(summary.warnings, reasons=False):
        print(line)


def _finish(summary, args: argparse.Namespace) -> int:
    """Print the summary; a run that dropped frames fails (exit 1) unless --allow-drops."""
    _print_summary(summary)
    reports = getattr(summary, "node_reports", {})
    if (summary.dropped_frames or reports) and not args.allow_drops:
        lost = (f"{summary.dropped_frames} input frame(s) of {args.bag} never reached {summary.out}"
                if summary.dropped_frames else f"the stream into {summary.out} is incomplete")
        nodes = f" ({'; '.join(f'{n} reported {w}' for n, w in sorted(reports.items()))})" if reports else ""
        print(f"error: {lost}{nodes} (--allow-drops accepts that)", file=sys.stderr)
        return 1
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from ..nodes.replay import replay

    return _finish(replay(args.bag, args.out, _config(args), rate=args.rate, processes=args.processes,
                          timeout=args.timeout), args)


def run_process(args: argparse.Namespace) -> int:
    from ..stages.process import process

    return _finish(process(args.bag, args.out, _config(args)), args)


def run_node_command(args: argparse.Namespace) -> int:
    import importlib

    module = importlib.import_module(NODES[args.name])
    return module.main([f"dytact node {args.name}", *args.node_args])


def run_export(args: argparse.Namespace) -> int:
    from ..bag.export import SUFFIXES, check_format, export_bag, write_export

    out = args.out or args.bag.with_suffix(SUFFIXES[args.format])
    if args.bag.suffix == ".npz":  # a contacts file (`dytact fit`'s): the same arrays in another format
        from dytact_core.errors import ConfigError
        from dytact_core.export import load_contacts

        if args.input is not None:
            raise ConfigError(f"{args.bag}: --input adds MANO poses to a bag's export, not to a contacts file")
        check_format(args.format)
        arrays = load_contacts(args.bag)
        write_export(arrays, out, args.format, args.overwrite, inputs=[args.bag])
    else:
        arrays = export_bag(args.bag, out, fmt=args.format, input_bag=args.input, tau=args.tau,
                            overwrite=args.overwrite)
    print(f"wrote {out}: {int(arrays['stamps_ns'].shape[0])} frames, sides {[str(s) for s in arrays['sides']]}")
    return 0


def run_demo(args: argparse.Namespace) -> int:
    from .demo import run

    return run(args.bag, args.out, offline=args.offline)
