"""Two runs writing one output: exactly one wins, the other fails with one line naming the path.

The check that counts is the final rename of :func:`dytact_core.paths.atomic_output`:
the start-up check ("no output there yet") passes for both runs when they start
together, so the rename itself must refuse an output that appeared meanwhile.

Deterministic, not timing-lucky:

- the mechanism: two threads write one output (a file, a folder) and meet at a
  barrier right before their final rename (``paths._swap_in``), so both have
  passed the start-up check when they rename; one rename wins, whichever it is.
- the commands: the run under test is held right before its final rename while
  another run writes the same output whole, then goes on and must refuse. The
  other run goes in the same thread (the fitter's numba kernels and the nodes'
  DDS are not for two threads of one process): by default a stand-in writer of
  the same kind of output, and (slow) the same command.
"""
from __future__ import annotations

import os
import sys
import threading
from pathlib import Path
from typing import Any, Callable

import pytest

from dytact_core import paths
from dytact_core.errors import ConfigError
from dytact_core.paths import atomic_output
from dytact_nodes import cli

from folder_hash import tree_hash
from test_bag_support import make_capture_dir
from test_import_support import write_dexycb, write_mano_dir
from ros_isolation import ros_domain  # noqa: F401  (a ROS domain no other test run holds: replay)

APPEARED = "another output appeared there while this run was writing it"
BARRIER_S = 120.0  # only a guard against a hung test: the barrier is met as soon as both threads reach it


def _write(staged: Path, kind: str, text: str) -> None:
    if kind == "file":
        staged.write_text(text)
    else:
        staged.mkdir()
        (staged / "who.txt").write_text(text)
        (staged / "more.txt").write_text(text)


def _holds(out: Path, kind: str) -> str:
    """Whose output is at `out`, checked whole."""
    if kind == "file":
        return out.read_text()
    assert sorted(p.name for p in out.iterdir()) == ["more.txt", "who.txt"]
    assert (out / "more.txt").read_text() == (out / "who.txt").read_text()
    return (out / "who.txt").read_text()


def _no_staging_left(root: Path) -> None:
    assert not [p for p in root.rglob(".*") if p.name.endswith(".partial")]


@pytest.fixture(params=["renameat2", "rename", "no hard links"])
def mechanism(request, monkeypatch):
    """renameat2 (Linux); without it (hard link for a file, rename(2) for a folder); and a filesystem
    without hard links too (an exclusive create claims the name)."""
    if request.param == "renameat2" and sys.platform == "linux":
        assert paths._renameat2() is not None  # the case that runs here, not a fallback
    if request.param != "renameat2":
        monkeypatch.setattr(paths, "_renameat2", lambda: None)
    if request.param == "no hard links":
        def no_link(src, dst, *args, **kwargs):
            raise PermissionError(1, "Operation not permitted", str(dst))

        monkeypatch.setattr(os, "link", no_link)
    return request.param


def _race(monkeypatch, writers: list[Callable[[], Any]]) -> list[Any]:
    """Run every writer in its own thread, all meeting right before their final rename; each one's
    result, or the exception it raised."""
    barrier = threading.Barrier(len(writers), timeout=BARRIER_S)
    real = paths._swap_in

    def at_the_barrier(*args, **kwargs):
        barrier.wait()
        return real(*args, **kwargs)

    monkeypatch.setattr(paths, "_swap_in", at_the_barrier)
    results: list[Any] = [None] * len(writers)

    def run(i: int) -> None:
        try:
            results[i] = writers[i]()
        except BaseException as exc:  # noqa: BLE001  (kept, and checked by the test)
            results[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(writers))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return results


def _writer(out: Path, kind: str, name: str, **options) -> Callable[[], str]:
    def write() -> str:
        with atomic_output(out, **options) as staged:
            _write(staged, kind, name)
        return name

    return write


