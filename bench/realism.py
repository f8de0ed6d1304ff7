"""The realism ladder: DyTact against both MANO baselines, rung by rung, on dev and test captures.

    .venv/bin/python bench/realism.py [--set dev|test ...] [--case NAME ...] [--rung NAME ...]
        [--seeds 0,1,2] [--preset cpu] [--fit KEY=VALUE ...] [--workers 2] [--out bench_out/realism]

Every rung (dytact_core.ladder.RUNGS) changes only a capture's inputs; the
ground truth stays exact. Settings are chosen on the dev captures only; the
test captures are scored and reported apart. Rows are appended to
OUT/rows.jsonl as fits finish; the tables (medians over the seeds) are
printed at the end and written to OUT/report.md.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from dytact_core.errors import DytactError
from dytact_core.fit import preset
from dytact_core.fit.cli import parse_overrides
from dytact_core.ladder import CASE_SETS, RUNGS, run_ladder, summary_lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--set", dest="sets", action="append", choices=sorted(CASE_SETS), default=None)
    p.add_argument("--case", action="append", default=None, help="only captures whose name starts with this")
    p.add_argument("--rung", action="append", default=None, choices=list(RUNGS))
    p.add_argument("--seeds", default="0,1,2", help="fitting seeds, comma-separated")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE", help="a FitConfig field")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("bench_out/realism"))
    args = p.parse_args(argv)
    try:
        config = preset(args.preset, **parse_overrides(args.fit))
        seeds = tuple(int(s) for s in args.seeds.split(","))
        sections = []
        t0 = time.perf_counter()
        for name in args.sets or ["dev", "test"]:
            cases = [c for c in CASE_SETS[name]() if not args.case or any(c.name.startswith(k) for k in args.case)]
            if not cases:
                continue
            rows = run_ladder(cases, args.rung or list(RUNGS), config, seeds, args.out, args.workers)
            for readout in ("DyTact (faces)", "DyTact (corners)"):
                sections += [f"## {name} captures, {readout}", ""] + summary_lines(rows, readout) + [""]
        minutes = (time.perf_counter() - t0) / 60
    except (DytactError, ValueError) as exc:
        print(f"realism: {exc}", file=sys.stderr)
        return 2
    text = "\n".join(sections + [f"ladder took {minutes:.1f} min, fit settings {args.fit or 'preset'}"])
    print(text)
    (args.out / "report.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
