"""The accuracy test's case over several seeds: how much DyTact beats both baselines by.

    .venv/bin/python bench/accuracy_margin.py [--capture-seeds 0,1,2,3] [--fit-seeds 0,1] [--fit KEY=VALUE ...]

Prints each seed pair's gains (DyTact's F1 and vertex F1 minus each
baseline's) and their minimum, from which tests/test_accuracy.py takes its
margin.
"""
from __future__ import annotations

import argparse
import sys

from dytact_core.accuracy import case_config, gains
from dytact_core.errors import DytactError
from dytact_core.fit.cli import parse_overrides


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--capture-seeds", default="0,1,2,3")
    p.add_argument("--fit-seeds", default="0,1")
    p.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    try:
        overrides = parse_overrides(args.fit)
        rows = []
        for cs in (int(s) for s in args.capture_seeds.split(",")):
            for fs in (int(s) for s in args.fit_seeds.split(",")):
                g = gains(cs, case_config(seed=fs, **overrides))
                rows.append(g)
                print(f"capture seed {cs} fit seed {fs}: " + ", ".join(f"{k} {v:+.3f}" if " - " in k else f"{k} {v:.3f}"
                                                                     for k, v in g.items()), flush=True)
    except (DytactError, ValueError) as exc:
        print(f"accuracy_margin: {exc}", file=sys.stderr)
        return 2
    keys = [k for k in rows[0] if " - " in k]
    print("minimum gains: " + ", ".join(f"{k} {min(r[k] for r in rows):+.3f}" for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
