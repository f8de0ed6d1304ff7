"""QoS profiles of the DyTact topic contract (bags/README.md).

Every topic is reliable and keep_last. Latched topics (camera extrinsics,
the object cloud, the accumulated contact map, ``/tf_static``) are
transient_local with depth 1, so a late subscriber still gets the last
message; the rest are volatile. Subscribers of latched topics must ask for
transient_local too, or DDS does not hand them the stored message.

``depth`` of the volatile profiles is a buffer, not part of the contract:
nodes that replay or fit a bag use a deep queue so that bursts of images
are not overwritten before the executor takes them.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .bag import is_latched

STREAM_DEPTH = 100  # per topic: several frames of images at any camera count
END_OF_STREAM = "/dytact/end_of_stream"
FIT_END_OF_STREAM = "/dytact/fit/end_of_stream"
CONTACT_END_OF_STREAM = "/dytact/contact/end_of_stream"
END_TOPICS = (END_OF_STREAM, FIT_END_OF_STREAM, CONTACT_END_OF_STREAM)


def stream_qos(depth: int = STREAM_DEPTH) -> QoSProfile:
    """Reliable, volatile, keep_last(depth): per-frame topics."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos() -> QoSProfile:
    """Reliable, transient_local, keep_last(1): topics whose last message late subscribers get."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def topic_qos(topic: str, depth: int = STREAM_DEPTH) -> QoSProfile:
    """The contract's profile for ``topic``.

    End-of-stream signals are latched as well: a node that comes up after
    the signal was sent still learns that the stream is over.
    """
    if topic.endswith("/contact/accumulated"):
        # Latched and per frame: a deep history lets a recorder receive every map,
        # while a late subscriber asking for depth 1 still gets the newest.
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if is_latched(topic) or topic in END_TOPICS:
        return latched_qos()
    return stream_qos(depth)
