"""`dytact view`: a Rerun recording of a fit or a processed bag, read back with Rerun's own reader."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.capture import load_capture
from dytact_core.export import load_contacts
from dytact_core.viz.heatmap import contact_colors
from dytact_nodes.cli import main

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402


def read_rrd(path):
    """entity -> frame (None: static) -> {column: value}, every row of the recording store."""
    out: dict[str, dict] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names if n != "rerun.controls.RowId"}
        for i in range(batch.num_rows):
            frame = cols["frame"][i] if "frame" in cols else None
            row = out.setdefault(chunk.entity_path, {}).setdefault(frame, {})
            row.update({k: v[i] for k, v in cols.items() if k not in ("frame", "log_time")})
    return out


def unpack_rgb(packed) -> np.ndarray:
    """Rerun's colours (0xRRGGBBAA as uint32) -> (N, 3) uint8."""
    c = np.asarray(packed, dtype=np.uint64)
    return np.stack([(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255], axis=1).astype(np.uint8)


def reference_colour(v: float) -> tuple[int, int, int]:
    """The documented colour map, one value at a time: grey (0.55) up to 0.05, else (1, c, 0) * (0.35 + 0.65 c)."""
    c = min(max(v, 0.0), 1.0)
    if c <= 0.05:
        return (int(0.55 * 255),) * 3
    k = 0.35 + 0.65 * c
    return int(k * 255), int(c * k * 255), 0


def test_contact_colors_follow_the_documented_map():
    values = np.concatenate([np.linspace(-0.2, 1.2, 57), [0.05, 0.0500001, 1.0]])
    np.testing.assert_array_equal(contact_colors(values), [reference_colour(v) for v in values])


@pytest.fixture(scope="module")
def recorded(fit_output, tmp_path_factory):
    capture, fit = fit_output
    out = tmp_path_factory.mktemp("view") / "fit.rrd"
    assert main(["view", str(fit), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def recording(recorded, fit_output):
    capture, fit = fit_output
    return read_rrd(recorded), load_contacts(fit / "contacts.npz"), load_capture(capture)


def test_the_tracked_mesh_is_hidden_by_default(recorded):
    reader = RrdReader(recorded)
    (blueprint,) = reader.blueprints()
    hidden = []
    for chunk in reader.stream(store=blueprint).to_chunks():
        batch = chunk.to_record_batch()
        if "EntityBehavior:visible" in batch.schema.names:
            if batch.column("EntityBehavior:visible").to_pylist() == [[False]]:
                hidden.append(chunk.entity_path.split("/overrides/")[-1])
    assert hidden == ["world/hand/right/tracked/visualizers"]


def test_recording_holds_every_entity_on_the_stamp_timeline(recording):
    rows, contacts, capture = recording
    cams = [c.name for c in capture.cameras]
    assert set(rows) == {
        "/__properties", "/world", "/world/hand/right/corrected", "/world/hand/right/tracked",
        "/world/object/surfels", "/world/object/pose0", "/world/contact/right", "/world/contact/right/normals",
        "/world/truth/right", "/canonical/right/accumulated", "/canonical/right/truth",
        *(f"/world/cameras/{c}" for c in cams), *(f"/world/cameras/{c}/image" for c in cams)}
    stamps = contacts["stamps_ns"]
    T = len(stamps)
    for entity in ("/world/hand/right/corrected", "/world/contact/right", "/canonical/right/accumulated",
                   f"/world/cameras/{cams[0]}/image", "/world/object/pose0"):
        assert sorted(rows[entity]) == list(range(T)), entity
        got = [int(rows[entity][t]["stamp"].value) for t in range(T)]  # pandas Timestamps, in ns
        assert got == [int(s) for s in stamps], entity
    assert list(rows[f"/world/cameras/{cams[0]}"]) == [None]  # the pinhole is static
    np.testing.assert_allclose(rows[f"/world/cameras/{cams[0]}"][None]["Pinhole:image_from_camera"][0],
                               capture.cameras[0].K.T.reshape(-1), rtol=1e-6)  # column-major


def test_mesh_colours_are_the_contact_values_of_contacts_npz(recording):
    rows, contacts, capture = recording
    per_frame = contacts["right/vertex_contact"]
    assert per_frame.max() > 0  # the fit has contact, so the colours say something
    for t, row in rows["/world/hand/right/corrected"].items():
        np.testing.assert_array_equal(row["contact"], per_frame[t])
        np.testing.assert_array_equal(unpack_rgb(row["Mesh3D:vertex_colors"]),
                                      [reference_colour(v) for v in per_frame[t]])
        assert len(row["Mesh3D:triangle_indices"]) == len(contacts["right/faces"])
    # The canonical map runs up to the accumulated map of contacts.npz.
    acc = rows["/canonical/right/accumulated"]
    np.testing.assert_allclose(acc[len(acc) - 1]["contact"], contacts["right/accumulated_vertex"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(acc[0]["contact"], per_frame[0], rtol=0, atol=0)


def test_contact_points_and_truth_are_those_of_the_files(recording):
    rows, contacts, capture = recording
    offsets = contacts["right/contact_offsets"]
    for t, row in rows["/world/contact/right"].items():
        a, b = offsets[t], offsets[t + 1]
        np.testing.assert_array_equal(row["value"], contacts["right/contact_value"][a:b])
        np.testing.assert_array_equal(row["distance"], contacts["right/contact_distance"][a:b])
        np.testing.assert_allclose(np.reshape(row["Points3D:positions"], (-1, 3)),
                                   contacts["right/contact_positions"][a:b], rtol=1e-6, atol=1e-7)  # float32
        normals = rows["/world/contact/right/normals"][t]["Arrows3D:vectors"]
        np.testing.assert_allclose(np.reshape(normals, (-1, 3)), contacts["right/contact_normals"][a:b] * 0.01,
                                   rtol=1e-5, atol=1e-8)
    true_value = capture.gt.contact_value["right"]
    for t, row in rows["/world/truth/right"].items():
        np.testing.assert_array_equal(row["value"], true_value[t][true_value[t] > 0])
    np.testing.assert_allclose(rows["/canonical/right/truth"][None]["contact"], capture.gt.accumulated["right"])


def test_view_of_a_processed_bag_with_its_input(processed_bag, tmp_path):
    bag, out = processed_bag("view", seed=3, window=2)
    rrd = tmp_path / "bag.rrd"
    assert main(["view", str(out), "--input", str(bag), "--out", str(rrd)]) == 0
    rows = read_rrd(rrd)
    from dytact_nodes.bag.export import bag_arrays

    arrays = bag_arrays(out)
    for t, row in rows["/world/hand/right/corrected"].items():
        np.testing.assert_array_equal(row["contact"], arrays["right/vertex_contact"][t])
        np.testing.assert_array_equal(unpack_rgb(row["Mesh3D:vertex_colors"]),
                                      contact_colors(arrays["right/vertex_contact"][t]))
    assert {"/world/hand/right/tracked", "/world/truth/right", "/world/object/surfels", "/world/cameras/cam0/image",
            "/world/object/pose0"} <= set(rows)
    assert sorted(rows["/world/hand/right/tracked"]) == list(range(len(arrays["stamps_ns"])))


def test_view_errors_are_one_line(fit_output, tmp_path, capsys, monkeypatch):
    capture, fit = fit_output
    assert main(["view", str(capture), "--out", str(tmp_path / "a.rrd")]) == 2
    err = capsys.readouterr().err
    assert "not a `dytact fit` output folder (contacts.npz is missing)" in err and len(err.splitlines()) == 1
    (tmp_path / "taken.rrd").write_text("someone's notes")
    assert main(["view", str(fit), "--out", str(tmp_path / "taken.rrd"), "--overwrite"]) == 2
    assert "is not a Rerun recording" in capsys.readouterr().err
    assert (tmp_path / "taken.rrd").read_text() == "someone's notes"
    monkeypatch.setitem(__import__("sys").modules, "rerun", None)  # rerun-sdk not installed
    assert main(["view", str(fit), "--out", str(tmp_path / "b.rrd")]) == 2
    err = capsys.readouterr().err
    assert "needs rerun-sdk" in err and "dytact[viz]" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "b.rrd").exists()


def test_view_finds_a_moved_capture_only_when_told(fit_output, tmp_path, capsys):
    import json
    import shutil

    capture, fit = fit_output
    moved = tmp_path / "fit"
    shutil.copytree(fit, moved)
    summary = json.loads((moved / "summary.json").read_text())
    summary["capture"] = "capture_that_moved"
    (moved / "summary.json").write_text(json.dumps(summary))
    assert main(["view", str(moved), "--out", str(tmp_path / "a.rrd")]) == 2
    err = capsys.readouterr().err
    assert "field 'capture' is 'capture_that_moved', not a capture folder here; pass --capture" in err
    assert main(["view", str(moved), "--capture", str(capture), "--out", str(tmp_path / "a.rrd")]) == 0
    shutil.copytree(capture, tmp_path / "capture_that_moved")  # beside the fit folder: found there
    assert main(["view", str(moved), "--out", str(tmp_path / "b.rrd")]) == 0


def test_spawn_and_serve_open_the_written_recording(fit_output, tmp_path, capsys, monkeypatch):
    import dytact_nodes.cli.view as view

    _, fit = fit_output
    started = []
    monkeypatch.setattr(view.subprocess, "Popen", lambda cmd, **kw: started.append(("spawn", cmd)))
    monkeypatch.setattr(view.subprocess, "call", lambda cmd, **kw: started.append(("serve", cmd)) or 0)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(fit), "--out", str(tmp_path / "a.rrd"), "--spawn"]) == 2
    assert "no display" in capsys.readouterr().err and not (tmp_path / "a.rrd").exists() and not started
    monkeypatch.setenv("DISPLAY", ":0")
    assert main(["view", str(fit), "--out", str(tmp_path / "a.rrd"), "--spawn"]) == 0
    assert main(["view", str(fit), "--out", str(tmp_path / "b.rrd"), "--serve"]) == 0
    assert [(how, cmd[1:]) for how, cmd in started] == [
        ("spawn", ["-m", "rerun", str(tmp_path / "a.rrd")]),
        ("serve", ["-m", "rerun", "--serve-web", str(tmp_path / "b.rrd")])]
    assert all(RrdReader(tmp_path / n).recordings() for n in ("a.rrd", "b.rrd"))


def test_a_contacts_file_without_per_frame_maps_shows_the_final_map(fit_output, tmp_path):
    from dytact_core.viz.recording import fit_view_data, write_recording

    _, fit = fit_output
    data = fit_view_data(fit)
    data.contacts = {k: v for k, v in data.contacts.items() if k != "right/vertex_contact"}  # an older fit's file
    rows = read_rrd(write_recording(data, tmp_path / "old.rrd"))
    assert all("contact" not in row for row in rows["/world/hand/right/corrected"].values())  # no made-up values
    assert list(rows["/canonical/right/accumulated"]) == [None]  # static: the final map
    np.testing.assert_array_equal(rows["/canonical/right/accumulated"][None]["contact"],
                                  data.contacts["right/accumulated_vertex"])
