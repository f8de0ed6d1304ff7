"""Start-up time of the `dytact` command: help and argument errors, which should never wait for torch.

    .venv/bin/python bench/cli_startup.py [--repeats 7]

Runs each case as a fresh process (``python -m dytact_nodes.cli``, this
checkout's code) and prints the median, min and max wall time over the
repeats, with the same for a bare ``python -c pass`` (the interpreter's
own start-up, the floor) and ``python -c "import torch"`` (what an eager
import would add). Target: ``dytact --help`` well under 1 s.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "dytact_nodes.cli"]
CASES = {
    "python -c pass": ([sys.executable, "-c", "pass"], 0),
    "dytact --help": ([*CLI, "--help"], 0),
    "dytact fit --help": ([*CLI, "fit", "--help"], 0),
    "dytact --version": ([*CLI, "--version"], 0),
    "dytact fit (argument error: no --out)": ([*CLI, "fit", "capture"], 2),
    "python -c 'import torch'": ([sys.executable, "-c", "import torch"], 0),
}


def time_once(cmd: list[str], expect: int, env: dict) -> float:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seconds = time.perf_counter() - t0
    if done.returncode != expect:
        sys.exit(f"{' '.join(cmd)}: exit {done.returncode}, expected {expect}: {done.stderr.decode()[-500:]}")
    return seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="runs per case (default 7)")
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    times = {name: [] for name in CASES}
    for _ in range(args.repeats):  # interleaved, so a burst of load spreads over every case
        for name, (cmd, expect) in CASES.items():
            times[name].append(time_once(cmd, expect, env))
    print(f"cli start-up, {args.repeats} runs each, load average {os.getloadavg()[0]:.1f}:")
    for name, ts in times.items():
        print(f"  {name:40s} median {statistics.median(ts):6.3f} s  (min {min(ts):.3f}, max {max(ts):.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
