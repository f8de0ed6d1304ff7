"""Nearest object surfel for every hand surfel: KD-tree against the exact brute-force twin.

Prints the median of several runs of each method, side by side, and their
ratio, for sizes typical of a DyTact frame (about 8k surfels per hand, 2k
to 20k object surfels). Run:

    .venv/bin/python bench/contact_search.py [--repeats 5]
"""
from __future__ import annotations

import argparse

import numpy as np

from dytact_core.contact import nearest_bruteforce, nearest_kdtree

from timing import median_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'hand N':>8} {'object M':>9} {'kdtree ms':>10} {'brute ms':>9} {'brute/kd':>9}")
    for n, m in ((2_000, 2_000), (8_000, 5_000), (16_000, 20_000)):
        hand = rng.normal(size=(n, 3)) * 0.04
        obj = rng.normal(size=(m, 3)) * 0.04 + 0.02
        kd = median_seconds(lambda: nearest_kdtree(hand, obj), args.repeats)
        brute = median_seconds(lambda: nearest_bruteforce(hand, obj), args.repeats)
        if not np.array_equal(nearest_kdtree(hand, obj)[1], nearest_bruteforce(hand, obj)[1]):
            raise SystemExit(f"N={n}, M={m}: the KD-tree and brute-force indices differ")
        print(f"{n:>8} {m:>9} {kd * 1e3:>10.2f} {brute * 1e3:>9.2f} {brute / kd:>9.1f}")


if __name__ == "__main__":
    main()
