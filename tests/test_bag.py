"""Bag writer and reader: round trips over every layout, interop with rosbags and mcap_ros2, damage, fuzz."""
from __future__ import annotations

import random
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message

from dytact_core.errors import BagError, ConfigError
from dytact_nodes import cli
from dytact_nodes.bag.mcap import BagReader, BagWriter, is_latched, qos_profile, qos_yaml, recover_bag
from dytact_nodes.msg.convert import (
    camera_to_msgs,
    image_from_msg,
    image_to_msg,
    mano_to_joint_state,
    tf_message_cdr,
)
from dytact_nodes.msg.definitions import TF_MESSAGE, canonical_cdr, message_definition

from dytact_core.cameras import dome_rig

IMG = "/capture/cam0/image_raw"
MANO = "/hand/right/mano"
EXTR = "/capture/cam0/extrinsics"


def sample_messages(n: int = 12, size: tuple[int, int] = (8, 6), seed: int = 0):
    """(topic, msg, stamp) in stamp order: images, joint states and one latched transform."""
    rng = np.random.default_rng(seed)
    cam = dome_rig(1, 0.5, width=size[0], height=size[1])[0]
    out = [(EXTR, camera_to_msgs(cam, 1000)[1], 1000)]
    for k in range(n):
        stamp = 1000 + k * 10_000_000
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        out.append((IMG, image_to_msg(img, stamp, "cam0_optical_frame"), stamp))
        p = rng.normal(size=61)
        out.append((MANO, mano_to_joint_state(p[:3], p[3:48], p[51:], p[48:51], stamp + 5), stamp + 5))
    return out


def same(data, msg) -> bool:
    """Payload is msg's canonical CDR (trimmed, zero padding) and decodes back to msg."""
    return (bytes(data) == canonical_cdr(msg, serialize_message(msg))
            and deserialize_message(bytes(data), type(msg)) == msg)


def write_bag(path: Path, messages, **kwargs) -> Path:
    with BagWriter(path, **kwargs) as w:
        for topic, msg, stamp in messages:
            w.write(topic, msg, stamp)
    return w.dir_path or w.path


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("chunk_size", [256, 1 << 20])
@pytest.mark.parametrize("suffix", [".mcap", ""])
def test_round_trip_every_layout(tmp_path, compression, chunk_size, suffix):
    msgs = sample_messages()
    path = write_bag(tmp_path / f"bag{suffix}", msgs, compression=compression, chunk_size=chunk_size)
    assert path.is_dir() == (suffix == "")
    with BagReader(path) as bag:
        got = list(bag.messages())
        assert [(m.topic, m.log_time_ns) for m in got] == [(t, s) for t, _, s in msgs]
        assert all(same(m.data, want) for m, (_, want, _) in zip(got, msgs))
        topics = bag.topics
        assert topics[IMG].count == 12 and topics[MANO].count == 12 and topics[EXTR].count == 1
        assert topics[IMG].type_name == "sensor_msgs/msg/Image"
        assert topics[IMG].type_hash == message_definition("sensor_msgs/msg/Image").type_hash
        assert yaml.safe_load(topics[EXTR].qos)[0]["durability"] == "transient_local"
        assert yaml.safe_load(topics[IMG].qos)[0]["durability"] == "volatile"
        assert bag.time_range() == (1000, msgs[-1][2])
        assert not bag.skipped
    if suffix == "":
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["version"] == 9 and info["storage_identifier"] == "mcap"
        assert info["message_count"] == len(msgs) and info["relative_file_paths"] == ["bag_0.mcap"]
        counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
        assert counts == {EXTR: 1, IMG: 12, MANO: 12}


def test_out_of_order_writes_come_back_in_time_order(tmp_path):
    msgs = sample_messages(20)
    shuffled = list(msgs)
    random.Random(1).shuffle(shuffled)
    path = write_bag(tmp_path / "b.mcap", shuffled, chunk_size=512)
    with BagReader(path) as bag:
        got = [(m.topic, m.log_time_ns) for m in bag.messages()]
    want = [(t, s) for t, _, s in msgs]
    assert [s for _, s in got] == sorted(s for _, s in want)
    assert sorted(got) == sorted(want)


