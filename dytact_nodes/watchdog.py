"""Stop the processes of a local Ray cluster when the driver that started it dies, even by ``kill -9``.

Ray makes the processes a driver starts (GCS, raylet, monitors) die with it
(``PR_SET_PDEATHSIG``), but the raylet's own children, ``ray::DashboardAgent``
and ``ray::RuntimeEnvAgent``, only notice that the raylet is gone and then
hang on their way out: after a ``kill -9`` of a ``dytact batch`` driver they
stayed alive, orphaned, for good (Ray 2.61; their logs say "The parent is
dead"). :func:`start`, called before ``ray.init``, runs this module as a
child of the driver (``python -m dytact_nodes.watchdog``) that holds the
read end of a pipe. Every :data:`PERIOD_S` seconds it adds the driver's new
children (all but those it had before, and the watchdog) and everything
below them to its list, and the driver also writes its processes into the
pipe (:meth:`Watchdog.follow`, after ``ray.init``), so that they are known
even if it dies before the next look. When the pipe closes (the driver
closed it after ``ray.shutdown()``, or it died, whatever the way) the
watchdog sends SIGTERM to each that is left, then SIGKILL after
:data:`GRACE_S` seconds. A process is known by its pid and start time, so
a reused pid is never signalled. The one gap: a process the cluster
started less than :data:`PERIOD_S` before the driver died, before the
driver wrote it into the pipe, may be missed (its parent is gone by the
next look, and nothing in /proc ties it to the driver any more).

Linux only (it reads ``/proc``); elsewhere :func:`start` returns None.
"""
from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

PERIOD_S = 0.2  # seconds between refreshes of the list of the cluster's processes
GRACE_S = 2.0  # seconds between SIGTERM and SIGKILL

Proc = tuple[int, int]  # (pid, start time in clock ticks since boot)


def process_table() -> dict[int, tuple[int, int]]:
    """pid -> (parent pid, start time) for every live process in /proc (zombies, and those that vanish
    while read, are left out)."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            text = (entry / "stat").read_text()
        except OSError:
            continue
        # The command name (field 2) is in parentheses and may hold spaces: split after its last ')'.
        fields = text[text.rindex(")") + 2:].split()
        if fields[0] not in ("Z", "X"):
            table[int(entry.name)] = (int(fields[1]), int(fields[19]))
    return table


def children(pid: int, table: dict[int, tuple[int, int]]) -> set[Proc]:
    """The direct children of `pid` in `table`, as (pid, start time)."""
    return {(p, start) for p, (ppid, start) in table.items() if ppid == pid}


def alive(procs: set[Proc], table: dict[int, tuple[int, int]]) -> set[Proc]:
    """Those of `procs` still running (same pid, same start time)."""
    return {(p, s) for p, s in procs if p in table and table[p][1] == s}


def refresh(known: set[Proc], table: dict[int, tuple[int, int]]) -> set[Proc]:
    """`known` less what has exited, plus every live descendant of what is left."""
    below: dict[int, list[Proc]] = {}
    for p, (ppid, start) in table.items():
        below.setdefault(ppid, []).append((p, start))
    out = alive(known, table)
    todo = [p for p, _ in out]
    while todo:
        for child in below.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child[0])
    return out


def _send(procs: set[Proc], sig: int) -> None:
    for pid, _ in procs:
        try:
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def stop(procs: set[Proc], grace: float = GRACE_S) -> None:
    """SIGTERM each of `procs` still running, then SIGKILL those left after `grace` seconds."""
    left = alive(procs, process_table())
    _send(left, signal.SIGTERM)
    deadline = time.monotonic() + grace
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = alive(left, process_table())
    _send(left, signal.SIGKILL)


def parse(text: str) -> set[Proc]:
    """``pid:start`` items, separated by white space."""
    out = set()
    for item in text.split():
        pid, _, start_time = item.partition(":")
        out.add((int(pid), int(start_time)))
    return out


def watch(driver: Proc, ignore: set[Proc], pipe: int) -> None:
    """Follow the children `driver` starts (not those in `ignore`), theirs, and those written into `pipe`
    (``pid:start`` lines) until `pipe` reads end-of-file, then stop them all."""
    table = process_table()
    ignore = ignore | {(os.getpid(), table[os.getpid()][1])}
    known: set[Proc] = set()
    buffer = b""
    while True:
        if alive({driver}, table):
            known |= children(driver[0], table) - ignore
        known = refresh(known, table)
        ready, _, _ = select.select([pipe], [], [], PERIOD_S)
        data = os.read(pipe, 65536) if ready else b""
        buffer += data
        lines, _, buffer = buffer.rpartition(b"\n")
        known |= parse(lines.decode()) - ignore
        if ready and not data:
            break
        table = process_table()
    # The driver's children may be gone and theirs orphaned (parent pid 1): the list still has them.
    stop(refresh(known, process_table()) | known)


class Watchdog:
    """The driver's handle on a running watchdog (see :func:`start`)."""

    def __init__(self, proc: subprocess.Popen, pipe: int, ignore: set[Proc]) -> None:
        self.proc = proc
        self.pipe = pipe
        self.ignore = ignore  # this process's children that are not the watchdog's business

    def follow(self) -> None:
        """Tell the watchdog about every process below this one now (bar those it ignores)."""
        table = process_table()
        procs = refresh(children(os.getpid(), table) - self.ignore, table)
        if procs:
            os.write(self.pipe, "".join(f"{p}:{s}\n" for p, s in sorted(procs)).encode())

    def close(self, timeout: float = 2 * GRACE_S + 5) -> None:
        """Close the pipe: the watchdog stops what is left of what it follows, and exits (waited for)."""
        os.close(self.pipe)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=timeout)


def start(timeout: float = 30.0) -> Watchdog | None:
    """Start watching the children this process starts from now on, and theirs; returns once the watchdog
    runs (at most `timeout` seconds). None where there is no /proc (not Linux)."""
    if not Path("/proc/self/stat").exists():
        return None
    table = process_table()
    me = (os.getpid(), table[os.getpid()][1])
    before = children(me[0], table)
    read, write = os.pipe()
    args = [f"{p}:{s}" for p, s in [me, *sorted(before)]]
    proc = subprocess.Popen([sys.executable, "-m", "dytact_nodes.watchdog", *args], stdin=read,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, close_fds=True)
    os.close(read)
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if ready:
        proc.stdout.readline()
    proc.stdout.close()
    started = process_table().get(proc.pid)
    return Watchdog(proc, write, before | ({(proc.pid, started[1])} if started else set()))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dytact_nodes.watchdog DRIVER [IGNORED ...]``, each as pid:start; the pipe is stdin."""
    # Ctrl-C and a scheduler's SIGTERM reach the driver's whole process group: the driver stops the
    # cluster itself and closes the pipe, and this process stays to clean up if it cannot.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    driver, *ignored = [next(iter(parse(a))) for a in (sys.argv[1:] if argv is None else argv)]
    print("watching", flush=True)  # start() waits for this line
    with contextlib.suppress(BrokenPipeError):
        sys.stdout.close()
    watch(driver, set(ignored), sys.stdin.fileno())
    return 0


if __name__ == "__main__":
    sys.exit(main())
