"""Outputs are never overwritten unless asked, and then whole: atomic_output and every command that writes."""
from __future__ import annotations

from pathlib import Path

import pytest

from dytact_core.errors import ConfigError
from dytact_core.paths import atomic_output, refuse_existing
from dytact_nodes import cli

from folder_hash import tree_hash
from test_bag_support import make_capture_dir


class Boom(Exception):
    """Stands for a writer that fails halfway."""


def _old_folder(path: Path) -> Path:
    path.mkdir()
    (path / "old.txt").write_text("old")
    (path / "keep.txt").write_text("old")
    return path


def test_existing_output_is_refused_unless_overwrite(tmp_path):
    out = _old_folder(tmp_path / "out")
    with pytest.raises(ConfigError, match=r"out: output exists already, not overwriting \(--overwrite replaces it\)"):
        with atomic_output(out):
            pass
    (tmp_path / "f.mcap").write_bytes(b"x")
    with pytest.raises(ConfigError, match=r"f.mcap: output exists already"):
        refuse_existing(tmp_path / "f.mcap", overwrite=False)
    # Nothing to lose in an empty folder.
    (tmp_path / "empty").mkdir()
    refuse_existing(tmp_path / "empty", overwrite=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "f.mcap", "out"]


@pytest.mark.parametrize("old_kind, new_kind", [
    ("none", "file"), ("file", "file"), ("empty folder", "file"),
    ("none", "folder"), ("folder", "folder"), ("empty folder", "folder"),
])
def test_overwrite_replaces_the_output_whole(tmp_path, old_kind, new_kind):
    out = tmp_path / "out"
    if old_kind == "file":
        out.write_text("old")
    elif old_kind == "folder":
        _old_folder(out)
    elif old_kind == "empty folder":
        out.mkdir()
    with atomic_output(out, overwrite=True) as staged:
        assert staged.name == "out" and staged.parent.parent == tmp_path and not staged.exists()
        if new_kind == "file":
            staged.write_text("new")
        else:
            staged.mkdir()
            (staged / "new.txt").write_text("new")
    if new_kind == "file":
        assert out.read_text() == "new"
    else:
        assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no staging folder left


@pytest.mark.parametrize("old_kind, new_kind", [("file", "folder"), ("folder", "file")])
def test_overwrite_never_puts_a_file_in_place_of_a_folder_or_back(tmp_path, old_kind, new_kind):
    out = tmp_path / "out"
    if old_kind == "file":
        out.write_text("old")
    else:
        _old_folder(out)
    before = tree_hash(tmp_path)
    # Known at the start (`kind`): refused before anything is written.
    with pytest.raises(ConfigError, match=rf"out: is a {old_kind}, and this output is a {new_kind}; "
                                          r"--overwrite replaces only an earlier output of the same command"):
        with atomic_output(out, overwrite=True, kind=new_kind):
            raise AssertionError("the block must not run")
    # Found only at the end: refused all the same, and the old output stays.
    with pytest.raises(ConfigError, match=rf"out: is a {old_kind}, and this output is a {new_kind}"):
        with atomic_output(out, overwrite=True) as staged:
            if new_kind == "file":
                staged.write_text("new")
            else:
                staged.mkdir()
    assert tree_hash(tmp_path) == before


@pytest.mark.parametrize("old_kind", ["none", "file", "folder"])
def test_a_failed_write_leaves_the_old_output_untouched(tmp_path, old_kind):
    out = tmp_path / "out"
    if old_kind == "file":
        out.write_text("old")
    elif old_kind == "folder":
        _old_folder(out)
    before = tree_hash(tmp_path)
    with pytest.raises(Boom):
        with atomic_output(out, overwrite=True) as staged:
            staged.mkdir()
            (staged / "old.txt").write_text("half new")
            raise Boom
    assert tree_hash(tmp_path) == before
    assert [p.name for p in tmp_path.iterdir()] == ([] if old_kind == "none" else ["out"])


def test_unwritable_output_is_found_before_writing(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match=r"file/out: cannot write the output there"):
        with atomic_output(tmp_path / "file" / "out"):
            raise AssertionError("the block must not run")
    with pytest.raises(ConfigError, match=r"/proc/dytact_out: cannot write the output there"):
        with atomic_output(Path("/proc/dytact_out")):
            raise AssertionError("the block must not run")


# -- the commands ------------------------------------------------------------------------