# -- the mechanism -----------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["file", "folder"])
@pytest.mark.parametrize("before", ["nothing", "an empty folder"])
@pytest.mark.parametrize("runs", [2, 4])
def test_of_writers_meeting_at_the_rename_exactly_one_wins(tmp_path, monkeypatch, mechanism, kind, before, runs):
    out = tmp_path / "conc" / "out"
    if before == "an empty folder":
        out.mkdir(parents=True)  # holds nothing to lose: counts as free
    results = _race(monkeypatch, [_writer(out, kind, f"run {i}") for i in range(runs)])
    won = [r for r in results if isinstance(r, str)]
    lost = [r for r in results if not isinstance(r, str)]
    assert len(won) == 1 and len(lost) == runs - 1
    for exc in lost:
        assert isinstance(exc, ConfigError)
        assert str(exc) == (f"{out}: {APPEARED} (two runs into one output?); not overwriting it, this run's "
                            "output is discarded")
    assert _holds(out, kind) == won[0]
    assert [p.name for p in out.parent.iterdir()] == ["out"]  # the losers' outputs are gone


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_an_output_that_appeared_is_refused_even_unlike_this_one(tmp_path, monkeypatch, mechanism, kind):
    """What appeared need not be another run's of the same kind: a file, a folder, a link."""
    for what in ("file", "folder", "link"):
        out = tmp_path / what / "out"
        out.parent.mkdir()
        real = paths._swap_in

        def appear(*args, **kwargs):
            if what == "link":
                out.symlink_to(tmp_path)
            else:
                _write(out, what, "someone else's")
            return real(*args, **kwargs)

        monkeypatch.setattr(paths, "_swap_in", appear)
        with pytest.raises(ConfigError, match=rf"{out}: {APPEARED}"):
            with atomic_output(out) as staged:
                _write(staged, kind, "mine")
        monkeypatch.setattr(paths, "_swap_in", real)
        if what == "link":
            assert out.is_symlink() and out.resolve() == tmp_path
        else:
            assert _holds(out, what) == "someone else's"
        _no_staging_left(tmp_path)


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_with_overwrite_the_old_output_is_swapped_in_one_step(tmp_path, monkeypatch, kind):
    """With renameat2 the old output is exchanged for the new: never moved aside, never absent."""
    out = tmp_path / "out"
    _write(out, kind, "old")

    def no_replace(*args):
        raise AssertionError("the old output was moved aside (os.replace), not exchanged")

    monkeypatch.setattr(os, "replace", no_replace)
    with atomic_output(out, overwrite=True) as staged:
        _write(staged, kind, "new")
    assert _holds(out, kind) == "new" and [p.name for p in tmp_path.iterdir()] == ["out"]


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_with_overwrite_writers_meeting_at_the_rename_each_replace_the_output_whole(tmp_path, monkeypatch,
                                                                                   mechanism, kind):
    """--overwrite asked to replace what is there: each run does, in one step, and the last one stays."""
    out = tmp_path / "out"
    _write(out, kind, "old")
    results = _race(monkeypatch, [_writer(out, kind, f"run {i}", overwrite=True) for i in range(2)])
    assert sorted(results) == ["run 0", "run 1"]
    assert _holds(out, kind) in results and [p.name for p in tmp_path.iterdir()] == ["out"]


def test_with_overwrite_a_folder_that_appeared_is_not_replaced_by_a_file(tmp_path, monkeypatch, mechanism):
    out = tmp_path / "out"
    out.write_text("old")
    real = paths._swap_in

    def appear(*args, **kwargs):
        out.unlink()
        _write(out, "folder", "someone else's")
        return real(*args, **kwargs)

    monkeypatch.setattr(paths, "_swap_in", appear)
    with pytest.raises(ConfigError, match=rf"{out}: is a folder, and this output is a file; --overwrite "
                                          r"replaces only an earlier output of the same command"):
        with atomic_output(out, overwrite=True) as staged:
            _write(staged, "file", "mine")
    assert _holds(out, "folder") == "someone else's"
    _no_staging_left(tmp_path)


class Stop(KeyboardInterrupt):
    """Ctrl-C."""


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_keep_on_puts_what_was_written_in_place_then_raises(tmp_path, kind):
    """replay keeps what its recorder closed on Ctrl-C: the same rename, the same refusal."""
    out = tmp_path / "out"
    with pytest.raises(Stop):
        with atomic_output(out, keep_on=(KeyboardInterrupt,)) as staged:
            _write(staged, kind, "partial")
            raise Stop
    assert _holds(out, kind) == "partial"
    with pytest.raises(Stop):  # nothing written yet: nothing put in place
        with atomic_output(tmp_path / "none", keep_on=(KeyboardInterrupt,)):
            raise Stop
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


# -- every command that writes an output ----------------------------------------------------

