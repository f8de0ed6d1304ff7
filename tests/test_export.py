"""`dytact export`: per-frame arrays from a contact bag, and the streaming iterator."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.errors import BagError
from dytact_nodes.bag.export import bag_arrays, export_bag, iter_contacts, read_hdf5
from dytact_nodes.bag.mcap import BagReader
from dytact_nodes.msg.outputs import CONTACT_ACCUMULATED, CONTACT_INSTANT, accumulated_from_msg, instant_from_msg


@pytest.fixture(scope="module")
def contact_bag(processed_bag):
    return processed_bag("export", seed=3, window=2)


def _reference(out):
    """Straight from the messages: per frame the instant cloud, and the accumulated maps."""
    instants, maps = [], []
    with BagReader(out) as r:
        for m in r.decoded([CONTACT_INSTANT, CONTACT_ACCUMULATED]):
            (instants if m.topic == CONTACT_INSTANT else maps).append(
                instant_from_msg(m.msg) if m.topic == CONTACT_INSTANT else accumulated_from_msg(m.msg))
    return instants, maps


def test_arrays_follow_the_messages(contact_bag):
    bag, out = contact_bag
    a = bag_arrays(out)
    instants, maps = _reference(out)
    T = len(instants)
    assert a["stamps_ns"].shape == (T,) and list(a["sides"]) == ["right"]
    offsets = a["right/contact_offsets"]
    assert offsets[0] == 0 and offsets[-1] == len(a["right/contact_value"])
    for t in range(T):
        rows = slice(offsets[t], offsets[t + 1])
        np.testing.assert_array_equal(a["right/contact_positions"][rows, 0], instants[t]["x"])
        np.testing.assert_array_equal(a["right/contact_face_id"][rows], instants[t]["face_id"])
        assert np.all(a["right/contact_frame"][rows] == t)
    # Per-frame vertex contact: the steps of the running sum, which add back up to the final map.
    np.testing.assert_allclose(a["right/vertex_contact"].sum(axis=0), maps[-1]["right"]["value"], atol=1e-5)
    np.testing.assert_allclose(a["right/vertex_contact"][1], maps[1]["right"]["value"] - maps[0]["right"]["value"],
                               atol=1e-6)
    assert a["object_poses"].shape == (T, 1, 4, 4)
    np.testing.assert_allclose(a["object_poses"][:, 0, 3], [[0, 0, 0, 1]] * T)
    with BagReader(bag) as r:
        from dytact_nodes.msg.convert import joint_state_to_mano

        transl = np.stack([joint_state_to_mano(m.msg)["transl"] for m in r.decoded(["/hand/right/mano"])])
    np.testing.assert_array_equal(a["right/mano_transl"], transl)


@pytest.mark.parametrize("fmt", ["npz", "hdf5", "parquet"])
def test_export_round_trip(tmp_path, contact_bag, fmt):
    _, out = contact_bag
    path = tmp_path / f"x.{fmt}"
    arrays = export_bag(out, path, fmt=fmt, tau=0.004)
    if fmt == "npz":
        with np.load(path) as f:
            back = {k: f[k] for k in f.files}
    elif fmt == "hdf5":
        back = read_hdf5(path)
    else:
        from dytact_core.learn.parquet import read_parquet

        back = read_parquet(path)
    assert set(back) == set(arrays)
    for key, value in arrays.items():
        np.testing.assert_array_equal(back[key], value, err_msg=key)
    assert float(back["tau"]) == 0.004


def test_the_bag_records_tau_and_the_fit_config(contact_bag):
    import json

    from dytact_nodes.bag.export import bag_settings

    bag, out = contact_bag
    with BagReader(out) as r:
        records = r.metadata()
        topics = r.topics
    assert {"dytact_fit_config", "dytact_contact_config"} <= set(records)
    assert "/dytact/fit/config" in topics and "/dytact/contact/config" in topics
    assert json.loads(records["dytact_fit_config"]["json"])["iterations"] == 2
    a = bag_arrays(out)  # no tau given: the bag's
    assert float(a["tau"]) == 0.004
    settings = json.loads(str(a["config"]))
    assert settings["fit"]["preset"] == "tiny" and settings["contact"]["readout"] == "disks"
    with pytest.raises(BagError, match=r"--tau 0.005 disagrees with the tau the bag was made with \(0.004\)"):
        bag_arrays(out, tau=0.005)
    # A bag that records nothing: tau as given, NaN by default.
    assert bag_settings(bag)[1] == {} and np.isnan(bag_settings(bag)[0]) and bag_settings(bag, 0.003)[0] == 0.003


def test_iterator_streams_frames(contact_bag):
    _, out = contact_bag
    frames = list(iter_contacts(out))
    instants, maps = _reference(out)
    assert len(frames) == len(instants)
    assert [f.stamp_ns for f in frames] == sorted(f.stamp_ns for f in frames)
    for f, inst, acc in zip(frames, instants, maps):
        np.testing.assert_array_equal(f.instant, inst)
        np.testing.assert_array_equal(f.accumulated["right"]["value"], acc["right"]["value"])
        assert f.object_poses.shape == (1, 4, 4) and "right" in f.mano


def test_export_errors(tmp_path, contact_bag):
    bag, out = contact_bag
    with pytest.raises(BagError, match=r"no '/dytact/contact/instant' topic"):
        bag_arrays(bag)
    with pytest.raises(BagError, match=r"format must be one of npz, hdf5, parquet, got 'csv'"):
        export_bag(out, tmp_path / "x.csv", fmt="csv")


def test_export_refuses_an_existing_file_unless_overwrite(tmp_path, contact_bag, monkeypatch, capsys):
    from dytact_nodes import cli

    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_nodes.cli.pipeline"])
    _, out = contact_bag
    target = tmp_path / "existing.npz"
    export_bag(out, target, fmt="hdf5")  # an earlier export, in the other format
    before = target.read_bytes()
    assert cli.main(["export", str(out), "--out", str(target)]) == 2
    assert f"dytact export: error: {target}: output exists already, not overwriting" in capsys.readouterr().err
    assert target.read_bytes() == before
    assert cli.main(["export", str(out), "--out", str(target), "--overwrite"]) == 0
    with np.load(target) as f:
        assert "stamps_ns" in f.files
    assert cli.main(["export", str(out), "--out", str(target), "--overwrite"]) == 0  # an npz export, too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.npz"]


def _capture_and_fit(folder):
    """A folder as a user keeps one: a capture and a fit of it."""
    from test_bag_support import make_capture_dir

    make_capture_dir(folder)
    (folder / "fit").mkdir()
    np.savez(folder / "fit" / "contacts.npz", version=np.array(2))
    (folder / "fit" / "summary.json").write_text("{}")
    return folder


@pytest.mark.parametrize("victim", ["folder", "other file", "other npz"])
def test_export_overwrite_replaces_only_an_earlier_export(tmp_path, contact_bag, monkeypatch, capsys, victim):
    from dytact_nodes import cli
    from folder_hash import tree_hash

    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_nodes.cli.pipeline"])
    _, out = contact_bag
    target = tmp_path / "ow"
    if victim == "folder":
        _capture_and_fit(target)
        said = "is a folder, and this output is a file"
    else:
        if victim == "other file":
            target.write_bytes(b"notes, not an export")
        else:
            with open(target, "wb") as f:
                np.savez(f, weights=np.ones(3))
        said = "is not an npz, HDF5 or Parquet export (contacts schema)"
    before = tree_hash(tmp_path)
    assert cli.main(["export", str(out), "--out", str(target), "--overwrite"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"dytact export: error: {target}: {said}; --overwrite replaces only an earlier output of the same "
        "command: remove it or choose another output"]
    assert tree_hash(tmp_path) == before and [p.name for p in tmp_path.iterdir()] == ["ow"]
