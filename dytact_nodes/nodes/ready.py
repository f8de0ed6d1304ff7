"""The start-up handshake: a node says when it can take the stream, a producer waits for it.

Why: DDS matches the two ends of a connection separately. A publisher can
count a subscription while the subscriber has not discovered the publisher
yet; what the publisher sends then is lost for a volatile subscriber, and a
latched message is lost too if its publisher exits before the subscriber
has matched it. Counting subscribers (``wait_for_subscribers``) is not
enough, so every downstream node says itself when it is ready.

The readiness topic ``/dytact/ready`` (``std_msgs/String``, reliable,
transient_local, one message per node) carries JSON::

    {"node": "dytact_fit", "topics": ["/capture/cam0/image_raw", ...]}

``node`` is the node's name, ``topics`` every topic it subscribes to. A
node publishes it once, when each of its data subscriptions has matched at
least one publisher (:class:`ReadyAnnouncer`); it is latched, so a player
that starts later still gets it.

A producer (:class:`ReadyWatcher`) starts sending when every node it waits
for has said ready and each of its publishers has matched as many
subscriptions as those nodes list its topic: then both ends of every
connection know each other and reliable delivery holds from the first
message. The player waits this way for the nodes in ``wait_for_nodes``
(with ``ready_timeout``); the fitting and contact nodes wait, bounded, for
the readers of their outputs before their first message.
"""
from __future__ import annotations

import json
import threading
import time
from typing import Any, Iterable, Mapping, Sequence

from dytact_core.errors import DytactError
from dytact_core.jsonio import loads_json

from .qos import READY, latched_qos


def ready_message(node: str, topics: Iterable[str]) -> Any:
    from std_msgs.msg import String

    return String(data=json.dumps({"node": node, "topics": sorted(set(topics))}))


def parse_ready(data: str) -> tuple[str, frozenset[str]] | None:
    """(node, topics) of a readiness message, or None when it is not one."""
    try:
        value = loads_json(data, "readiness message")
    except (TypeError, DytactError):
        return None
    if not isinstance(value, dict) or not isinstance(value.get("node"), str) or not value["node"]:
        return None
    topics = value.get("topics", [])
    if not isinstance(topics, list) or not all(isinstance(t, str) for t in topics):
        return None
    return value["node"], frozenset(topics)


class ReadyAnnouncer:
    """Publish the node's readiness once every subscription in `required` has matched a publisher.

    `listed` are further topics the node subscribes to (control signals)
    that go into the message without being required: a node fitting a
    live rig has no end-of-stream publisher, and is ready all the same.
    Call :meth:`poll` periodically (the node's timer); it returns True once
    the message is out.
    """

    def __init__(self, node: Any, required: Mapping[str, Any], listed: Sequence[str] = (),
                 log_period: float = 5.0) -> None:
        from std_msgs.msg import String

        self.node = node
        self.required = dict(required)
        self.topics = sorted(set(self.required) | set(listed))
        self.log_period = log_period
        self.done = False
        self._since = time.monotonic()
        self._last_log = self._since
        self._pub = node.create_publisher(String, READY, latched_qos())

    def unmatched(self) -> list[str]:
        return [t for t, sub in self.required.items() if sub.get_publisher_count() < 1]

    def poll(self) -> bool:
        if self.done:
            return True
        short = self.unmatched()
        now = time.monotonic()
        if short:
            if now - self._last_log >= self.log_period:
                self._last_log = now
                self.node.get_logger().info(
                    f"not ready after {now - self._since:.0f} s: no matching publisher on "
                    f"{', '.join(self.node.resolved(t) for t in short)} "
                    "(a publisher there with incompatible QoS does not count)")
            return False
        self._pub.publish(ready_message(self.node.get_name(), self.topics))
        self.done = True
        self.node.get_logger().info(f"ready: {len(self.required)} input topic(s) matched, said so on "
                                   f"{self.node.resolved(READY)}")
        return True


class ReadyWatcher:
    """The readiness messages a node has heard, and what its publishers still wait for."""

    def __init__(self, node: Any) -> None:
        from std_msgs.msg import String

        self.node = node
        self.nodes: dict[str, frozenset[str]] = {}
        self._lock = threading.Lock()
        # Every node keeps its own latched message: a deep reader queue takes them all at once.
        node.create_subscription(String, READY, self._on_ready, latched_qos(depth=100))

    def _on_ready(self, msg: Any) -> None:
        parsed = parse_ready(msg.data)
        if parsed is None:
            self.node.get_logger().warning(f"ignoring a malformed message on {self.node.resolved(READY)}: "
                                           f"{msg.data[:200]!r}")
            return
        with self._lock:
            self.nodes[parsed[0]] = parsed[1]

    def missing(self, names: Iterable[str]) -> list[str]:
        """The nodes of `names` that have not said ready."""
        with self._lock:
            return [n for n in names if n not in self.nodes]

    def unmatched(self, publishers: Mapping[str, Any], names: Iterable[str] | None = None) -> list[str]:
        """``"TOPIC (k of n subscriptions)"`` for each publisher that has matched fewer subscriptions than
        the ready nodes (of `names`; None: all heard) subscribe to its topic."""
        with self._lock:
            ready = [t for n, t in self.nodes.items() if names is None or n in set(names)]
        out = []
        for topic, pub in publishers.items():
            need = sum(topic in topics for topics in ready)
            have = pub.get_subscription_count()
            if have < need:
                out.append(f"{self.node.resolved(topic)} ({have} of {need} subscriptions)")
        return out

    def wait_for_readers(self, publishers: Mapping[str, Any], timeout: float, stop: threading.Event | None = None
                         ) -> list[str]:
        """Block until :meth:`unmatched` is empty or `timeout` seconds passed; returns what is still short."""
        deadline = time.monotonic() + timeout
        while True:
            short = self.unmatched(publishers)
            if not short or time.monotonic() > deadline or (stop is not None and stop.is_set()):
                return short
            time.sleep(0.05)