@pytest.fixture(scope="module")
def inputs(tmp_path_factory, processed_bag) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("inputs")
    bag, contacts = processed_bag("concurrent", seed=1, window=2)
    mano = write_mano_dir(root / "mano")
    dexycb, _ = write_dexycb(root / "dexycb", mano)
    return {"capture": make_capture_dir(root), "bag": bag, "contacts": contacts, "mano": mano, "dexycb": dexycb}


FIT = ["--preset", "tiny", "--iterations", "1", "--set", "threads=1"]
PIPELINE = ["--preset", "tiny", "--iterations", "1", "--window", "3", "--stride", "2", "--threads", "1"]


def _argv(command: str, inputs: dict[str, Path], out: Path, run: int) -> list[str]:
    """The command line of `command` writing `out`; `run` (0, 1) makes two runs' outputs differ."""
    i = inputs
    return {
        "synth": ["synth", "--out", str(out), "--views", "2", "--heldout-views", "0", "--frames", "5",
                  "--resolution", "24", "--seed", str(run)],
        "fit": ["fit", str(i["capture"]), "--out", str(out), *FIT, "--seed", str(run)],
        "import": ["import", "dexycb", str(i["dexycb"]), "--out", str(out), "--mano-dir", str(i["mano"]),
                   "--scale", "0.125", "--frames", "0:3", "--object-points", str(100 + run)],
        "bag from-capture": ["bag", "from-capture", str(i["capture"]), str(out)],
        "bag from-capture (rosbag2 folder)": ["bag", "from-capture", str(i["capture"]), str(out)],
        "bag to-capture": ["bag", "to-capture", str(i["bag"]), str(out)],
        "bag recover": ["bag", "recover", str(i["bag"]), str(out)],
        "process": ["process", str(i["bag"]), "--out", str(out), *PIPELINE],
        "replay": ["replay", str(i["bag"]), "--out", str(out), *PIPELINE],
        "export": ["export", str(i["contacts"]), "--out", str(out), "--format", ("npz", "hdf5")[run]],
    }[command]


# The output each command writes, and its kind.
OUTPUTS = {
    "synth": ("capture", "folder"), "fit": ("fit", "folder"), "import": ("capture", "folder"),
    "bag from-capture": ("out.mcap", "file"), "bag from-capture (rosbag2 folder)": ("out_bag", "folder"),
    "bag to-capture": ("capture", "folder"), "bag recover": ("recovered.mcap", "file"),
    "process": ("out.mcap", "file"), "replay": ("out.mcap", "file"), "export": ("out.npz", "file"),
}
COMMANDS = [pytest.param(c, marks=pytest.mark.ros) if c == "replay" else c for c in OUTPUTS]
# Two real replays take some 10 s: behind the slow marker (the stand-in case above runs one).
TWICE = [pytest.param(c, marks=[pytest.mark.ros, pytest.mark.slow]) if c == "replay" else c for c in OUTPUTS]


def _hold_the_first_rename(monkeypatch, meanwhile: Callable[[], Any]) -> list[Any]:
    """Run `meanwhile()` (another run) when the first output is about to be renamed into place, then
    let that rename go on; returns [what meanwhile returned] once it ran."""
    real = paths._swap_in
    ran: list[Any] = []

    def held(*args, **kwargs):
        if not ran:
            ran.append(None)
            ran[0] = meanwhile()
        return real(*args, **kwargs)

    monkeypatch.setattr(paths, "_swap_in", held)
    return ran


def _command_error(command: str, out: Path, err: str) -> None:
    """The losing run said why in one line naming the path, and nothing else went to stderr as an error."""
    errors = [line for line in err.splitlines() if ": error: " in line or "Traceback" in line]
    name = command.split()[0] if not command.startswith("bag") else "bag"
    assert errors == [f"dytact {name}: error: {out}: {APPEARED} (two runs into one output?); not overwriting "
                      "it, this run's output is discarded"]


@pytest.fixture
def ros_env(request):
    """A ROS domain of its own (ros_isolation's) for the replay cases, nothing for the others."""
    if request.node.callspec.params.get("command") == "replay":
        request.getfixturevalue("ros_domain")


