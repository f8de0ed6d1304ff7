"""The watchdog that stops a local Ray cluster's processes when its driver dies (dytact_nodes/watchdog.py)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dytact_nodes import watchdog

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="the watchdog reads /proc (Linux)")
ROOT = Path(__file__).resolve().parent.parent

# A driver that starts the watchdog, then a process tree (a shell and two sleeps below it: a raylet and its
# agents), tells the watchdog about it, prints the tree as pid:start, then waits to be killed ("wait") or
# closes the pipe ("close").
DRIVER = """
import os, subprocess, sys, time
from dytact_nodes import watchdog
guard = watchdog.start()
tree = subprocess.Popen(["sh", "-c", "sleep 300 & sleep 300 & wait"])
me = {(tree.pid, watchdog.process_table()[tree.pid][1])}
while len(watchdog.refresh(me, watchdog.process_table())) < 3:
    time.sleep(0.05)
guard.follow()
procs = watchdog.refresh(me, watchdog.process_table())
print(guard.proc.pid, " ".join(f"{p}:{s}" for p, s in sorted(procs)), flush=True)
if sys.argv[1] == "close":
    guard.close()
    print(guard.proc.returncode, flush=True)
time.sleep(300)
"""


def _left(procs: set, timeout: float) -> set:
    """Those of `procs` still running after at most `timeout` seconds."""
    deadline = time.monotonic() + timeout
    left = watchdog.alive(procs, watchdog.process_table())
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = watchdog.alive(left, watchdog.process_table())
    return left


def _run_driver(how: str):
    driver = subprocess.Popen([sys.executable, "-c", DRIVER, how], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)})
    dog, *tree = driver.stdout.readline().split()
    procs = {(int(p), int(s)) for p, s in (x.split(":") for x in tree)}
    return driver, int(dog), procs


def _kill(procs: set) -> None:
    for pid, _ in watchdog.alive(procs, watchdog.process_table()):
        os.kill(pid, signal.SIGKILL)


def test_a_killed_drivers_process_tree_is_stopped():
    """kill -9 of the driver: the tree it started, orphans included, and the watchdog are gone soon after."""
    driver, dog, procs = _run_driver("wait")
    try:
        assert len(procs) == 3 and watchdog.alive(procs, watchdog.process_table()) == procs
        driver.kill()  # SIGKILL: no cleanup of its own
        driver.wait(timeout=10)
        dog_proc = {(dog, watchdog.process_table()[dog][1])} if dog in watchdog.process_table() else set()
        assert _left(procs, 5 * watchdog.GRACE_S) == set()
        assert _left(dog_proc, 5.0) == set()
    finally:
        driver.kill()
        _kill(procs)


def test_closing_the_pipe_stops_what_is_left_and_the_watchdog_exits():
    driver, _, procs = _run_driver("close")
    try:
        assert driver.stdout.readline().strip() == "0"  # the watchdog's exit status
        assert _left(procs, 5.0) == set()
    finally:
        driver.kill()
        driver.wait(timeout=10)
        _kill(procs)


def test_a_reused_pid_is_not_signalled():
    me = watchdog.process_table()[os.getpid()]
    assert watchdog.alive({(os.getpid(), me[1])}, watchdog.process_table()) == {(os.getpid(), me[1])}
    assert watchdog.alive({(os.getpid(), me[1] + 1)}, watchdog.process_table()) == set()
    watchdog.stop({(os.getpid(), me[1] + 1)}, grace=0.0)  # another process's start time: left alone
    assert watchdog.children(os.getppid(), watchdog.process_table()) >= {(os.getpid(), me[1])}