@pytest.fixture
def dytact(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_core.synth.cli", "dytact_core.fit.cli",
                                                 "dytact_nodes.cli.bag"])
    return cli.main


def test_bag_commands_refuse_existing_outputs(tmp_path, dytact, capsys):
    src = make_capture_dir(tmp_path / "a")
    other = make_capture_dir(tmp_path / "b", T=4, C=3, seed=7)
    unrelated = tmp_path / "unrelated.mcap"
    unrelated.write_bytes(b"someone else's bag")
    assert dytact(["bag", "from-capture", str(src), str(unrelated)]) == 2
    err = capsys.readouterr().err
    assert f"dytact bag: error: {unrelated}: output exists already, not overwriting" in err
    assert unrelated.read_bytes() == b"someone else's bag"

    bag = tmp_path / "c.mcap"
    assert dytact(["bag", "from-capture", str(src), str(bag)]) == 0
    before = tree_hash(other)
    assert dytact(["bag", "to-capture", str(bag), str(other)]) == 2
    assert "output exists already" in capsys.readouterr().err
    assert tree_hash(other) == before

    # --overwrite: the old capture is replaced, not mixed (it had more cameras and frames).
    assert dytact(["bag", "to-capture", "--overwrite", str(bag), str(other)]) == 0
    assert tree_hash(other) == tree_hash(src)
    assert dytact(["bag", "from-capture", "--overwrite", str(src), str(unrelated)]) == 0
    assert dytact(["bag", "to-capture", str(unrelated), str(tmp_path / "back")]) == 0
    assert tree_hash(tmp_path / "back") == tree_hash(src)
    assert not list(tmp_path.rglob("*.partial"))


def test_to_capture_with_a_bad_bag_and_overwrite_keeps_the_old_capture(tmp_path, dytact, capsys):
    other = make_capture_dir(tmp_path / "b")
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    before = tree_hash(other)
    assert dytact(["bag", "to-capture", "--overwrite", str(tmp_path / "junk.mcap"), str(other)]) == 2
    assert "bad magic" in capsys.readouterr().err
    assert tree_hash(other) == before
    assert not list(tmp_path.rglob("*.partial"))