def test_topic_filter_and_decode(tmp_path):
    msgs = sample_messages(5)
    path = write_bag(tmp_path / "b.mcap", msgs, chunk_size=300)
    with BagReader(path) as bag:
        decoded = list(bag.decoded([MANO]))
        assert [d.topic for d in decoded] == [MANO] * 5
        for d, (_, want, _) in zip(decoded, [m for m in msgs if m[0] == MANO]):
            assert list(d.msg.position) == list(want.position)
        assert [m.topic for m in bag.messages(IMG)] == [IMG] * 5


def test_schema_text_is_the_full_definition(tmp_path):
    path = write_bag(tmp_path / "b.mcap", sample_messages(1))
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        image = schemas["sensor_msgs/msg/Image"]
        assert image.encoding == "ros2msg"
        text = image.data.decode()
        assert "MSG: std_msgs/Header" in text and "MSG: builtin_interfaces/Time" in text
        assert ("=" * 80 + "\nMSG: std_msgs/Header\n") in text
        assert summary.statistics.message_count == 3
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert set(ch.metadata) == {"offered_qos_profiles", "topic_type_hash"}
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        for _, ch, msg in reader.iter_messages():
            assert msg.log_time == msg.publish_time


# -- interoperability ------------------------------------------------------------

def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@pytest.mark.parametrize("suffix", [".mcap", ""])
def test_rosbags_reads_our_bags(tmp_path, suffix):
    from rosbags.highlevel import AnyReader

    msgs = sample_messages(4)
    path = write_bag(tmp_path / f"ours{suffix}", msgs, chunk_size=400)
    with AnyReader([path], default_typestore=_typestore()) as reader:
        got = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert [(t, s) for t, s, _ in got] == [(t, s) for t, _, s in msgs]
    for (_, _, theirs), (topic, ours, _) in zip(got, msgs):
        if topic == IMG:
            img = theirs.data.reshape(theirs.height, theirs.width, 3)
            np.testing.assert_array_equal(img, image_from_msg(ours))
            assert theirs.header.frame_id == "cam0_optical_frame"
        elif topic == MANO:
            assert list(theirs.name) == list(ours.name)
            np.testing.assert_array_equal(theirs.position, np.asarray(ours.position))
        else:
            assert theirs.child_frame_id == ours.child_frame_id
            assert theirs.transform.rotation.w == ours.transform.rotation.w
    assert qos[EXTR][0].durability.name == "TRANSIENT_LOCAL"


def test_mcap_ros2_reads_our_bag(tmp_path):
    from mcap_ros2.reader import read_ros2_messages

    msgs = sample_messages(4)
    path = write_bag(tmp_path / "ours.mcap", msgs, chunk_size=400)
    got = list(read_ros2_messages(str(path)))
    assert [(m.channel.topic, m.log_time_ns) for m in got] == [(t, s) for t, _, s in msgs]
    for m, (topic, ours, _) in zip(got, msgs):
        if topic == IMG:
            assert bytes(m.ros_msg.data) == bytes(ours.data) and m.ros_msg.encoding == "rgb8"
        elif topic == MANO:
            assert list(m.ros_msg.position) == list(ours.position)


def test_tf_static_is_decoded_by_independent_readers(tmp_path):
    from mcap_ros2.reader import read_ros2_messages

    cams = dome_rig(3, 0.5)
    tfs = [camera_to_msgs(c, 7)[1] for c in cams]
    d = message_definition(TF_MESSAGE)
    with BagWriter(tmp_path / "tf.mcap") as w:
        w.add_topic("/tf_static", TF_MESSAGE, definition=(d.text, d.type_hash))
        w.write_raw("/tf_static", tf_message_cdr(tfs), 7)
    (msg,) = list(read_ros2_messages(str(tmp_path / "tf.mcap")))
    theirs = _typestore().deserialize_cdr(tf_message_cdr(tfs), "tf2_msgs/msg/TFMessage")
    assert d.type_hash == _typestore().hash_rihs01("tf2_msgs/msg/TFMessage")
    for decoded in (msg.ros_msg, theirs):
        assert [t.child_frame_id for t in decoded.transforms] == [t.child_frame_id for t in tfs]
        for a, b in zip(decoded.transforms, tfs):
            assert (a.transform.translation.x, a.transform.rotation.z, a.header.frame_id) == (
                b.transform.translation.x, b.transform.rotation.z, b.header.frame_id)
    with BagReader(tmp_path / "tf.mcap") as bag:
        assert bag.topics["/tf_static"].type_name == TF_MESSAGE
        assert is_latched("/tf_static") and "transient_local" in bag.topics["/tf_static"].qos


