"""Contact benchmark: DyTact vs the MANO-only baseline and the ablations (also `dytact eval`).

    .venv/bin/python bench/contact_benchmark.py [--preset cpu] [--frames 12] [--out bench_out/contact]
"""
from __future__ import annotations

import sys

from dytact_core.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
