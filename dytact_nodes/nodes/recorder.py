"""The recorder node: chosen topics to a bag, readable whatever happens to the process.

Messages are received as CDR bytes and written in canonical form (exact
size, zeroed padding, as :meth:`dytact_nodes.bag.mcap.BagWriter.write` does) at log time = the message's header
stamp (the capture time; ``stamp`` parameter ``receive`` uses the arrival
time instead). A latched message without a header (the settings on
``/dytact/fit/config`` and ``/dytact/contact/config``, which arrive before
any frame) waits for the first stamped message and is logged at its stamp,
the capture's start: at its arrival time, the bag would span the capture
plus the months since it was made. Other messages without a header are
logged at their arrival time. Every ``flush_period`` seconds the chunk in progress is
closed and pushed to the file, so if the process is killed (even SIGKILL)
the bag holds everything up to the last flush and
:class:`~dytact_nodes.bag.mcap.BagReader` reads it by rebuilding the index from
a linear scan; a clean stop writes the summary as usual.

Parameters: ``out`` (the bag to write; must not exist), ``topics`` (default:
the DyTact outputs, :data:`dytact_nodes.msg.outputs.OUTPUT_TOPICS`; the config
topics are also written as metadata records), ``types``
(``pkg/msg/Type`` per topic for topics outside the contract; default: looked
up in the ROS graph), ``flush_period``, ``stamp`` (header|receive),
``stop_on_end`` (finish when ``/dytact/contact/end_of_stream`` has arrived,
the last frame is recorded and ``settle`` seconds passed without a message),
``tf_static`` (also write ``/tf_static`` when the bag is closed: the camera
frames from the ``/capture/<cam>/extrinsics`` the recorder hears and the
display transform world -> hand_canonical, :mod:`dytact_nodes.msg.frames`;
tf2_msgs need not be installed, the recorder writes the CDR itself; a
recorder killed before it closes the bag leaves it without ``/tf_static``).

Once every topic is subscribed and each subscription has matched a
publisher, the node says on ``/dytact/ready`` that it is ready
(:mod:`dytact_nodes.nodes.ready`). Finishing at the end of stream with no
message, or without the last frame (``end_grace`` ran out), is an ERROR
and exit 1; the bag is closed and readable either way. With ``stop_on_end``,
a recorder stopped before the end of stream (Ctrl-C, SIGTERM, ``dytact
replay`` interrupted) marks its bag as incomplete with the metadata record
``dytact_interrupted`` (:data:`INTERRUPTED_METADATA`: ``reason``,
``messages``, ``last_stamp_ns``).
"""
from __future__ import annotations

import re
import threading
import time
from typing import Any, Sequence

import numpy as np

from ..bag.capture import INIT_CLOUD, natural_key
from ..bag.mcap import BagWriter, is_latched
from ..msg.convert import stamp_to_ns
from ..msg.definitions import TF_MESSAGE, canonical_cdr, message_class
from ..msg.frames import TF_STATIC, earliest_stamp, output_tf_static_cdr
from ..msg.outputs import CONFIG_METADATA, CONTACT_ACCUMULATED, CONTACT_INSTANT, DIAGNOSTICS, OUTPUT_TOPICS, is_progress
from .base import DytactNode, Param, at_least, one_of, positive, run_node
from .qos import CONTACT_END_OF_STREAM, topic_qos

OUTPUT_TYPES = {
    "/dytact/surfels/hand": "sensor_msgs/msg/PointCloud2",
    "/dytact/surfels/object": "sensor_msgs/msg/PointCloud2",
    "/dytact/hand/mesh": "sensor_msgs/msg/PointCloud2",
    "/dytact/object/poses": "geometry_msgs/msg/PoseArray",
    "/hand/left/mano": "sensor_msgs/msg/JointState",
    "/hand/right/mano": "sensor_msgs/msg/JointState",
    "/dytact/contact/instant": "sensor_msgs/msg/PointCloud2",
    "/dytact/contact/accumulated": "sensor_msgs/msg/PointCloud2",
    "/dytact/contact/markers": "visualization_msgs/msg/MarkerArray",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/dytact/fit/config": "std_msgs/msg/String",
    "/dytact/contact/config": "std_msgs/msg/String",
}

PARAMS = (
    Param("out", "", "bag to write (.mcap file, or a folder name for a rosbag2 directory)"),
    Param("topics", [], "topics to record (empty: the DyTact outputs)"),
    Param("types", [], "TOPIC=pkg/msg/Type for topics outside the contract"),
    Param("flush_period", 0.5, "seconds between flushes to the file (> 0)", positive),
    Param("stamp", "header", "log time: header stamp or receive time", one_of("header", "receive")),
    Param("stop_on_end", False, "finish after /dytact/contact/end_of_stream"),
    Param("tf_static", True, "write /tf_static (camera frames from the extrinsics, world -> hand_canonical) "
          "when closing"),
    Param("record_progress", False, "also record the fitting node's dytact/fit/progress statuses on /diagnostics"),
    Param("settle", 0.5, "seconds without a message before finishing at the end of stream", at_least(0.0)),
    Param("end_grace", 5.0, "seconds after the end of stream and the last message to give up waiting for the "
          "last frame",
          at_least(0.0)),
)