@pytest.mark.parametrize("compressed", [False, True])
def test_we_read_bags_written_by_rosbags(tmp_path, compressed):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    ts = _typestore()
    Image = ts.types["sensor_msgs/msg/Image"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    JointState = ts.types["sensor_msgs/msg/JointState"]
    rng = np.random.default_rng(0)
    expected = []
    path = tmp_path / "theirs"
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compressed:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        ci = writer.add_connection(IMG, "sensor_msgs/msg/Image", typestore=ts)
        cj = writer.add_connection(MANO, "sensor_msgs/msg/JointState", typestore=ts)
        for k in range(6):
            stamp = 5_000 + k * 1_000
            hdr = Header(stamp=Time(sec=0, nanosec=stamp), frame_id="cam0_optical_frame")
            pix = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
            writer.write(ci, stamp, ts.serialize_cdr(
                Image(header=hdr, height=4, width=5, encoding="rgb8", is_bigendian=0, step=15,
                      data=pix.reshape(-1)), "sensor_msgs/msg/Image"))
            pos = rng.normal(size=3)
            writer.write(cj, stamp + 1, ts.serialize_cdr(
                JointState(header=hdr, name=["a", "b", "c"], position=pos, velocity=np.zeros(0),
                           effort=np.zeros(0)), "sensor_msgs/msg/JointState"))
            expected += [(IMG, stamp, pix), (MANO, stamp + 1, pos)]
    with BagReader(path) as bag:
        got = list(bag.decoded())
        assert bag.topics[IMG].count == 6 and not bag.skipped
    assert [(g.topic, g.log_time_ns) for g in got] == [(t, s) for t, s, _ in expected]
    for g, (topic, _, value) in zip(got, expected):
        if topic == IMG:
            np.testing.assert_array_equal(image_from_msg(g.msg), value)
        else:
            np.testing.assert_array_equal(np.asarray(g.msg.position), value)


# -- streaming ---------------------------------------------------------------------

def _peak_reading(path: Path) -> int:
    tracemalloc.start()
    with BagReader(path) as bag:
        n = sum(len(m.data) for m in bag.messages())
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert n > 0
    return peak


def test_reader_memory_does_not_grow_with_bag_size(tmp_path):
    rng = np.random.default_rng(0)
    img = image_to_msg(rng.integers(0, 256, (100, 100, 3), dtype=np.uint8), 0, "f")  # 30 kB, incompressible
    peaks = []
    for frames in (40, 200):
        path = tmp_path / f"b{frames}.mcap"
        with BagWriter(path, chunk_size=200_000) as w:
            for k in range(frames):
                w.write(IMG, img, k)
        peaks.append(_peak_reading(path))
    # Five times the data; the peak is a few chunks either way (6 MB vs 1.2 MB of messages).
    assert peaks[1] < 1.5 * peaks[0] and peaks[1] < 2_000_000, peaks


# -- damage --------------------------------------------------------------------------

@pytest.fixture
def good_bag(tmp_path):
    msgs = sample_messages(30)
    return write_bag(tmp_path / "good.mcap", msgs, chunk_size=2000), msgs


@pytest.mark.parametrize("fraction", [0.02, 0.2, 0.5, 0.8, 0.95, 0.999])
def test_truncated_bag_recovers_complete_records(tmp_path, good_bag, fraction):
    path, msgs = good_bag
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    with BagReader(cut) as bag:
        got = list(bag.messages())
        assert bag.skipped["no_summary"] == 1
        # A cut inside the summary leaves every message intact: then nothing is truncated.
        assert bag.skipped["truncated"] >= 1 or len(got) == len(msgs)
        # Everything recovered is a prefix of what was written.
        assert all(same(m.data, want) for m, (_, want, _) in zip(got, msgs))
        assert [m.log_time_ns for m in got] == [s for _, _, s in msgs[:len(got)]]
        if fraction > 0.9:
            assert len(got) > 0.8 * len(msgs)
        again = list(bag.messages())  # the reader stays usable
        assert len(again) == len(got)
        counts = {t: info.count for t, info in bag.topics.items()}
        assert counts.get(IMG, 0) == sum(m.topic == IMG for m in got)
    with pytest.raises(BagError, match=r"cut\.mcap: summary unreadable"):
        BagReader(cut, strict=True)


def test_truncated_inside_the_header_is_a_clear_error(tmp_path, good_bag):
    path, _ = good_bag
    cut_in_header = r"cut12\.mcap: damaged or truncated MCAP file \(12 bytes\): it ends 4 bytes into the header"
    for n, match in [(0, "bad magic"), (5, "bad magic"), (12, cut_in_header)]:
        cut = tmp_path / f"cut{n}.mcap"
        cut.write_bytes(path.read_bytes()[:n])
        with pytest.raises(BagError, match=match):
            BagReader(cut)


def _chunk_offsets(path: Path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(c.chunk_start_offset, c.chunk_length) for c in make_reader(f).get_summary().chunk_indexes]


def test_corrupt_chunk_is_skipped_and_counted(tmp_path, good_bag):
    path, msgs = good_bag
    data = bytearray(path.read_bytes())
    chunks = _chunk_offsets(path)
    assert len(chunks) > 3
    start, length = chunks[1]
    data[start + length - 40:start + length - 20] = bytes(20)  # inside the compressed payload
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with BagReader(bad) as bag:
        got = list(bag.messages())
        assert bag.skipped == {"corrupt_chunk": 1}
        assert 0 < len(got) < len(msgs)
        written = {(t, s): m for t, m, s in msgs}
        assert all(same(m.data, written[m.topic, m.log_time_ns]) for m in got)
        assert len(list(bag.messages())) == len(got)
    with BagReader(bad, strict=True) as bag, pytest.raises(BagError, match=r"chunk at offset \d+ is corrupt"):
        list(bag.messages())


def test_unknown_message_type_is_a_counted_skip(tmp_path):
    with BagWriter(tmp_path / "u.mcap") as w:
        w.add_topic("/weird", "fake_msgs/msg/Thing", definition=("int32 a\n", "RIHS01_" + "0" * 64))
        w.write_raw("/weird", b"\x00\x01\x00\x00\x05\x00\x00\x00", 3)
        w.write("/ok", image_to_msg(np.zeros((2, 2), np.uint8), 4, "f", "mono8"), 4)
    with BagReader(tmp_path / "u.mcap") as bag:
        assert [d.topic for d in bag.decoded()] == ["/ok"]
        assert bag.skipped == {"unknown_type": 1}
        weird = next(bag.messages("/weird"))
        with pytest.raises(BagError, match=r"'fake_msgs/msg/Thing' is unknown here"):
            bag.decode(weird)
    with BagReader(tmp_path / "u.mcap", strict=True) as bag, pytest.raises(BagError, match="unknown here"):
        list(bag.decoded())


def test_undecodable_payload_is_a_counted_skip(tmp_path):
    with BagWriter(tmp_path / "p.mcap") as w:
        w.add_topic(MANO, "sensor_msgs/msg/JointState")
        w.write_raw(MANO, b"\x00\x01\x00\x00\xff\xff\xff\x7f", 1)
    with BagReader(tmp_path / "p.mcap") as bag:
        assert list(bag.decoded()) == [] and bag.skipped == {"undecodable": 1}
        with pytest.raises(BagError, match=r"topic '/hand/right/mano' at 1 ns: payload does not deserialize"):
            bag.decode(next(bag.messages()))


@pytest.mark.parametrize("content, match", [
    (b"not a bag at all", "bad magic"),
    (b"\x89MCAP0\r\n\x01\x0c\x00\x00\x00\x00\x00\x00\x00\x04\x00\x00\x00ros1\x00\x00\x00\x00", "profile 'ros1'"),
])
def test_not_a_ros2_mcap(tmp_path, content, match):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(BagError, match=match):
        BagReader(p)


MAGIC = b"\x89MCAP0\r\n"


@pytest.mark.parametrize("content, match", [
    (MAGIC, r"x\.mcap: damaged or truncated MCAP file \(8 bytes\): it ends 0 bytes into the header record"),
    (MAGIC + b"\x01" + b"\xff" * 8 + b"\x04\x00\x00\x00ros2",
     r"x\.mcap: damaged or truncated MCAP file \(25 bytes\): the header record length 18446744073709551615 "
     r"runs past the end of the file \(8 bytes left\)"),
    (MAGIC + b"\x05" + bytes(8), r"damaged .*: the first record has opcode 0x5, not the header's 0x1"),
    (MAGIC + b"\x01\x06" + bytes(7) + b"\xff\xff\x00\x00ro",
     r"damaged .*: the header record of 6 bytes holds no readable profile \(string of 65535 bytes"),
])
def test_damaged_header_is_reported_as_damage(tmp_path, content, match):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(BagError, match=match):
        BagReader(p)


def test_missing_paths(tmp_path):
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "nothing.mcap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="neither metadata.yaml nor .mcap"):
        BagReader(tmp_path / "empty")
    d = tmp_path / "dir"
    d.mkdir()
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  relative_file_paths: [gone_0.mcap]\n")
    with pytest.raises(BagError, match="missing files"):
        BagReader(d)
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n"
                                     "  relative_file_paths: [a.db3]\n")
    with pytest.raises(BagError, match="only 'mcap'"):
        BagReader(d)


