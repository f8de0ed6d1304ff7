"""The `dytact` command line.

Each group of subcommands is a module exposing `register(subparsers)`: the
core's next to the code they drive (`dytact_core.fit.cli`...), the ROS
layer's in this package (`dytact_nodes.cli.bag`, `.pipeline`, `.batch`).
Those modules stay light at import time (heavy imports happen inside the
handlers), so `dytact --help` is fast and core commands work even where ROS
is broken: building the parser imports neither torch nor numpy, numba or
rclpy (tests/test_cli_startup.py; timings in bench/cli_startup.py).
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from dytact_core import __version__
from dytact_core.errors import DytactError

# Modules that add subcommands, in --help order.
COMMAND_MODULES = [
    "dytact_core.synth.cli",
    "dytact_core.fit.cli",
    "dytact_core.benchmark_cli",
    "dytact_core.importers.cli",
    "dytact_nodes.cli.bag",
    "dytact_nodes.cli.pipeline",
    "dytact_nodes.cli.batch",
    "dytact_nodes.cli.view",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dytact",
        description="DyTact: dynamic hand-object contact from multi-view video.",
    )
    parser.add_argument("--version", action="version", version=f"dytact {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


class Stopped(KeyboardInterrupt):
    """Raised by the command line's own SIGINT and SIGTERM handlers; :attr:`signum` says which.

    Every ``except KeyboardInterrupt`` cleanup catches it. It is a subclass
    because CPython's exit path compares the exception type exactly: with a
    plain KeyboardInterrupt, about one SIGTERM in six ended the process with
    "killed by SIGINT" (-2) although :func:`main` had caught it and returned
    130 (tests/test_replay.py, run in a loop)."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def stop(signum: int, frame: object) -> None:
    raise Stopped(signum)  # SIGTERM cleans up like Ctrl-C: no half-written output is left


def stop_signal(exc: BaseException) -> int:
    """The signal an interrupt came from: a :class:`Stopped`'s, else SIGINT (Python's own Ctrl-C)."""
    return getattr(exc, "signum", int(signal.SIGINT))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, stop)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # not when started with SIGINT ignored
            previous[signal.SIGINT] = signal.signal(signal.SIGINT, stop)
    try:
        return _run(argv)
    except KeyboardInterrupt as exc:  # before a command started (its handler says more): while importing
        signum = stop_signal(exc)
        print(f"dytact: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DytactError as exc:
        print(f"dytact {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        # The shell's convention, 128 + the signal: 130 for Ctrl-C (SIGINT), 143 for SIGTERM.
        signum = stop_signal(exc)
        print(f"dytact {args.command}: interrupted ({signal.Signals(signum).name})", file=sys.stderr)
        return 128 + signum
    except ModuleNotFoundError as exc:
        top = (exc.name or "").split(".")[0]
        if top != "rclpy" and not top.endswith(("_msgs", "_interfaces")):
            raise
        print(f"dytact {args.command}: error: ROS 2 is not available here (no module {exc.name!r}): "
              "pip install 'dytact[ros]' for the Jazzy wheels, or source /opt/ros/jazzy/setup.bash",
              file=sys.stderr)
        return 2

