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
    e.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="SEED",
                   help="fitting seeds of the full method's row, one fit each (default 0 1 2)")
    e.add_argument("--report-only", action="store_true",
                   help="rewrite OUT/report.md from OUT/results.json without fitting")
    add_fit_options(e)
    e.set_defaults(func=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    from dytact_core.errors import ConfigError

    if args.report_only:
        from dytact_core.benchmark import rewrite_report

        if not (args.out / "results.json").is_file():
            raise ConfigError(f"{args.out / 'results.json'}: no results to report (run the benchmark first)")
        rewrite_report(args.out)
        print(f"report: {args.out / 'report.md'}")
        return 0
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    from dytact_core.benchmark import default_cases, run_benchmark

    config = config_from_args(args)
    cases = default_cases(args.frames, args.views)
    for case in cases:  # every capture's settings before the first is synthesized (--frames 5: the handover needs 7)
        case.synth.validate()
    run_benchmark(args.out, config, cases, seeds=tuple(args.seeds), workers=args.workers)
    print(f"report: {args.out / 'report.md'}")
    return 0
