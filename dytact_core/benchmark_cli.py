"""`dytact eval`: the contact benchmark (:mod:`dytact_core.benchmark`) from the `dytact` command.

Light at import time, as every command module: the benchmark (and torch)
loads when the command runs.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from dytact_core.fit.cli import add_fit_options, config_from_args


def register(subparsers) -> None:
    e = subparsers.add_parser(
        "eval",
        help="run the contact benchmark (DyTact vs MANO baseline and ablations)",
        description="Synthesize the benchmark captures (sphere grasp, mug grasp, handover), fit DyTact and "
                    "its ablations, and write a table and a Markdown report with heatmaps.",
    )
    e.add_argument("--out", type=Path, default=Path("bench_out/contact"), help="report folder")
    e.add_argument("--frames", type=int, default=12, help="frames per capture (default 12)")
    e.add_argument("--views", type=int, default=8, help="training views per capture (default 8)")
    e.add_argument("--workers", type=int, default=2,
                   help="fits run at a time, each in its own process (default 2); the rows do not depend on it")
    add_fit_options(e)
    e.set_defaults(func=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    from dytact_core.benchmark import default_cases, run_benchmark

    run_benchmark(args.out, config_from_args(args), default_cases(args.frames, args.views), workers=args.workers)
    print(f"report: {args.out / 'report.md'}")
    return 0
