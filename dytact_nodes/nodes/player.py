"""The player node: a bag's messages to topics, at the bag's pace.

Messages go out as the stored CDR bytes (no decoding), in log-time order,
spaced by their log times divided by ``rate``. Latched topics (extrinsics,
the object cloud; see :mod:`dytact_nodes.nodes.qos`) are published
transient_local. Parameters:

``bag``                  the bag to play (required)
``rate``                 playback speed factor (> 0; 1 = real time)
``loop``                 start again at the end
``start_offset``         seconds of the bag to skip (>= 0)
``topics``               only these topics (default: every topic whose type is installed)
``best_effort``          publish these topics best effort (volatile), as a camera driver with the
                         sensor-data profile does (default: every topic as the contract says, reliable)
``clock``                publish ``/clock`` (rosgraph_msgs/Clock) with each message's log time
``wait_for_nodes``       before playing, wait until each of these nodes (by name) has said on
                         ``/dytact/ready`` that it is ready, and every publisher has matched the
                         subscriptions those nodes announced (:mod:`dytact_nodes.nodes.ready`)
``ready_timeout``        seconds to wait for that (0: no limit); then an error that names
                         what is missing, and exit 1 without playing
``wait_for_subscribers`` before playing, also wait until every per-frame topic has this many subscribers
``subscribers``          ``TOPIC=N`` entries: a different count for some topics
``end_of_stream``        after the last message, once every subscriber has acknowledged
                         everything, publish ``/dytact/end_of_stream`` (std_msgs/Header,
                         stamp = the last log time, latched)
``ack_timeout``          seconds to wait, after the last message, until every subscriber has
                         acknowledged every message (an error and exit 1 if not)

Calibration (``camera_info``) is published latched like the other
per-sequence topics (:mod:`dytact_nodes.nodes.qos`). The player exits only when
its subscribers have everything: a latched message dies with its
publisher. Playing 0 messages is an error (exit 1).

``/tf_static`` (tf2_msgs/TFMessage) has no Python class in the wheels, so it
is skipped with a log line. Playing runs in a worker thread so the executor
stays free.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Sequence

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from ..bag.mcap import BagReader, is_latched
from ..msg.definitions import TF_MESSAGE, message_class
from ..msg.outputs import end_of_stream_msg
from .base import DytactNode, Param, at_least, positive, run_node
from .qos import END_OF_STREAM, topic_qos

PARAMS = (
    Param("bag", "", "bag to play (.mcap file or rosbag2 folder)"),
    Param("rate", 1.0, "playback speed factor (> 0)", positive),
    Param("loop", False, "start again at the end"),
    Param("start_offset", 0.0, "seconds of the bag to skip", at_least(0.0)),
    Param("topics", [], "topics to play (empty: all)"),
    Param("best_effort", [], "topics to publish best effort, as a camera driver with the sensor-data profile does"),
    Param("clock", False, "publish /clock"),
    Param("wait_for_subscribers", 0, "wait until every per-frame topic has this many subscribers", at_least(0)),
    Param("subscribers", [], "TOPIC=N: wait for N subscribers on TOPIC (overrides wait_for_subscribers)"),
    Param("end_of_stream", True, "publish /dytact/end_of_stream after the last message"),
    Param("wait_for_nodes", [], "node names that must say they are ready on /dytact/ready before playing"),
    Param("ready_timeout", 120.0, "seconds to wait for wait_for_nodes (0: no limit)", at_least(0.0)),
    Param("ack_timeout", 60.0, "seconds to wait for subscribers to acknowledge everything at the end",
          positive),
)


class PlayerNode(DytactNode):
    """Bag -> topics. See the module docstring for the parameters."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("dytact_player", PARAMS, **kwargs)
        from dytact_core.errors import BagError

        bag = self.param("bag")
        if not bag:
            raise BagError("player: parameter 'bag' is empty; give the bag to play")
        self.reader = BagReader(bag)
        wanted = set(self.param("topics")) or set(self.reader.topics)
        unknown = sorted(wanted - set(self.reader.topics))
        if unknown:
            raise BagError(f"{bag}: topic(s) {unknown} are not in the bag (has {sorted(self.reader.topics)})")
        self.publishers_: dict[str, Any] = {}
        best_effort = set(self.param("best_effort"))
        if best_effort - wanted:
            raise BagError(f"player: parameter 'best_effort' names topic(s) {sorted(best_effort - wanted)} that are "
                           "not played")
        for topic in sorted(wanted):
            info = self.reader.topics[topic]
            try:
                cls = message_class(info.type_name)
            except BagError:
                if info.type_name == TF_MESSAGE:  # expected with the pip wheels: say so without alarm
                    self.get_logger().info(f"not playing {topic!r}: this ROS install has no tf2_msgs (the pip "
                                           "wheels ship none); the camera frames are on /capture/<cam>/extrinsics")
                else:
                    self.get_logger().warning(f"skipping {topic!r}: no Python class for {info.type_name!r}")
                continue
            qos = topic_qos(topic)
            if topic in best_effort:
                qos = QoSProfile(history=qos.history, depth=qos.depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                                 durability=DurabilityPolicy.VOLATILE)
            self.publishers_[topic] = self.create_publisher(cls, topic, qos)
        self.clock_pub = None
        if self.param("clock"):
            from rosgraph_msgs.msg import Clock

            self.clock_pub = self.create_publisher(Clock, "/clock", 10)
        self.end_pub = None
        if self.param("end_of_stream"):
            from std_msgs.msg import Header

            self.end_pub = self.create_publisher(Header, END_OF_STREAM, topic_qos(END_OF_STREAM))
        self.published = 0
        self._want = self._wanted_subscribers()
        from .ready import ReadyWatcher

        self.ready = ReadyWatcher(self)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, name="dytact_player", daemon=True)
        self._thread.start()

    def _wanted_subscribers(self) -> dict[str, int]:
        from dytact_core.errors import BagError

        want = {t: self.param("wait_for_subscribers") for t in self.publishers_ if not is_latched(t)}
        for item in self.param("subscribers"):
            topic, sep, count = item.partition("=")
            if not sep or not count.isdigit():
                raise BagError(f"player: parameter 'subscribers' entry {item!r} is not TOPIC=N")
            if topic in want:
                want[topic] = int(count)
        return {t: n for t, n in want.items() if n}

    def _all_publishers(self) -> dict[str, Any]:
        pubs = dict(self.publishers_)
        if self.end_pub is not None:
            pubs[END_OF_STREAM] = self.end_pub
        return pubs

    def _wait_until_ready(self) -> bool:
        """Wait for the nodes of `wait_for_nodes` and the subscriber counts; False when stopped or timed out."""
        from .qos import READY

        want, nodes = self._want, list(self.param("wait_for_nodes"))
        timeout = float(self.param("ready_timeout"))
        start = last_log = time.monotonic()
        while not self._stop.is_set():
            missing = self.ready.missing(nodes)
            short = [] if missing else self.ready.unmatched(self._all_publishers(), nodes)
            short += [f"{self.resolved(t)} ({self.publishers_[t].get_subscription_count()} of {n} subscriptions)"
                      for t, n in want.items() if self.publishers_[t].get_subscription_count() < n]
            if not missing and not short:
                if nodes:
                    self.get_logger().info(f"{', '.join(nodes)} ready after {time.monotonic() - start:.1f} s: playing")
                return True
            waiting = ([f"node(s) {', '.join(missing)} to say ready on {self.resolved(READY)}"] if missing else []) + \
                      ([f"subscriptions on {', '.join(short)}"] if short else [])
            now = time.monotonic()
            if timeout and now - start > timeout:
                hint = (" (not running, in another ROS_DOMAIN_ID, or still waiting for its own inputs: see its "
                        "log)") if missing else ""
                self.fail(f"player: not ready after {timeout:g} s (ready_timeout): still waiting for "
                          f"{'; '.join(waiting)}{hint}; nothing was played")
                return False
            if now - last_log > 2.0:
                self.get_logger().info(f"waiting for {'; '.join(waiting)}")
                last_log = now
            self._stop.wait(0.05)
        return False

    def _play(self) -> None:
        from rosgraph_msgs.msg import Clock

        from ..msg.convert import set_stamp

        if not self._wait_until_ready():
            return
        rate = float(self.param("rate"))
        start, _ = self.reader.time_range()
        first = start + int(self.param("start_offset") * 1e9)
        last = 0
        while not self._stop.is_set():
            t0, bag_t0 = time.monotonic(), None
            for m in self.reader.messages(list(self.publishers_)):
                if m.log_time_ns < first and not is_latched(m.topic):
                    continue
                if bag_t0 is None:
                    bag_t0 = max(m.log_time_ns, first)
                delay = (max(m.log_time_ns, first) - bag_t0) / 1e9 / rate - (time.monotonic() - t0)
                if delay > 0 and self._stop.wait(delay):
                    return
                if self._stop.is_set():
                    return
                if self.clock_pub is not None:
                    clock = Clock()
                    set_stamp(clock.clock, m.log_time_ns)
                    self.clock_pub.publish(clock)
                self.publishers_[m.topic].publish(bytes(m.data))
                self.published += 1
                last = max(last, m.log_time_ns)
            if not self.param("loop"):
                break
        if self._stop.is_set():
            return
        # The end signal goes out once everything before it has arrived: it must not overtake a repair.
        timeout = float(self.param("ack_timeout"))
        late = self.wait_acked(self.publishers_, timeout)
        if self.end_pub is not None:
            self.end_pub.publish(end_of_stream_msg(last, "player"))
            late += self.wait_acked({END_OF_STREAM: self.end_pub}, timeout)
        if late:
            self.fail(f"player: after {self.param('ack_timeout'):g} s (ack_timeout) the subscribers of "
                      f"{', '.join(late)} have not acknowledged every message; they may miss some")
        elif not self.published:
            self.fail(f"player: played 0 messages of {self.param('bag')} (start_offset past the end?)")
        else:
            self.get_logger().info(f"played {self.published} messages, every one acknowledged")
            self.finished.set()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.reader.close()


def main(argv: Sequence[str] | None = None) -> int:
    def add(p):
        p.add_argument("bag", nargs="?", help="bag to play (or -p bag:=...)")
        p.add_argument("--rate", type=float)
        p.add_argument("--loop", action="store_true", default=None)
        p.add_argument("--start-offset", type=float)
        p.add_argument("--topics", nargs="+")
        p.add_argument("--clock", action="store_true", default=None)

    def overrides(a):
        given = {"bag": a.bag, "rate": a.rate, "loop": a.loop, "start_offset": a.start_offset, "topics": a.topics,
                 "clock": a.clock}
        return {k: v for k, v in given.items() if v is not None}

    return run_node(PlayerNode, argv, "Play a DyTact bag to ROS 2 topics.", add, overrides, params=PARAMS)