@pytest.mark.parametrize("command", COMMANDS)
def test_a_command_refuses_an_output_that_appeared_before_its_final_rename(command, inputs, tmp_path, capsys,
                                                                          monkeypatch, ros_env):
    name, kind = OUTPUTS[command]
    out = tmp_path / name
    _hold_the_first_rename(monkeypatch, lambda: _writer(out, kind, "the other run's")())
    assert cli.main(_argv(command, inputs, out, 0)) == 2
    _command_error(command, out, capsys.readouterr().err)
    assert _holds(out, kind) == "the other run's"
    _no_staging_left(tmp_path)


@pytest.mark.parametrize("command", TWICE)
def test_two_runs_of_a_command_into_one_output_exactly_one_wins(command, inputs, tmp_path, capsys, monkeypatch,
                                                               ros_env):
    """The issue's case: `dytact fit CAP --out conc/out` twice at once, neither with --overwrite."""
    name, kind = OUTPUTS[command]
    out = tmp_path / "conc" / name
    other = _hold_the_first_rename(monkeypatch, lambda: cli.main(_argv(command, inputs, out, 1)))
    assert cli.main(_argv(command, inputs, out, 0)) == 2
    assert other == [0]  # the other run won
    _command_error(command, out, capsys.readouterr().err)
    _no_staging_left(tmp_path)
    # What is there is the other run's output, whole: a second copy of it equals it.
    twin = tmp_path / "twin" / name
    assert cli.main(_argv(command, inputs, twin, 1)) == 0
    if command in ("synth", "bag from-capture", "bag from-capture (rosbag2 folder)", "bag to-capture", "import"):
        assert tree_hash(out.parent) == tree_hash(twin.parent)
    elif command == "export":
        assert out.read_bytes()[:4] == b"\x89HDF"  # run 1 writes HDF5


def test_batch_task_refuses_an_output_that_appeared_before_its_final_rename(inputs, tmp_path, monkeypatch):
    """A batch task (what each Ray task runs) writes OUT/<name>/ through the same rename."""
    from dytact_nodes.batch import Resources, fit_options, run_capture

    out = tmp_path / "fits"
    target = out / "capture"
    options = fit_options("tiny", iterations=1)
    _hold_the_first_rename(monkeypatch, lambda: _writer(target, "folder", "the other run's")())
    result = run_capture(str(inputs["capture"]), str(out), "capture", options, Resources(), False)
    assert result == {"ok": False, "error": f"{target}: {APPEARED} (two runs into one output?); not "
                                            "overwriting it, this run's output is discarded"}
    assert _holds(target, "folder") == "the other run's"
    _no_staging_left(tmp_path)


def test_two_batch_tasks_into_one_output_exactly_one_wins(inputs, tmp_path, monkeypatch):
    from dytact_core.export import load_contacts
    from dytact_nodes.batch import Resources, fit_options, run_capture

    out = tmp_path / "fits"
    options = fit_options("tiny", iterations=1)

    def task():
        return run_capture(str(inputs["capture"]), str(out), "capture", options, Resources(), False)

    other = _hold_the_first_rename(monkeypatch, task)
    result = task()
    assert other[0]["ok"] is True and result["ok"] is False and APPEARED in result["error"]
    assert sorted(p.name for p in (out / "capture").iterdir()) == ["checkpoint.pt", "contacts.npz", "summary.json"]
    assert load_contacts(out / "capture" / "contacts.npz") is not None
    _no_staging_left(tmp_path)


def test_replay_keeps_what_was_recorded_on_ctrl_c(inputs, tmp_path, monkeypatch):
    """Ctrl-C during a replay: the recorder's bag goes to `out` (through the same rename), then the
    interrupt goes on."""
    from dytact_core.fit import preset
    from dytact_nodes.bag.mcap import BagReader, BagWriter
    from dytact_nodes.nodes import replay as replay_module

    def interrupted(params, timeout, log):
        with BagWriter(params["record"]["out"]) as w:  # what the recorder closes when the run stops
            w.add_topic("/dytact/contact/instant", "std_msgs/msg/String")
        raise Stop

    monkeypatch.setattr(replay_module, "_replay_one_process", interrupted)
    out = tmp_path / "out.mcap"
    with pytest.raises(Stop):
        replay_module.replay(inputs["bag"], out, preset("tiny"), log=lambda s: None)
    with BagReader(out) as r:
        assert "/dytact/contact/instant" in r.topics
    assert [p.name for p in tmp_path.iterdir()] == ["out.mcap"]
