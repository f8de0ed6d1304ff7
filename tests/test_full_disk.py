"""A full disk ends a command with one line naming its output, a non-zero exit, and nothing left behind.

The disk is made "full" by the kernel, without root: a file size limit on this
process (RLIMIT_FSIZE, what ``ulimit -f`` sets) with SIGXFSZ ignored, so every
write that would take a file past the limit fails with EFBIG, whoever makes it
(Python, zipfile, libpng, torch's zip writer, the mcap writer). A full disk
fails the same writes with ENOSPC; :func:`dytact_core.paths.atomic_output`
treats both alike (checked by hand on a 300 KB tmpfs).
"""
from __future__ import annotations

import resource
import signal
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pytest

from dytact_nodes import cli

from test_bag_support import make_capture_dir


@contextmanager
def file_size_limit(nbytes: int) -> Iterator[None]:
    """Writes past `nbytes` in any one file fail (EFBIG) while the block runs."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, previous)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, processed_bag) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("inputs")
    _, contacts = processed_bag("full_disk", seed=2, window=2)
    capture = make_capture_dir(root)
    bag = root / "capture.mcap"
    assert cli.main(["bag", "from-capture", str(capture), str(bag)]) == 0
    # Fitted once without a limit: the rasterizer's kernels are compiled (and cached on disk) before
    # any limit holds, so the writes that fail below are the command's own.
    assert cli.main(["fit", str(capture), "--out", str(root / "fit"), *FIT]) == 0
    return {"capture": capture, "bag": bag, "contacts": contacts, "checkpoint": root / "fit" / "checkpoint.pt"}


FIT = ["--preset", "tiny", "--iterations", "1", "--set", "threads=1"]

# Each command, its output, and a limit below the largest file it writes (the fit's: checkpoint.pt,
# after contacts.npz fits; the case, torch's zip writer failing after the whole fit).
CASES = {
    "fit": (lambda i, out: ["fit", str(i["capture"]), "--out", str(out), *FIT], "fit", 100_000),
    "synth": (lambda i, out: ["synth", "--out", str(out), "--views", "2", "--heldout-views", "0", "--frames", "5",
                              "--resolution", "24"], "capture", 20_000),
    "bag from-capture": (lambda i, out: ["bag", "from-capture", str(i["capture"]), str(out)], "out.mcap", 20_000),
    "process": (lambda i, out: ["process", str(i["bag"]), "--out", str(out), "--preset", "tiny", "--iterations",
                                "1", "--threads", "1"], "out.mcap", 100_000),
    "bag to-capture": (lambda i, out: ["bag", "to-capture", str(i["bag"]), str(out)], "capture", 5_000),
    "bag recover": (lambda i, out: ["bag", "recover", str(i["bag"]), str(out)], "out.mcap", 20_000),
    "export": (lambda i, out: ["export", str(i["contacts"]), "--out", str(out)], "out.npz", 2_000),
    "export hdf5": (lambda i, out: ["export", str(i["contacts"]), "--out", str(out), "--format", "hdf5"], "out.h5",
                    2_000),
}


@pytest.mark.parametrize("command", list(CASES))
def test_a_full_disk_is_one_line_naming_the_output(command, inputs, tmp_path, capsys):
    argv, name, limit = CASES[command]
    out = tmp_path / name
    if command == "fit":
        assert inputs["checkpoint"].stat().st_size > limit > 0  # the limit bites at the checkpoint
    capsys.readouterr()
    with file_size_limit(limit):
        code = cli.main(argv(inputs, out))
    err = capsys.readouterr().err
    assert code == 2
    errors = [line for line in err.splitlines() if ": error: " in line or "Traceback" in line]
    prog = command.split()[0]
    assert errors == [f"dytact {prog}: error: {out}: cannot write the output (File too large); nothing was written"]
    assert list(tmp_path.iterdir()) == []  # no output, no staging folder
