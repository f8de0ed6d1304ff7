"""``dytact bag``: convert captures to bags and back, and describe bags.

    dytact bag from-capture CAPTURE_DIR OUT.mcap   (OUT without .mcap: a rosbag2 directory)
    dytact bag to-capture BAG OUT_DIR
    dytact bag info BAG
    dytact bag recover BAG OUT.mcap   (a damaged bag rewritten whole, with a summary)

Heavy imports happen inside the handlers.
"""
from __future__ import annotations

import argparse
import datetime as _dt
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    """Add the ``bag`` command and its subcommands to the top-level subparsers."""
    bag = sub.add_parser("bag", help="MCAP bag tools (capture <-> bag, info, recover)",
                         description="rosbag2-compatible MCAP bag tools.")
    bsub = bag.add_subparsers(dest="bag_command", metavar="SUBCOMMAND", required=True)

    p = bsub.add_parser("from-capture", help="write a capture folder as a bag")
    p.add_argument("capture_dir", type=Path)
    p.add_argument("out", type=Path, help="OUT.mcap, or a directory name for a rosbag2 bag directory")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    p.add_argument("--chunk-size", type=int, default=4 << 20, help="bytes per chunk (default 4 MiB)")
    p.add_argument("--no-tf-static", action="store_true", help="do not add /tf_static")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists (atomically)")
    p.set_defaults(func=_from_capture)

    p = bsub.add_parser("to-capture", help="write the capture in a bag as a capture folder")
    p.add_argument("bag", type=Path)
    p.add_argument("out_dir", type=Path)
    p.add_argument("--epsilon-ms", type=float, default=0.0,
                   help="match frames within this many ms (default 0: exact stamps)")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip messages that break the topic contract instead of failing")
    p.add_argument("--overwrite", action="store_true", help="replace OUT_DIR if it exists (atomically)")
    p.set_defaults(func=_to_capture)

    p = bsub.add_parser("recover", help="rewrite the readable part of a damaged bag as a complete bag",
                        description="Read a bag left by a killed recorder (no summary or footer), cut "
                                    "short or with corrupt chunks up to its last complete record, and "
                                    "write every readable message, topic, attachment and metadata record "
                                    "into a complete bag (with a summary) that any MCAP reader opens.")
    p.add_argument("bag", type=Path)
    p.add_argument("out", type=Path, help="OUT.mcap, or a directory name for a rosbag2 bag directory")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists (atomically)")
    p.set_defaults(func=_recover)

    p = bsub.add_parser("info", help="topics, types, counts, duration and QoS of a bag")
    p.add_argument("bag", type=Path)
    p.set_defaults(func=_info)


def _from_capture(args: argparse.Namespace) -> int:
    from dytact_core.errors import ConfigError

    from ..bag.capture import capture_dir_to_bag

    if args.chunk_size <= 0:
        raise ConfigError(f"--chunk-size {args.chunk_size} must be positive")
    out = capture_dir_to_bag(args.capture_dir, args.out, tf_static=not args.no_tf_static,
                             compression=args.compression, chunk_size=args.chunk_size, overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0


def _to_capture(args: argparse.Namespace) -> int:
    from dytact_core.errors import ConfigError

    from ..bag.capture import bag_to_capture_dir

    if args.epsilon_ms < 0:
        raise ConfigError(f"--epsilon-ms {args.epsilon_ms} must be >= 0")
    result = bag_to_capture_dir(args.bag, args.out_dir, epsilon_ns=int(round(args.epsilon_ms * 1e6)),
                                skip_bad=args.skip_bad, overwrite=args.overwrite)
    cap = result.capture
    print(f"wrote {args.out_dir}: {cap.num_frames} frames, {cap.num_cameras} cameras, hands "
          f"{sorted(cap.hands)}, ground truth {'yes' if cap.gt is not None else 'no'}")
    if result.skipped:
        print("skipped: " + ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())))
    return 0


def _recover(args: argparse.Namespace) -> int:
    from ..bag.mcap import recover_bag

    result = recover_bag(args.bag, args.out, overwrite=args.overwrite)
    print(f"wrote {args.out}: {result.messages} messages on {result.topics} topics, "
          f"{result.attachments} attachments, {result.metadata} metadata records")
    if result.skipped:
        print("damage read past: " + ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())))
    if result.left_out:
        print("left out (corrupt, CRC mismatch or malformed): attachment " + ", ".join(map(repr, result.left_out)))
    return 0


def _format_time(ns: int) -> str:
    t = _dt.datetime.fromtimestamp(ns // 1_000_000_000, tz=_dt.timezone.utc)
    return f"{t:%b %d %Y %H:%M:%S}.{ns % 1_000_000_000:09d} ({ns // 1_000_000_000}.{ns % 1_000_000_000:09d})"


def _size(n: float) -> str:
    unit = "B"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024:
            break
        if unit != "GiB":
            n /= 1024
    return f"{n:.0f} B" if unit == "B" else f"{n:.1f} {unit}"


def _qos_summary(qos: str) -> str:
    import yaml

    try:
        profiles = yaml.safe_load(qos) or []
        return "; ".join(f"{p.get('reliability')}, {p.get('durability')}, {p.get('history')} {p.get('depth')}"
                         for p in profiles) or "-"
    except (yaml.YAMLError, AttributeError, TypeError, RecursionError):
        return "unparsable"


def bag_info_text(path: Path) -> str:
    """The ``dytact bag info`` report for one bag."""
    from ..bag.mcap import BagReader

    with BagReader(path) as bag:
        topics = bag.topics
        start, end = bag.time_range()
        attachments = bag.attachments()
        metadata = bag.metadata()
        size = sum(f.stat().st_size for f in bag.files)
        lines = [
            f"Files:             {', '.join(str(f) for f in bag.files)}",
            f"Bag size:          {_size(size)}",
            "Storage id:        mcap",
            f"ROS Distro:        {metadata.get('rosbag2', {}).get('ROS_DISTRO', 'unknown')}",
            f"Duration:          {(end - start) / 1e9:.9f}s",
            f"Start:             {_format_time(start)}",
            f"End:               {_format_time(end)}",
            f"Messages:          {sum(t.count for t in topics.values())}",
            "Topic information:",
        ]
        width = max((len(t) for t in topics), default=0)
        for t in topics.values():
            lines.append(f"  Topic: {t.topic:<{width}} | Type: {t.type_name} | Count: {t.count} | "
                         f"Serialization Format: cdr | QoS: {_qos_summary(t.qos)}")
        lines.append(f"Attachments:       {len(attachments)}"
                     + (f" ({', '.join(sorted(attachments)[:3])}{', ...' if len(attachments) > 3 else ''})"
                        if attachments else ""))
        lines.append(f"Metadata:          {', '.join(sorted(metadata)) or '-'}")
        if bag.corrupt_attachments:
            lines.append("Corrupt:           attachment " + ", ".join(map(repr, bag.corrupt_attachments))
                         + " (CRC mismatch or malformed)")
        if bag.skipped:
            lines.append("Damage (skipped):  " + ", ".join(f"{k} {v}" for k, v in sorted(bag.skipped.items())))
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    print(bag_info_text(args.bag))
    return 0