def test_fit_refuses_a_used_out_then_replaces_it_with_overwrite(tmp_path, dytact, capsys):
    cap = tmp_path / "cap"
    assert dytact(["synth", "--out", str(cap), "--views", "2", "--heldout-views", "0", "--frames", "5",
                   "--resolution", "24"]) == 0
    assert dytact(["synth", "--out", str(cap), "--views", "2", "--frames", "5"]) == 2
    assert f"{cap}: output exists already, not overwriting" in capsys.readouterr().err
    out = _old_folder(tmp_path / "fit")
    fit = ["fit", str(cap), "--out", str(out), "--preset", "tiny", "--iterations", "1", "--set", "threads=1"]
    assert dytact(fit) == 2
    err = capsys.readouterr().err
    assert f"dytact fit: error: {out}: output exists already, not overwriting" in err
    assert "fitting" not in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt", "old.txt"]
    assert dytact(fit + ["--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint.pt", "contacts.npz", "summary.json"]


def test_fit_into_an_unwritable_out_fails_before_fitting(tmp_path, dytact, capsys):
    cap = make_capture_dir(tmp_path)
    assert dytact(["fit", str(cap), "--out", "/proc/dytact_fit", "--preset", "tiny"]) == 2
    captured = capsys.readouterr()
    assert "/proc/dytact_fit: cannot write the output there" in captured.err and "fitting" not in captured.out


def test_fit_with_contacts_npz_as_a_folder_fails_before_fitting(tmp_path, dytact, capsys):
    cap = make_capture_dir(tmp_path)
    (tmp_path / "out" / "contacts.npz").mkdir(parents=True)
    assert dytact(["fit", str(cap), "--out", str(tmp_path / "out"), "--preset", "tiny"]) == 2
    captured = capsys.readouterr()
    assert "out: output exists already, not overwriting" in captured.err and "fitting" not in captured.out


def test_an_output_that_holds_an_input_or_the_working_directory_is_refused(tmp_path, dytact, capsys,
                                                                           monkeypatch):
    src = make_capture_dir(tmp_path / "a")
    bag = src / "inside.mcap"
    assert dytact(["bag", "from-capture", str(src), str(tmp_path / "c.mcap")]) == 0
    (tmp_path / "c.mcap").rename(bag)
    before = tree_hash(src)
    assert dytact(["bag", "to-capture", "--overwrite", str(bag), str(src)]) == 2
    assert f"{src}: the output holds {bag}, which replacing it would delete" in capsys.readouterr().err
    assert dytact(["fit", str(src), "--out", str(src), "--overwrite", "--preset", "tiny"]) == 2
    assert f"{src}: the output holds {src}" in capsys.readouterr().err
    monkeypatch.chdir(src)
    with pytest.raises(ConfigError, match=r"the output holds .*which replacing it would delete"):
        with atomic_output(Path(".."), overwrite=True):
            raise AssertionError("the block must not run")
    with pytest.raises(ConfigError, match=r"/: not a file or folder that an output can replace"):
        with atomic_output(Path("/"), overwrite=True):
            raise AssertionError("the block must not run")
    assert tree_hash(src) == before


def test_a_symbolic_link_as_the_output_is_replaced_not_its_target(tmp_path):
    target = _old_folder(tmp_path / "target")
    (tmp_path / "link").symlink_to(target)
    with atomic_output(tmp_path / "link", overwrite=True) as staged:
        staged.write_text("new")
    assert (tmp_path / "link").read_text() == "new" and not (tmp_path / "link").is_symlink()
    assert sorted(p.name for p in target.iterdir()) == ["keep.txt", "old.txt"]



@pytest.mark.parametrize("source, where", [(0, "."), (0, "fits"), (1, "sub/fits")])
def test_batch_refuses_an_output_inside_its_input(tmp_path, source, where, capsys):
    from dytact_nodes.batch import fit_many

    caps = [make_capture_dir(tmp_path / "a").rename(tmp_path / "a" / "ca"),
            make_capture_dir(tmp_path / "b").rename(tmp_path / "b" / "cb")]
    out = caps[source] / where if where != "." else caps[source]
    before = tree_hash(tmp_path)
    with pytest.raises(ConfigError, match=rf"batch: field '--out' is '{out}', which is the source "
                                          rf"'{caps[source]}' or lies inside it: OUT/<name>/ and OUT/.batch/ "
                                          r"would be written into the input; choose another --out"):
        fit_many(caps, out, preset="tiny", progress=False)
    assert tree_hash(tmp_path) == before and (out == caps[source] or not out.exists())


def test_batch_cap_out_cap_is_one_line_and_writes_nothing(tmp_path, capsys):
    cap = make_capture_dir(tmp_path)
    names = sorted(p.name for p in cap.iterdir())
    assert cli.main(["batch", str(cap), "--out", str(cap), "--preset", "tiny", "--quiet"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"dytact batch: error: batch: field '--out' is '{cap}', which is the source '{cap}' or lies inside it: "
        "OUT/<name>/ and OUT/.batch/ would be written into the input; choose another --out"]
    assert sorted(p.name for p in cap.iterdir()) == names  # no CAP/capture/, no CAP/.batch/


@pytest.mark.parametrize("command, old_kind", [("from-capture", "folder"), ("from-capture (rosbag2)", "file"),
                                               ("to-capture", "file"), ("recover", "folder")])
def test_bag_overwrite_never_swaps_a_file_and_a_folder(tmp_path, dytact, capsys, command, old_kind):
    src = make_capture_dir(tmp_path / "a")
    bag = tmp_path / "c.mcap"
    assert dytact(["bag", "from-capture", str(src), str(bag)]) == 0
    name = {"from-capture": "b.mcap", "from-capture (rosbag2)": "b_bag", "to-capture": "cap",
            "recover": "r.mcap"}[command]
    out = tmp_path / "outs" / name
    out.parent.mkdir()
    if old_kind == "folder":
        _old_folder(out)
    else:
        out.write_text("old")
    argv = {"from-capture": ["from-capture", str(src)], "from-capture (rosbag2)": ["from-capture", str(src)],
            "to-capture": ["to-capture", str(bag)], "recover": ["recover", str(bag)]}[command]
    before = tree_hash(out.parent)
    capsys.readouterr()
    assert dytact(["bag", *argv, str(out), "--overwrite"]) == 2
    new_kind = "file" if old_kind == "folder" else "folder"
    assert capsys.readouterr().err == (f"dytact bag: error: {out}: is a {old_kind}, and this output is a {new_kind}; "
                                       "--overwrite replaces only an earlier output of the same command: remove it "
                                       "or choose another output\n")
    assert tree_hash(out.parent) == before and [p.name for p in out.parent.iterdir()] == [name]
