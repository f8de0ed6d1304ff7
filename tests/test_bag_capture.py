"""Capture folder <-> bag: lossless round trip, the CLI, and every way a bag can break the contract."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dytact_core.capture import load_capture
from dytact_core.errors import BagError
from dytact_nodes import cli
from dytact_nodes.bag.capture import bag_to_capture_dir, capture_dir_to_bag, read_capture
from dytact_nodes.bag.mcap import BagReader, BagWriter
from dytact_nodes.msg.convert import image_to_msg

from test_bag_support import files_of, make_capture_dir


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("src")
    src = make_capture_dir(root)
    bag = capture_dir_to_bag(src, root / "capture.mcap", chunk_size=20_000)
    return src, bag


def assert_same_capture(a, b):
    assert a.camera_names == b.camera_names and a.meta == b.meta
    for ca, cb in zip(a.cameras, b.cameras):
        assert ca.to_dict() == cb.to_dict()
    assert list(a.stamps_ns) == list(b.stamps_ns)
    for fa, fb in zip(a.frames, b.frames):
        for x, y in zip(fa.images + (fa.masks or []), fb.images + (fb.masks or [])):
            np.testing.assert_array_equal(x, y)
    assert sorted(a.hands) == sorted(b.hands)
    for side in a.hands:
        for k in ("global_orient", "hand_pose", "betas", "transl"):
            x, y = getattr(a.hands[side], k), getattr(b.hands[side], k)
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.object_points, b.object_points)
    np.testing.assert_array_equal(a.object_colors, b.object_colors)


@pytest.mark.parametrize("layout", ["file", "directory"])
def test_round_trip_is_lossless(tmp_path, layout):
    src = make_capture_dir(tmp_path, T=4, C=3, seed=5, sides=("left", "right"))
    out = tmp_path / ("bag.mcap" if layout == "file" else "bagdir")
    bag = capture_dir_to_bag(src, out, chunk_size=10_000)
    result = bag_to_capture_dir(bag, tmp_path / "back")
    assert not result.skipped
    a, b = load_capture(src), load_capture(tmp_path / "back")
    assert_same_capture(a, b)
    assert b.gt is not None
    np.testing.assert_array_equal(a.gt.hand_vertices["left"], b.gt.hand_vertices["left"])
    np.testing.assert_array_equal(a.gt.heldout_images[2][0], b.gt.heldout_images[2][0])
    # and file for file, byte for byte
    assert files_of(src) == files_of(tmp_path / "back")


def test_round_trip_without_masks_or_gt(tmp_path):
    src = make_capture_dir(tmp_path, masks=False, gt=False)
    bag = capture_dir_to_bag(src, tmp_path / "b.mcap", tf_static=False)
    with BagReader(bag) as reader:
        assert "/tf_static" not in reader.topics and "/capture/cam0/mask" not in reader.topics
        assert reader.attachments() == {}
    bag_to_capture_dir(bag, tmp_path / "back")
    assert files_of(src) == files_of(tmp_path / "back")


def test_bag_follows_the_topic_contract(source):
    _, bag = source
    with BagReader(bag) as reader:
        topics = reader.topics
        assert topics["/capture/cam0/image_raw"].count == 3 and topics["/capture/cam1/mask"].count == 3
        assert topics["/capture/cam0/extrinsics"].count == 1 and topics["/object/init_cloud"].count == 1
        assert "transient_local" in topics["/capture/cam1/extrinsics"].qos
        for m in reader.decoded(["/capture/cam0/camera_info", "/capture/cam0/image_raw"]):
            assert m.msg.header.frame_id == "cam0_optical_frame"
            assert m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec == m.log_time_ns
        (tf,) = list(reader.decoded(["/capture/cam0/extrinsics"]))
        assert tf.msg.header.frame_id == "world" and tf.msg.child_frame_id == "cam0_optical_frame"
        assert set(reader.attachments()) >= {"gt.npz", "gt/heldout_cameras.json"}


def test_other_readers_see_the_capture(source):
    from mcap_ros2.reader import read_ros2_messages

    _, bag = source
    masks = [m.ros_msg for m in read_ros2_messages(str(bag), topics=["/capture/cam1/mask"])]
    assert len(masks) == 3 and masks[0].encoding == "mono8"
    img = np.frombuffer(bytes(masks[0].data), np.uint8)
    assert set(np.unique(img)) <= {0, 255}


# -- broken bags ---------------------------------------------------------------------

def rewrite(src: Path, dst: Path, edit, metadata=None, register_all: bool = False,
            attachments: dict[str, bytes] | None = None) -> Path:
    """Copy a bag message by message; edit(topic, msg, stamp) returns [(topic, msg, stamp)] (msg may be raw bytes).

    ``metadata`` replaces the copied metadata records; ``register_all`` keeps topics whose messages were dropped;
    ``attachments`` are added after the copied ones.
    """
    with BagReader(src) as reader, BagWriter(dst) as writer:
        types = {t: i.type_name for t, i in reader.topics.items()}
        if register_all:
            for topic, type_name in types.items():
                if topic != "/tf_static":
                    writer.add_topic(topic, type_name)
        for m in reader.messages():
            try:
                msg = reader.decode(m)
            except BagError:
                msg = bytes(m.data)
            for topic, new, stamp in edit(m.topic, msg, m.log_time_ns):
                if isinstance(new, bytes):
                    if topic not in types:
                        continue
                    from dytact_nodes.msg.definitions import TF_MESSAGE, message_definition

                    d = message_definition(TF_MESSAGE)
                    writer.add_topic(topic, types[topic], definition=(d.text, d.type_hash))
                    writer.write_raw(topic, new, stamp)
                else:
                    writer.write(topic, new, stamp)
        records = reader.metadata() if metadata is None else metadata
        for name, meta in records.items():
            if name != "rosbag2":
                writer.add_metadata(name, meta)
        for name, data in {**reader.attachments(), **(attachments or {})}.items():
            writer.attach(name, data)
    return dst


def keep(topic, msg, stamp):
    return [(topic, msg, stamp)]


def test_rewrite_without_edits_still_round_trips(tmp_path, source):
    src, bag = source
    copy = rewrite(bag, tmp_path / "copy.mcap", keep)
    bag_to_capture_dir(copy, tmp_path / "back")
    assert files_of(src) == files_of(tmp_path / "back")


def test_wrong_image_encoding(tmp_path, source):
    def edit(topic, msg, stamp):
        if topic == "/capture/cam1/image_raw":
            msg.encoding = "rgba8"
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"topic '/capture/cam1/image_raw'.*field 'encoding' is 'rgba8'"):
        bag_to_capture_dir(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_mono_image_on_a_colour_topic(tmp_path, source):
    def edit(topic, msg, stamp):
        if topic == "/capture/cam0/image_raw":
            msg = image_to_msg(np.zeros((msg.height, msg.width), np.uint8), stamp, msg.header.frame_id, "mono8")
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"cam0/image_raw' at \d+ ns: field 'encoding' is 'mono8', "
                                       r"expected one of \['rgb8', 'bgr8'\]"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_bgr8_images_are_accepted(tmp_path, source):
    src, bag = source

    def edit(topic, msg, stamp):
        if topic.endswith("/image_raw"):
            from dytact_nodes.msg.convert import image_from_msg

            msg = image_to_msg(np.array(image_from_msg(msg)), stamp, msg.header.frame_id, "bgr8", step=msg.step + 3)
        return [(topic, msg, stamp)]

    bag_to_capture_dir(rewrite(bag, tmp_path / "bgr.mcap", edit), tmp_path / "back")
    assert_same_capture(load_capture(src), load_capture(tmp_path / "back"))


def test_image_size_disagrees_with_camera_info(tmp_path, source):
    def edit(topic, msg, stamp):
        if topic == "/capture/cam0/image_raw":
            msg = image_to_msg(np.zeros((msg.height, msg.width - 2, 3), np.uint8), stamp, msg.header.frame_id)
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"'/capture/cam0/image_raw' at \d+ ns has size 22x16, camera_info says 24x16"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_camera_without_camera_info(tmp_path, source):
    bad = rewrite(source[1], tmp_path / "bad.mcap",
                  lambda t, m, s: [] if t == "/capture/cam1/camera_info" else [(t, m, s)])
    with pytest.raises(BagError, match=r"camera 'cam1' has '/capture/cam1/image_raw' but no "
                                       r"'/capture/cam1/camera_info' topic"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_camera_without_extrinsics(tmp_path, source):
    bad = rewrite(source[1], tmp_path / "bad.mcap",
                  lambda t, m, s: [] if t == "/capture/cam0/extrinsics" else [(t, m, s)])
    with pytest.raises(BagError, match=r"no '/capture/cam0/extrinsics' topic"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_extrinsics_topic_without_a_message(tmp_path, source):
    bad = rewrite(source[1], tmp_path / "bad.mcap",
                  lambda t, m, s: [] if t == "/capture/cam1/extrinsics" else [(t, m, s)], register_all=True)
    with pytest.raises(BagError, match=r"topic '/capture/cam1/extrinsics' has no message"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_capture_record_that_is_not_json(tmp_path, source):
    bad = rewrite(source[1], tmp_path / "bad.mcap", keep, metadata={"dytact/capture": {"meta": "{oops"}})
    with pytest.raises(BagError, match=r"metadata 'dytact/capture' field '\w+': not valid JSON"):
        bag_to_capture_dir(bad, tmp_path / "out")


@pytest.mark.parametrize("name", ["gt/../../../escaped.sh", "gt//escaped.sh", "gt/heldout\\..\\escaped.sh",
                                  "gt/./escaped.sh", "gt/"])
def test_attachment_names_that_would_leave_the_output_are_refused(tmp_path, source, name):
    bag = rewrite(source[1], tmp_path / "evil.mcap", keep, attachments={name: b"#!/bin/sh\n"})
    with pytest.raises(BagError, match=rf"evil.mcap: attachment: field 'name' is {re.escape(repr(name))}, "
                                       r"expected a relative path"):
        bag_to_capture_dir(bag, tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.mcap"]


def test_attachment_that_is_both_file_and_folder(tmp_path, source):
    bag = rewrite(source[1], tmp_path / "clash.mcap", keep, attachments={"gt/x": b"1", "gt/x/y": b"2"})
    with pytest.raises(BagError, match=r"clash.mcap: attachment 'gt/x/y' is both a file and a folder"):
        bag_to_capture_dir(bag, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_camera_name_from_a_topic_must_be_a_plain_name(tmp_path, source):
    def edit(topic, msg, stamp):
        return [(topic.replace("/capture/cam1/", "/capture/../"), msg, stamp)]

    bag = rewrite(source[1], tmp_path / "dots.mcap", edit)
    with pytest.raises(BagError, match=r"dots.mcap: topic '/capture/\.\./image_raw': field 'camera name' is "
                                       r"'\.\.', expected a plain name"):
        bag_to_capture_dir(bag, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_camera_names_must_be_topic_tokens(tmp_path):
    from dataclasses import replace

    from dytact_nodes.bag.capture import write_capture
    from test_bag_support import make_capture

    cap = make_capture(gt=False)
    cap.cameras[1] = replace(cap.cameras[1], name="cam 1")
    with BagWriter(tmp_path / "x.mcap") as w, pytest.raises(BagError, match=r"camera name 'cam 1' is not a valid"):
        write_capture(w, cap)


def _drop_name(name):
    def edit(topic, msg, stamp):
        if topic == "/hand/right/mano" and stamp == first_stamp(msg):
            keep_idx = [i for i, n in enumerate(msg.name) if n != name]
            msg.name = [msg.name[i] for i in keep_idx]
            msg.position = [msg.position[i] for i in keep_idx]
        return [(topic, msg, stamp)]

    return edit


def first_stamp(msg):
    from test_bag_support import STAMP0

    return STAMP0 if msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == STAMP0 else -1


def test_joint_state_with_missing_name(tmp_path, source):
    bad = rewrite(source[1], tmp_path / "bad.mcap", _drop_name("thumb3_rz"))
    with pytest.raises(BagError, match=r"topic '/hand/right/mano' at \d+ ns: field 'name' is missing \['thumb3_rz'\]"):
        bag_to_capture_dir(bad, tmp_path / "out")
    # Skipping drops that frame (and its synchronized partners), counted; the ground truth then no longer fits.
    with BagReader(bad) as reader:
        result = read_capture(reader, skip_bad=True)
    assert result.capture.num_frames == 2
    assert result.skipped["bad_message"] == 1 and result.skipped["unsynchronized_unmatched"] == 6
    with pytest.raises(BagError, match="attached ground truth does not fit"):
        bag_to_capture_dir(bad, tmp_path / "out2", skip_bad=True)


def test_joint_state_with_extra_name(tmp_path, source):
    def edit(topic, msg, stamp):
        if topic == "/hand/right/mano":
            msg.name = list(msg.name) + ["pinky4_rx"]
            msg.position = list(msg.position) + [0.0]
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"unexpected \['pinky4_rx'\]"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_nan_in_joint_state(tmp_path, source):
    def edit(topic, msg, stamp):
        if topic == "/hand/right/mano":
            pos = list(msg.position)
            pos[3] = math.nan
            msg.position = pos
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"'position' of 'index1_rx' is nan"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_nan_in_camera_info(tmp_path, source):
    def edit(topic, msg, stamp):
        if topic == "/capture/cam0/camera_info":
            k = list(msg.k)
            k[2] = math.nan
            msg.k = k
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"'/capture/cam0/camera_info'.*field 'k' has non-finite values"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_calibration_that_changes_over_time(tmp_path, source):
    from test_bag_support import STAMP0

    def edit(topic, msg, stamp):
        if topic == "/capture/cam1/camera_info" and stamp > STAMP0:
            k = list(msg.k)
            k[0] *= 1.01
            msg.k = k
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"'/capture/cam1/camera_info' at \d+ ns changes field 'k'"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_nan_in_init_cloud(tmp_path, source):
    from dytact_nodes.msg.convert import pointcloud_from_msg, pointcloud_to_msg

    def edit(topic, msg, stamp):
        if topic == "/object/init_cloud":
            pts = pointcloud_from_msg(msg).copy()
            pts["x"][3] = np.nan
            msg = pointcloud_to_msg(pts, stamp, "world")
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"do not form a valid capture.*field 'points' has a non-finite value nan"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_missing_image_drops_that_frame_with_a_count(tmp_path, source):
    from test_bag_support import STAMP0

    src, bag = source
    bad = rewrite(bag, tmp_path / "bad.mcap",
                  lambda t, m, s: [] if (t == "/capture/cam1/image_raw" and s == STAMP0) else [(t, m, s)])
    with BagReader(bad) as reader:
        result = read_capture(reader)
    assert result.capture.num_frames == 2
    assert list(result.capture.stamps_ns) == list(load_capture(src).stamps_ns[1:])
    assert result.skipped == {"unsynchronized_unmatched": 6}


def test_approximate_matching_of_jittered_stamps(tmp_path, source):
    src, bag = source
    jitter = {"/capture/cam1/image_raw": 700, "/hand/right/mano": -400}

    def edit(topic, msg, stamp):
        if topic in jitter and hasattr(msg, "header"):
            ns = stamp + jitter[topic]
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
            return [(topic, msg, ns)]
        return [(topic, msg, stamp)]

    bad = rewrite(bag, tmp_path / "jit.mcap", edit)
    with BagReader(bad) as reader:
        with pytest.raises(BagError, match="no complete frame"):
            read_capture(reader)
        result = read_capture(reader, epsilon_ns=2_000)
    assert result.capture.num_frames == 3
    # the pivot of each set is its earliest member
    assert list(result.capture.stamps_ns) == [s - 400 for s in load_capture(src).stamps_ns]


def test_no_cameras_or_hands_or_cloud(tmp_path, source):
    bag = source[1]
    cases = [
        (lambda t: "/capture/" in t, r"no /capture/<cam>/image_raw topics"),
        (lambda t: t.startswith("/hand/"), r"no /hand/<side>/mano topics"),
        (lambda t: t == "/object/init_cloud", r"'/object/init_cloud' has no message"),
    ]
    for k, (drop, match) in enumerate(cases):
        bad = rewrite(bag, tmp_path / f"bad{k}.mcap", lambda t, m, s, drop=drop: [] if drop(t) else [(t, m, s)])
        with pytest.raises(BagError, match=match):
            bag_to_capture_dir(bad, tmp_path / f"out{k}")


def test_unknown_topics_are_ignored(tmp_path, source):
    from std_msgs.msg import String

    src, bag = source
    def add_chatter(topic, msg, stamp):
        extra = [("/chatter", String(data="hi"), stamp)] if topic == "/hand/right/mano" else []
        return [(topic, msg, stamp)] + extra

    bad = rewrite(bag, tmp_path / "extra.mcap", add_chatter)
    bag_to_capture_dir(bad, tmp_path / "back")
    assert files_of(src) == files_of(tmp_path / "back")


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.6, 0.9])
def test_truncated_capture_bag_recovers_a_prefix_or_says_why(tmp_path, source, fraction):
    src, bag = source
    data = bag.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    try:
        result = bag_to_capture_dir(cut, tmp_path / "out")
    except BagError as exc:
        assert "cut.mcap" in str(exc)
        return
    assert result.skipped["no_summary"] == 1
    stamps = list(load_capture(src).stamps_ns)
    assert list(result.capture.stamps_ns) == stamps[:result.capture.num_frames]


# -- CLI --------------------------------------------------------------------------------

@pytest.fixture
def dytact(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_nodes.cli.bag"])
    return cli.main


def test_cli_round_trip_and_info(tmp_path, dytact, capsys):
    src = make_capture_dir(tmp_path)
    assert dytact(["bag", "from-capture", str(src), str(tmp_path / "c.mcap")]) == 0
    assert dytact(["bag", "to-capture", str(tmp_path / "c.mcap"), str(tmp_path / "back")]) == 0
    assert files_of(src) == files_of(tmp_path / "back")
    capsys.readouterr()
    assert dytact(["bag", "info", str(tmp_path / "c.mcap")]) == 0
    out = capsys.readouterr().out
    assert "Messages:          25" in out
    assert "Topic: /capture/cam0/image_raw" in out and "Type: sensor_msgs/msg/Image | Count: 3" in out
    assert "reliable, transient_local, keep_last 1" in out and "Duration:          0.066666666s" in out
    assert "Attachments:       5" in out


def test_cli_errors_are_one_line(tmp_path, dytact, capsys):
    assert dytact(["bag", "info", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dytact bag: error: ") and "no such bag" in err and "Traceback" not in err
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    assert dytact(["bag", "to-capture", str(tmp_path / "junk.mcap"), str(tmp_path / "o")]) == 2
    assert "bad magic" in capsys.readouterr().err
    assert dytact(["bag", "from-capture", str(tmp_path / "nothing"), str(tmp_path / "x.mcap")]) == 2
    assert "capture folder does not exist" in capsys.readouterr().err
    assert dytact(["bag", "to-capture", "--epsilon-ms", "-1", "a", "b"]) == 2
    assert "--epsilon-ms -1.0 must be >= 0" in capsys.readouterr().err
    assert dytact(["bag", "from-capture", "--chunk-size", "0", "a", "b"]) == 2
    assert "--chunk-size 0 must be positive" in capsys.readouterr().err


def test_info_on_a_damaged_bag_reports_the_damage(tmp_path, source, dytact, capsys):
    data = source[1].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:int(len(data) * 0.7)])
    assert dytact(["bag", "info", str(tmp_path / "cut.mcap")]) == 0
    out = capsys.readouterr().out
    assert "Damage (skipped):  no_summary 1" in out


def test_metadata_record_is_json(source):
    with BagReader(source[1]) as reader:
        record = reader.metadata()["dytact/capture"]
    assert json.loads(record["camera_names"]) == ["cam0", "cam1"]
    assert json.loads(record["mano_dtypes"])["right"]["betas"] == "float32"


@pytest.mark.parametrize("field, value, match", [
    ("camera_names", '"cam0"', "field 'camera_names' has the wrong form"),
    ("cameras", "[1, 2]", "field 'cameras' has the wrong form"),
    ("mano_dtypes", '{"right": {"betas": "int8"}}', r"'mano_dtypes' has 'int8' for right betas"),
    ("meta", "[]", "field 'meta' has the wrong form"),
])
def test_capture_record_with_wrong_fields(tmp_path, source, field, value, match):
    with BagReader(source[1]) as reader:
        record = reader.metadata()["dytact/capture"]
    record[field] = value
    bad = rewrite(source[1], tmp_path / "bad.mcap", keep, metadata={"dytact/capture": record})
    with pytest.raises(BagError, match=match):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_exact_calibration_record_that_is_not_a_camera(tmp_path, source):
    with BagReader(source[1]) as reader:
        record = reader.metadata()["dytact/capture"]
    cams = json.loads(record["cameras"])
    del cams[0]["height"]
    record["cameras"] = json.dumps(cams)
    bad = rewrite(source[1], tmp_path / "bad.mcap", keep, metadata={"dytact/capture": record})
    with pytest.raises(BagError, match=r"camera entry is missing field\(s\) \['height'\]"):
        bag_to_capture_dir(bad, tmp_path / "out")


_FUZZ: dict[str, bytes] = {}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=6),
       skip_bad=st.booleans())
def test_fuzzed_capture_bags_give_bag_errors_only(tmp_path, edits, skip_bad):
    if "bag" not in _FUZZ:
        src = make_capture_dir(tmp_path / "fuzz_src", size=(8, 6))
        # Uncompressed, so that edits land in message payloads rather than only breaking zstd frames.
        _FUZZ["bag"] = capture_dir_to_bag(src, tmp_path / "fuzz.mcap", compression="none",
                                          chunk_size=2000).read_bytes()
    data = bytearray(_FUZZ["bag"])
    for where, value in edits:
        data[min(int(where * len(data)), len(data) - 1)] = value
    path = tmp_path / "f.mcap"
    path.write_bytes(bytes(data))
    try:
        with BagReader(path) as reader:
            read_capture(reader, skip_bad=skip_bad)
    except BagError:
        pass


def test_contract_topic_with_the_wrong_type(tmp_path, source):
    from sensor_msgs.msg import CompressedImage

    def edit(topic, msg, stamp):
        if topic == "/capture/cam0/image_raw":
            msg = CompressedImage(header=msg.header, format="jpeg", data=b"\xff\xd8")
        return [(topic, msg, stamp)]

    bad = rewrite(source[1], tmp_path / "bad.mcap", edit)
    with pytest.raises(BagError, match=r"topic '/capture/cam0/image_raw' has type 'sensor_msgs/msg/CompressedImage', "
                                       r"expected 'sensor_msgs/msg/Image'"):
        bag_to_capture_dir(bad, tmp_path / "out")


def test_conversion_is_deterministic(tmp_path, source):
    src, bag = source
    # Same file name: it is recorded inside the bag.
    again = capture_dir_to_bag(src, tmp_path / bag.name, chunk_size=20_000)
    assert again.read_bytes() == bag.read_bytes()