def test_writer_errors(tmp_path):
    with pytest.raises(BagError, match="compression 'gzip'"):
        BagWriter(tmp_path / "a.mcap", compression="gzip")
    with BagWriter(tmp_path / "b.mcap") as w:
        w.add_topic(IMG, "sensor_msgs/msg/Image")
        with pytest.raises(BagError, match="already has type 'sensor_msgs/msg/Image'"):
            w.add_topic(IMG, "sensor_msgs/msg/JointState")
        with pytest.raises(BagError, match="was not added"):
            w.write_raw("/nope", b"", 0)
        with pytest.raises(BagError, match=r"stamp -1 ns"):
            w.write_raw(IMG, b"", -1)
        with pytest.raises(BagError, match="non-string entries"):
            w.add_metadata("m", {"a": 1})
    with pytest.raises(BagError, match="bag is closed"):
        w.write_raw(IMG, b"", 0)
    (tmp_path / "d").mkdir()
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "d")
    # A bare file too: a recorder started twice on one `out` never writes into the other's bag.
    (tmp_path / "taken.mcap").write_bytes(b"another writer's bag")
    with pytest.raises(BagError, match=r"taken\.mcap: bag exists already, not overwriting"):
        BagWriter(tmp_path / "taken.mcap")
    assert (tmp_path / "taken.mcap").read_bytes() == b"another writer's bag"


