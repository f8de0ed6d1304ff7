"""`dytact batch SRC... --out DIR`: fit many captures (or long ones in chunks) on a Ray cluster.

Light at import time: Ray, torch and the fitter are imported by the handler
(:mod:`dytact_nodes.batch`).
"""
from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    from dytact_core.fit.cli import add_fit_options

    p = subparsers.add_parser(
        "batch",
        help="fit many captures (or long ones in chunks) on a Ray cluster",
        description="Fit every capture folder or bag into OUT/<name>/ (what `dytact fit` writes), one Ray "
                    "task per capture, or per chunk with --chunk. Finished captures are skipped, so a "
                    "stopped run resumes; failed tasks are retried, and each capture's fate is reported "
                    "in OUT/.batch/. Starts a local Ray cluster unless --address names one.",
    )
    p.add_argument("sources", nargs="+", type=Path, metavar="SRC",
                   help="capture folders and bags (.mcap or rosbag2 folder)")
    p.add_argument("--out", required=True, type=Path, help="output folder: OUT/<name>/ per capture")
    p.add_argument("--overwrite", action="store_true",
                   help="redo finished captures too, each replaced atomically (default: skip them)")
    p.add_argument("--address", default=None,
                   help="join this Ray cluster ('auto', HOST:PORT or ray://HOST:10001); default: start a local one")
    p.add_argument("--num-cpus", type=int, default=None,
                   help="CPUs of the local cluster (default: all; not with --address)")
    p.add_argument("--chunk", type=int, default=0, metavar="N",
                   help="fit each capture in chunks of N frames, in parallel (default 0: whole captures)")
    p.add_argument("--overlap", type=int, default=0, metavar="K",
                   help="frames a chunk shares with the next, its warm-up (default 0)")
    p.add_argument("--resources", action="append", default=[], metavar="KEY=VALUE",
                   help="per task: num_cpus (the fit's threads, default 1), num_gpus (> 0: device cuda), "
                        "or a custom Ray resource; repeat or separate with commas")
    p.add_argument("--max-retries", type=int, default=2,
                   help="retries of a task that fails or whose worker dies (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_fit_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import signal

    from dytact_core.errors import ConfigError
    from dytact_nodes.batch import FIT_OPTIONS, fit_many
    from dytact_nodes.cli import stop

    if args.address is not None and args.num_cpus is not None:
        raise ConfigError("batch: --num-cpus sizes a local cluster; a cluster joined with --address has its own")
    # A terminated batch stops like an interrupted one: its tasks cancelled, the local cluster shut down.
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        report = fit_many(
            args.sources, args.out, options={k: getattr(args, k) for k in FIT_OPTIONS}, chunk=args.chunk,
            overlap=args.overlap, address=args.address, num_cpus=args.num_cpus, resources=args.resources,
            max_retries=args.max_retries, overwrite=args.overwrite, progress=not args.quiet,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 1 if report.failed else 0
