"""The committed sample bag: readable, complete, and what bags/make_sample_bags.py makes."""
from __future__ import annotations

import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest

from dytact_nodes import cli
from dytact_nodes.bag.capture import bag_to_capture_dir, read_capture
from dytact_nodes.bag.mcap import BagReader

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample.mcap"


def test_sample_bag_holds_a_complete_capture():
    with BagReader(SAMPLE) as bag:
        result = read_capture(bag)
        topics = bag.topics
    cap = result.capture
    assert not result.skipped
    assert cap.num_cameras == 8 and cap.num_frames == 16 and sorted(cap.hands) == ["right"]
    assert topics["/capture/cam7/image_raw"].count == 16 and topics["/tf_static"].count == 1
    assert cap.frames[0].masks is not None and len(cap.object_points) > 0
    assert {"gt.npz", "gt/heldout_cameras.json"} <= set(result.gt_files)


def test_bag_info_on_the_sample(monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_nodes.cli.bag"])
    assert cli.main(["bag", "info", str(SAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "Messages:          410" in out and "Type: tf2_msgs/msg/TFMessage" in out


def test_sample_to_capture_folder_has_ground_truth(tmp_path):
    from dytact_core.capture import load_capture

    bag_to_capture_dir(SAMPLE, tmp_path / "c")
    cap = load_capture(tmp_path / "c")
    assert cap.gt is not None and len(cap.gt.heldout_cameras) == 2


def _same_numbers(a, b, rel: float = 1e-12) -> bool:
    """Parsed JSON values equal, numbers up to `rel` (a float's last digits)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_numbers(a[k], b[k], rel) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same_numbers(x, y, rel) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return abs(a - b) <= rel * max(abs(a), abs(b), 1.0)
    return a == b


@pytest.mark.slow
def test_sample_is_what_the_script_makes(tmp_path):
    """Regenerating gives the committed bag: byte for byte on a machine whose floating point
    rounds as the one that made it, and elsewhere the same images and the same ground truth up
    to a float's last digits (the camera framing goes through linear algebra whose rounding
    differs between CPUs). If this fails after a change to dytact_core.synth, rerun
    bags/make_sample_bags.py."""
    spec = importlib.util.spec_from_file_location("make_sample_bags", SAMPLE.parent / "make_sample_bags.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    fresh = mod.make_bag("sample", tmp_path)
    if fresh.read_bytes() == SAMPLE.read_bytes():
        return
    with BagReader(SAMPLE) as a, BagReader(fresh) as b:
        ca, cb = read_capture(a), read_capture(b)
    for fa, fb in zip(ca.capture.frames, cb.capture.frames):
        for x, y in zip(fa.images, fb.images):
            np.testing.assert_array_equal(x, y)
    assert ca.gt_files.keys() == cb.gt_files.keys()
    for name, data in ca.gt_files.items():
        other = cb.gt_files[name]
        if name.endswith(".json"):
            assert _same_numbers(json.loads(data), json.loads(other)), name
        elif name.endswith(".npz"):
            with np.load(io.BytesIO(data)) as x, np.load(io.BytesIO(other)) as y:
                assert set(x.files) == set(y.files), name
                for key in x.files:
                    if x[key].dtype.kind == "f":
                        np.testing.assert_allclose(x[key], y[key], rtol=1e-9, atol=1e-12, err_msg=f"{name}:{key}")
                    else:
                        np.testing.assert_array_equal(x[key], y[key], err_msg=f"{name}:{key}")
        else:
            assert data == other, name