def test_qos_yaml_is_rosbag2_v9():
    text = qos_yaml([qos_profile(True)])
    from rosbags.rosbag2.metadata import parse_qos

    (q,) = parse_qos(text)
    assert q.durability.name == "TRANSIENT_LOCAL" and q.depth == 1 and q.history.name == "KEEP_LAST"
    assert q.deadline.sec == 9223372036


# -- fuzz --------------------------------------------------------------------------------

_FUZZ_SOURCE: dict[str, bytes] = {}


def _fuzz_source(tmp: Path) -> bytes:
    if "bag" not in _FUZZ_SOURCE:
        _FUZZ_SOURCE["bag"] = write_bag(tmp / "fuzz.mcap", sample_messages(6, (4, 3)), chunk_size=300).read_bytes()
    return _FUZZ_SOURCE["bag"]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=6),
       cut=st.one_of(st.none(), st.floats(0, 1)))
def test_fuzzed_bags_give_bag_errors_or_skips_only(tmp_path, edits, cut):
    data = bytearray(_fuzz_source(tmp_path))
    for where, value in edits:
        data[min(int(where * len(data)), len(data) - 1)] = value
    if cut is not None:
        data = data[:int(cut * len(data))]
    p = tmp_path / "f.mcap"
    p.write_bytes(bytes(data))
    try:
        with BagReader(p) as bag:
            list(bag.decoded())
            bag.topics
            bag.attachments()
            bag.metadata()
    except BagError:
        pass


def test_empty_bag_and_topic_without_messages(tmp_path):
    with BagWriter(tmp_path / "empty.mcap"):
        pass
    with BagReader(tmp_path / "empty.mcap") as bag:
        assert bag.topics == {} and list(bag.messages()) == [] and bag.time_range() == (0, 0)
    with BagWriter(tmp_path / "quiet.mcap") as w:
        w.add_topic(IMG, "sensor_msgs/msg/Image")
    with BagReader(tmp_path / "quiet.mcap") as bag:
        assert bag.topics[IMG].count == 0 and list(bag.messages()) == [] and not bag.skipped


