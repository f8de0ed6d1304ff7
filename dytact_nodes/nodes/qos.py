"""QoS profiles of the DyTact topic contract (bags/README.md).

Every topic is reliable and keep_last. Per-sequence topics (camera
calibration and extrinsics, the object cloud) and the accumulated contact
map, ``/tf_static``, the end-of-stream signals and the readiness topic are
published transient_local ("latched"), so a subscriber that comes up late
still gets the last message; the per-frame topics are volatile.

``camera_info`` is stored per frame in a bag (volatile, as ``ros2 bag
record`` sees a camera driver publish it), but it is calibration: the
player publishes it latched, and the fitting node takes the first one of
each camera (see :func:`subscription_qos` for how it subscribes so that it
also matches a volatile camera driver or ``ros2 bag play``).

Reliability of the inputs: camera drivers mostly publish with the
sensor-data profile (best effort, volatile), which a reliable subscription
does not match. The fitting node's ``reliability`` parameter chooses, per
input topic (:func:`with_reliability`): ``auto`` (the default) subscribes
best effort where a publisher offers only that, reliable where every one
offers reliable; ``best_effort`` matches any publisher but gets no repair of
a lost message from a reliable one either; ``reliable`` (what ``dytact
replay`` uses) loses nothing and matches only reliable publishers.

``depth`` of the volatile profiles is a buffer, not part of the contract:
nodes that replay or fit a bag use a deep queue so that bursts of images
are not overwritten before the executor takes them.
"""
from __future__ import annotations

from typing import Any

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..bag.mcap import is_latched

STREAM_DEPTH = 100  # per topic: several frames of images at any camera count
END_OF_STREAM = "/dytact/end_of_stream"
FIT_END_OF_STREAM = "/dytact/fit/end_of_stream"
CONTACT_END_OF_STREAM = "/dytact/contact/end_of_stream"
END_TOPICS = (END_OF_STREAM, FIT_END_OF_STREAM, CONTACT_END_OF_STREAM)
SEQUENCE = "/dytact/sequence"  # std_msgs/Header, latched: frame_id the id of the sequence being fitted
READY = "/dytact/ready"  # std_msgs/String, one latched message per node (dytact_nodes.nodes.ready)
CALIBRATION_SUFFIX = "/camera_info"  # per-sequence on the wire, per frame in a bag


def stream_qos(depth: int = STREAM_DEPTH) -> QoSProfile:
    """Reliable, volatile, keep_last(depth): per-frame topics."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable, transient_local, keep_last(depth): topics whose last message late subscribers get."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def latched_on_wire(topic: str) -> bool:
    """Whether DyTact nodes publish `topic` transient_local (the bag's latched topics, calibration,
    the end-of-stream signals and readiness)."""
    return is_latched(topic) or topic.endswith(CALIBRATION_SUFFIX) or topic in END_TOPICS or topic in (READY, SEQUENCE)


def topic_qos(topic: str, depth: int = STREAM_DEPTH) -> QoSProfile:
    """The contract's profile for ``topic``.

    End-of-stream signals are latched as well: a node that comes up after
    the signal was sent still learns that the stream is over.
    """
    if topic.endswith(("/contact/accumulated", CALIBRATION_SUFFIX)):
        # Latched and per frame: a deep history lets a recorder receive every message,
        # while a late subscriber still gets the newest.
        return latched_qos(depth)
    if latched_on_wire(topic):
        return latched_qos()
    return stream_qos(depth)


def subscription_qos(node: Any, topic: str, depth: int = STREAM_DEPTH) -> QoSProfile:
    """The profile to subscribe to a per-sequence `topic` with, given the publishers the graph has now.

    Transient_local (late joiners get the stored message) when every
    publisher offers it, which the DyTact player does; volatile when one
    does not (a camera driver, ``ros2 bag play`` of a bag that stores
    ``camera_info`` volatile): a transient_local subscription would not
    match such a publisher at all, and since those repeat the message
    with every frame a volatile one loses nothing.
    """
    offered = [info.qos_profile.durability for info in node.get_publishers_info_by_topic(node.resolved(topic))]
    if offered and all(d == DurabilityPolicy.TRANSIENT_LOCAL for d in offered):
        return topic_qos(topic, depth) if latched_on_wire(topic) else latched_qos(depth)
    if offered or not latched_on_wire(topic):
        return stream_qos(depth)
    return topic_qos(topic, depth)


RELIABILITY_MODES = ("auto", "reliable", "best_effort")


def with_reliability(node: Any, topic: str, profile: QoSProfile, mode: str) -> QoSProfile:
    """`profile` with the reliability `mode` (:data:`RELIABILITY_MODES`) gives for `topic`'s publishers now.

    ``auto``: best effort when some publisher of `topic` offers only best
    effort (a camera driver's sensor-data profile), so that it matches;
    reliable otherwise, so nothing a reliable publisher sends is lost. A
    best-effort subscription matches a reliable publisher too, but a
    message lost on the way is then not sent again."""
    if mode == "auto":
        offered = [i.qos_profile.reliability for i in node.get_publishers_info_by_topic(node.resolved(topic))]
        best = any(r == ReliabilityPolicy.BEST_EFFORT for r in offered)
    else:
        best = mode == "best_effort"
    if not best:
        return profile
    return QoSProfile(history=profile.history, depth=profile.depth, reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=profile.durability)


def reliability_name(profile: QoSProfile) -> str:
    return "best effort" if profile.reliability == ReliabilityPolicy.BEST_EFFORT else "reliable"