INTERRUPTED_METADATA = "dytact_interrupted"  # the metadata record of a bag whose stream was cut short

_EXTRINSICS = re.compile(r"^/capture/([A-Za-z][A-Za-z0-9_]*)/extrinsics$")


def _header_stamp(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    if header is None and getattr(msg, "markers", None):
        header = msg.markers[-1].header
    if header is None:
        return None
    return stamp_to_ns(header.stamp)


class RecorderNode(DytactNode):
    """Topics -> bag. See the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("dytact_recorder", PARAMS, **kwargs)
        from dytact_core.errors import BagError

        out = self.param("out")
        if not out:
            raise BagError("recorder: parameter 'out' is empty; give the bag to write")
        self.topics = list(self.param("topics")) or list(OUTPUT_TOPICS)
        types = dict(OUTPUT_TYPES)
        for item in self.param("types"):
            topic, sep, type_name = item.partition("=")
            if not sep:
                raise BagError(f"recorder: parameter 'types' entry {item!r} is not TOPIC=pkg/msg/Type")
            types[topic] = type_name
        self.types = types
        self.writer = BagWriter(out, chunk_size=1 << 20)
        self.count = 0
        self.last_stamp: dict[str, int] = {}
        self.last_message = time.monotonic()
        self.end_stamp: int | None = None
        self.end_since = 0.0
        self.done = self.finished
        self.stopped_by = ""  # what stopped the recording before the end of stream, for INTERRUPTED_METADATA
        self._ended = False  # the end of stream came (or end_grace ran out): the bag is not cut short
        self._lock = threading.Lock()
        self._first_stamp: int | None = None  # of the first stamped message written
        self._unstamped: list[tuple[str, bytes, int]] = []  # latched, header-less: (topic, CDR, arrival) each
        self._recorded: dict[str, Any] = {}
        self._pending = [t for t in self.topics]
        self._pending_log = time.monotonic()
        if self.param("stop_on_end"):
            from std_msgs.msg import Header

            self.create_subscription(Header, CONTACT_END_OF_STREAM, self._on_end, topic_qos(CONTACT_END_OF_STREAM))
        self._subscribe_known()
        # /tf_static from the inputs: extrinsics by camera name, the object cloud's points (N, 3).
        self._extrinsics: dict[str, Any] = {}
        self._object_points: np.ndarray | None = None
        self._frame_subs: dict[str, Any] = {}
        if self.param("tf_static") and TF_STATIC not in self.topics:
            self._subscribe_frames()
            self.create_timer(1.0, self._subscribe_frames)
        self.create_timer(self.param("flush_period"), self._flush)
        self.create_timer(0.1, self._tick)

    def _subscribe_known(self) -> None:
        graph = {}
        if any(t not in self.types for t in self._pending):
            graph = {name: kinds[0] for name, kinds in self.graph_topics().items() if kinds}
        for topic in list(self._pending):
            type_name = self.types.get(topic) or graph.get(topic)
            if type_name is None:
                continue
            cls = message_class(type_name)
            self.writer.add_topic(topic, type_name, latched=is_latched(topic))
            self._recorded[topic] = self.create_subscription(
                cls, topic, lambda data, t=topic, c=cls: self._on_message(t, c, data), topic_qos(topic), raw=True)
            self._pending.remove(topic)
            self.get_logger().info(f"recording {self.resolved(topic)} ({type_name})")
        if not self._pending and self.announcer is None:
            self.announce_ready(self._recorded,
                                listed=[CONTACT_END_OF_STREAM] if self.param("stop_on_end") else [])

    def _subscribe_frames(self) -> None:
        """Subscribe to the object cloud and to every camera's extrinsics the graph has (latched inputs)."""
        from geometry_msgs.msg import TransformStamped
        from sensor_msgs.msg import PointCloud2

        from .qos import subscription_qos

        if INIT_CLOUD not in self._frame_subs:
            self._frame_subs[INIT_CLOUD] = self.create_subscription(
                PointCloud2, INIT_CLOUD, self._on_init_cloud, subscription_qos(self, INIT_CLOUD))
        for topic in self.graph_topics():
            m = _EXTRINSICS.match(topic)
            if m and topic not in self._frame_subs:
                self._frame_subs[topic] = self.create_subscription(
                    TransformStamped, topic, lambda msg, c=m.group(1): self._on_extrinsics(c, msg),
                    subscription_qos(self, topic))

    def _on_extrinsics(self, camera: str, msg: Any) -> None:
        with self._lock:
            self._extrinsics.setdefault(camera, msg)

    def _on_init_cloud(self, msg: Any) -> None:
        from ..msg.convert import cloud_points, pointcloud_from_msg

        points = cloud_points(pointcloud_from_msg(msg, where=INIT_CLOUD))
        with self._lock:
            if self._object_points is None:
                self._object_points = points

    def _write_tf_static(self) -> None:
        """/tf_static at the earliest extrinsics stamp (the lock is held; nothing when no camera was heard)."""
        if not self._extrinsics or self.writer.closed:
            return
        extrinsics = [self._extrinsics[c] for c in sorted(self._extrinsics, key=natural_key)]
        points = self._object_points if self._object_points is not None else np.zeros((0, 3))
        self.writer.add_topic(TF_STATIC, TF_MESSAGE)
        self.writer.write_raw(TF_STATIC, output_tf_static_cdr(extrinsics, points), earliest_stamp(extrinsics))

    def _on_message(self, topic: str, cls: type, data: bytes) -> None:
        from rclpy.serialization import deserialize_message

        msg = deserialize_message(data, cls)
        if topic == DIAGNOSTICS and not self.param("record_progress") and is_progress(msg):
            return  # fit progress is for watching, not part of the result (and its timing varies)
        # DDS bytes may be over-long with uninitialized padding; store the canonical CDR (as BagWriter.write).
        data = canonical_cdr(msg, data)
        by_header = self.param("stamp") == "header"
        stamp = _header_stamp(msg) if by_header else None
        with self._lock:
            if self.writer.closed:
                return
            if topic in CONFIG_METADATA:  # the settings also as a metadata record, where export looks
                self.writer.add_metadata(CONFIG_METADATA[topic], {"json": str(msg.data)})
            self.last_message = time.monotonic()
            if stamp is None and by_header and is_latched(topic):
                if self._first_stamp is None:  # no capture stamp yet: it waits for the first one
                    self._unstamped.append((topic, data, time.time_ns()))
                    return
                stamp = self._first_stamp
            elif stamp is None:
                stamp = time.time_ns()
            elif self._first_stamp is None:
                self._first_stamp = stamp
                self._write_unstamped(stamp)
            self._write(topic, data, stamp)

    def _write(self, topic: str, data: bytes, stamp: int) -> None:
        """One message to the bag (the lock is held)."""
        self.writer.write_raw(topic, data, stamp)
        self.count += 1
        self.last_stamp[topic] = max(stamp, self.last_stamp.get(topic, 0))

    def _write_unstamped(self, stamp: int | None) -> None:
        """The latched header-less messages held so far, at `stamp` (None: their arrival times; the lock is
        held)."""
        for topic, data, arrival in self._unstamped:
            self._write(topic, data, arrival if stamp is None else stamp)
        self._unstamped = []

    def _on_end(self, msg: Any) -> None:
        self.end_stamp = stamp_to_ns(msg.stamp)
        self.end_since = time.monotonic()

    def _flush(self) -> None:
        with self._lock:
            self.writer.flush()

    def _tick(self) -> None:
        if self._pending:
            self._subscribe_known()
            now = time.monotonic()
            if self._pending and now - self._pending_log >= 5.0:
                self._pending_log = now
                self.get_logger().info(f"not recording yet (no type known; give it in 'types' or start its "
                                       f"publisher): {', '.join(self._pending)}")
        if self.end_stamp is None or self.finished.is_set():
            return
        now = time.monotonic()
        frame_topics = [t for t in (CONTACT_INSTANT, CONTACT_ACCUMULATED) if t in self._recorded]
        have_last = all(self.last_stamp.get(t, -1) >= self.end_stamp for t in frame_topics)
        quiet = now - max(self.last_message, self.end_since) >= self.param("settle")
        if (have_last and quiet) or now - max(self.last_message, self.end_since) > self.param("end_grace"):
            self._ended = True
            self.close()
            done = f"recorded {self.count} messages to {self.writer.path}"
            if not self.count:
                self.fail(done + ": nothing arrived")
            elif not have_last:
                missing = [t for t in frame_topics if self.last_stamp.get(t, -1) < self.end_stamp]
                self.fail(done + f", but not the last frame ({self.end_stamp} ns) on {', '.join(missing)} "
                          f"within end_grace ({self.param('end_grace'):g} s)")
            else:
                self.get_logger().info(done)
                self.finished.set()

    def close(self) -> None:
        with self._lock:
            if not self.writer.closed:
                self._write_unstamped(None)  # no stamped message came: their arrival time is all there is
                if self.param("stop_on_end") and not self._ended:
                    self.writer.add_metadata(INTERRUPTED_METADATA, {
                        "reason": f"stopped before the end of stream ({self.stopped_by or 'the node was stopped'})",
                        "messages": str(self.count),
                        "last_stamp_ns": str(max(self.last_stamp.values(), default=0))})
            self._write_tf_static()
            self.writer.close()


def main(argv: Sequence[str] | None = None) -> int:
    def add(p):
        p.add_argument("--out", help="bag to write (or -p out:=...)")
        p.add_argument("--topics", nargs="+")
        p.add_argument("--stop-on-end", action="store_true", default=None)

    def overrides(a):
        given = {"out": a.out, "topics": a.topics, "stop_on_end": a.stop_on_end}
        return {k: v for k, v in given.items() if v is not None}

    return run_node(RecorderNode, argv, "Record topics to a DyTact bag.", add, overrides, params=PARAMS)