def test_closed_reader_says_so(tmp_path, good_bag):
    path, _ = good_bag
    bag = BagReader(path)
    bag.close()
    with pytest.raises(BagError, match="reader is closed"):
        list(bag.messages())


def test_unchunked_mcap_is_read_without_complaint(tmp_path):
    from mcap.writer import Writer

    msgs = sample_messages(3)
    with open(tmp_path / "flat.mcap", "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("sensor_msgs/msg/Image", "ros2msg",
                                message_definition("sensor_msgs/msg/Image").text.encode())
        cid = w.register_channel(IMG, "cdr", sid)
        for topic, msg, stamp in msgs:
            if topic == IMG:
                w.add_message(cid, log_time=stamp, data=serialize_message(msg), publish_time=stamp)
        w.finish()
    with BagReader(tmp_path / "flat.mcap") as bag:
        got = list(bag.decoded())
        assert [g.log_time_ns for g in got] == [s for t, _, s in msgs if t == IMG]
        assert bag.topics[IMG].count == 3 and not bag.skipped


def test_more_refused_inputs(tmp_path, monkeypatch):
    from dytact_nodes.bag import mcap as bag_module

    with pytest.raises(BagError, match="chunk_size 0 must be positive"):
        BagWriter(tmp_path / "a.mcap", chunk_size=0)
    d = tmp_path / "dir"
    d.mkdir()
    (d / "metadata.yaml").write_text("just: [unbalanced\n")
    with pytest.raises(BagError, match="metadata.yaml: not rosbag2 metadata"):
        BagReader(d)
    (d / "metadata.yaml").write_text("a: " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(BagError, match=r"metadata.yaml: not rosbag2 metadata \(nested too deeply to parse\)"):
        BagReader(d)
    path = write_bag(tmp_path / "ok.mcap", sample_messages(1))

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(bag_module, "open", refuse, raising=False)
    with pytest.raises(BagError, match=r"ok\.mcap: cannot open \(Permission denied\)"):
        BagReader(path)


def test_channel_without_schema(tmp_path):
    from mcap.writer import Writer

    with open(tmp_path / "noschema.mcap", "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        cid = w.register_channel("/raw", "cdr", 0)
        w.add_message(cid, log_time=1, data=b"\x00\x01\x00\x00", publish_time=1)
        w.finish()
    with BagReader(tmp_path / "noschema.mcap") as bag:
        (m,) = list(bag.messages())
        assert m.type_name == "" and bytes(m.data) == b"\x00\x01\x00\x00"
        with pytest.raises(BagError, match="topic '/raw' has no schema"):
            bag.decode(m)
        assert list(bag.decoded()) == [] and bag.skipped == {"unknown_type": 1}


# -- recovery ------------------------------------------------------------------------

def _rosbags_messages(path: Path):
    """(topic, log time, payload) of every message, by rosbags."""
    from rosbags.highlevel import AnyReader

    with AnyReader([path], default_typestore=_typestore()) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def _mcap_messages(path: Path):
    """(topic, log time, payload) of every message, by the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in make_reader(f).iter_messages()]


@pytest.mark.parametrize("fraction", [0.1, 0.35, 0.6, 0.9, 0.999])
def test_recovered_truncated_bag_opens_in_other_readers(tmp_path, good_bag, fraction):
    from mcap.reader import make_reader

    path, msgs = good_bag
    data = path.read_bytes()
    cut_at = int(len(data) * fraction)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    complete = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut_at]
    # The lower cuts fall inside a chunk, the higher ones after the data (in the summary).
    assert (len(complete) < len(summary.chunk_indexes)) == (fraction < 0.9)
    # Messages go out in stamp order, so the complete chunks hold exactly those up to the last one's end.
    last = max((c.message_end_time for c in complete), default=-1)
    want = [(t, s, canonical_cdr(m, serialize_message(m))) for t, m, s in msgs if s <= last]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:cut_at])
    result = recover_bag(cut, tmp_path / "fixed.mcap")
    assert result.messages == len(want) and result.skipped["no_summary"] == 1
    # A channel is defined just before its first message: the topics are those of the messages.
    assert result.topics == len({t for t, _, _ in want})
    assert _rosbags_messages(tmp_path / "fixed.mcap") == want
    assert _mcap_messages(tmp_path / "fixed.mcap") == want
    with BagReader(tmp_path / "fixed.mcap", strict=True) as bag:
        assert not bag.skipped and {t: i.count for t, i in bag.topics.items()} == {
            t: sum(w[0] == t for w in want) for t in {w[0] for w in want}}
        assert bag.topics == {} or bag.topics[EXTR].qos == qos_yaml([qos_profile(True)])


def test_recovered_killed_recording_keeps_topics_attachments_and_metadata(tmp_path):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    msgs = sample_messages(6)
    with BagWriter(tmp_path / "rec.mcap", chunk_size=500) as w:
        w.add_topic("/quiet", "sensor_msgs/msg/JointState")
        for topic, msg, stamp in msgs:
            w.write(topic, msg, stamp)
        w.attach("gt/gt.npz", b"ground truth", "application/x-npz", 1000)
        w.add_metadata("dytact/capture", {"camera_names": '["cam0"]'})
        w.flush()
        # What a recorder killed with -9 leaves: everything flushed, no summary, no footer.
        (tmp_path / "killed.mcap").write_bytes((tmp_path / "rec.mcap").read_bytes())
    # The issue: the mcap library refuses it.
    with open(tmp_path / "killed.mcap", "rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())
    result = recover_bag(tmp_path / "killed.mcap", tmp_path / "fixed")  # a rosbag2 directory
    assert (result.messages, result.topics, result.attachments, result.metadata) == (len(msgs), 4, 1, 1)
    want = [(t, s, canonical_cdr(m, serialize_message(m))) for t, m, s in msgs]
    assert _rosbags_messages(tmp_path / "fixed") == want
    assert _mcap_messages(tmp_path / "fixed" / "fixed_0.mcap") == want
    with BagReader(tmp_path / "fixed", strict=True) as bag:
        assert bag.attachments() == {"gt/gt.npz": b"ground truth"}
        assert bag.metadata()["dytact/capture"] == {"camera_names": '["cam0"]'}
        assert bag.topics["/quiet"].count == 0 and bag.topics["/quiet"].type_name == "sensor_msgs/msg/JointState"
        assert bag.metadata()["rosbag2"]["ROS_DISTRO"] == "jazzy"


def test_recover_refuses_existing_output_and_its_input(tmp_path, good_bag):
    path, _ = good_bag
    (tmp_path / "taken.mcap").write_bytes(b"keep me")
    with pytest.raises(ConfigError, match=r"taken\.mcap: output exists already, not overwriting"):
        recover_bag(path, tmp_path / "taken.mcap")
    assert (tmp_path / "taken.mcap").read_bytes() == b"keep me"
    with pytest.raises(ConfigError, match=r"good\.mcap: the output holds .*good\.mcap"):
        recover_bag(path, path, overwrite=True)
    recover_bag(path, tmp_path / "taken.mcap", overwrite=True)
    with BagReader(tmp_path / "taken.mcap") as bag:
        assert len(list(bag.messages())) == len(good_bag[1])


def test_cli_recover(tmp_path, good_bag, monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_nodes.cli.bag"])
    path, msgs = good_bag
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:len(data) // 2])
    assert cli.main(["bag", "recover", str(tmp_path / "cut.mcap"), str(tmp_path / "fixed.mcap")]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"wrote {tmp_path / 'fixed.mcap'}: ") and "on 3 topics, 0 attachments" in out
    assert "damage read past: no_summary 1, truncated" in out
    assert cli.main(["bag", "recover", str(tmp_path / "cut.mcap"), str(tmp_path / "fixed.mcap")]) == 2
    assert "output exists already" in capsys.readouterr().err
    (tmp_path / "magic.mcap").write_bytes(data[:8])
    assert cli.main(["bag", "recover", str(tmp_path / "magic.mcap"), str(tmp_path / "m.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dytact bag: error: ") and "magic.mcap: damaged or truncated MCAP file" in err
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    assert cli.main(["bag", "recover", str(tmp_path / "junk.mcap"), str(tmp_path / "j.mcap")]) == 2
    assert "bad magic" in capsys.readouterr().err
    assert not (tmp_path / "m.mcap").exists() and not (tmp_path / "j.mcap").exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_bag_info_reads_nested_qos_text_as_unparsable():
    from dytact_nodes.cli.bag import _qos_summary

    assert _qos_summary("[" * 100_000 + "]" * 100_000) == "unparsable"
    assert _qos_summary("- {reliability: reliable, durability: volatile, history: keep_last, depth: 10}") == \
        "reliable, volatile, keep_last 10"
