"""The output bag's /tf_static: the cameras' extrinsics and the display transform world -> hand_canonical."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_nodes.bag.capture import INIT_CLOUD, camera_topics
from dytact_nodes.bag.mcap import BagReader, is_latched
from dytact_nodes.msg.convert import pointcloud_from_msg
from dytact_nodes.msg.definitions import TF_MESSAGE
from dytact_nodes.msg.frames import CANONICAL_DISPLAY_OFFSET, TF_STATIC
from dytact_nodes.msg.outputs import CANONICAL, CONTACT_ACCUMULATED, WORLD


@pytest.fixture(scope="module")
def bags(processed_bag):
    return processed_bag("tf", seed=5, window=5)


def _extrinsics(bag):
    with BagReader(bag) as r:
        cams = sorted(t.split("/")[2] for t in r.topics if t.endswith("/extrinsics"))
        tfs = {m.msg.child_frame_id: m.msg for m in r.decoded([camera_topics(c)["extrinsics"] for c in cams])}
        cloud = next(iter(r.decoded([INIT_CLOUD]))).msg
    points = pointcloud_from_msg(cloud)
    return tfs, np.stack([points[k] for k in "xyz"], axis=1)


def _values(tf):
    t, q = tf.transform.translation, tf.transform.rotation
    return np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w])


def test_output_tf_static_holds_the_cameras_and_the_canonical_hand(bags):
    from mcap_ros2.reader import read_ros2_messages

    bag, out = bags
    cameras, points = _extrinsics(bag)
    with BagReader(out) as r:
        info = r.topics[TF_STATIC]
        assert info.type_name == TF_MESSAGE and info.count == 1
        assert is_latched(TF_STATIC) and "transient_local" in info.qos
        accumulated_frame = next(iter(r.decoded([CONTACT_ACCUMULATED]))).msg.header.frame_id
    (msg,) = [m.ros_msg for m in read_ros2_messages(str(out), topics=[TF_STATIC])]
    got = {tf.child_frame_id: tf for tf in msg.transforms}
    assert all(tf.header.frame_id == WORLD for tf in msg.transforms)
    assert set(got) == set(cameras) | {CANONICAL} and accumulated_frame == CANONICAL
    for frame, tf in cameras.items():
        np.testing.assert_allclose(_values(got[frame]), _values(tf), rtol=0, atol=1e-9)
    display = _values(got[CANONICAL])
    np.testing.assert_allclose(display[:3], points.mean(axis=0) + CANONICAL_DISPLAY_OFFSET, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(display[3:], [0, 0, 0, 1])


def test_rosbags_reads_the_output_tf_static(bags):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag, out = bags
    cameras, _ = _extrinsics(bag)
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        (conn,) = [c for c in reader.connections if c.topic == TF_STATIC]
        (msg,) = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages(connections=[conn])]
    assert [tf.child_frame_id for tf in msg.transforms] == [*cameras, CANONICAL]
