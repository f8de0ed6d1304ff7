"""The contact node: surfels in, instant and accumulated contact out.

Subscribes to ``/dytact/surfels/hand``, ``/dytact/surfels/object`` and
(with ``hand_readout`` mesh, the default) ``/dytact/hand/mesh``, pairs them
by stamp (:class:`dytact_nodes.msg.sync.Synchronizer`, exact) and, for every
frame, measures each hand readout point's distance to the object surfels
(:class:`dytact_nodes.stages.contact.ContactStage`, the same code ``dytact
process`` runs). Publishes ``/dytact/contact/instant`` (the points with d
< tau), ``/dytact/contact/accumulated`` (per template vertex; transient_local,
so a late subscriber gets the current map) and ``/dytact/contact/markers``.
The hand cloud's ``face_id`` field attaches contacts to the template.

When ``/dytact/fit/end_of_stream`` has arrived and the frame with its stamp
is done (or ``end_grace`` seconds after the signal and the last surfels), it publishes
``/dytact/contact/end_of_stream``.

It says on ``/dytact/ready`` that it is ready once both surfel
subscriptions have matched the fitting node (:mod:`dytact_nodes.nodes.ready`),
and waits (at most ``output_wait`` seconds) before its first output until
its publishers have matched the readers that said they are ready. A node
that finishes with no frame, or lost any (unpaired surfel clouds, frames it
could not read, the last frame missing), says so in an ERROR and exits 1.

That is with ``one_shot`` (what ``dytact replay`` runs). Otherwise the node
goes on after each end of stream with an empty accumulated map for the
fitting node's next sequence (``/dytact/sequence``), whose id every point of
the map then carries in an added ``sequence`` field (docs/live_rig.md).

Parameters: ``tau`` (metres, > 0), ``hand_model`` (procedural|mano),
``mano_dir``, ``readout`` (disks|centres), ``readout_extent``,
``readout_min_opacity``, ``hand_readout`` (mesh|surfels), ``vertex_values`` (faces|corners),
``readout_offset`` (as in ``FitConfig``),
``end_grace``, ``output_wait``.
"""
from __future__ import annotations

import queue
import threading
import time
from typing import Any, Sequence

from ..msg.outputs import (CONTACT_ACCUMULATED, CONTACT_CONFIG, CONTACT_INSTANT, CONTACT_MARKERS, HAND_MESH,
                           SURFELS_HAND, SURFELS_OBJECT, config_msg)
from .base import DytactNode, Param, at_least, one_of, positive, run_node
from .qos import CONTACT_END_OF_STREAM, FIT_END_OF_STREAM, SEQUENCE, topic_qos

PARAMS = (
    Param("one_shot", False, "exit after the first sequence (what `dytact replay` runs); false: one sequence after "
          "another, each ended by the fitting node's end of stream, its accumulated map started afresh"),
    Param("tau", 0.004, "contact threshold in metres (> 0)", positive),
    Param("hand_model", "procedural", "hand template the surfels are bound to", one_of("procedural", "mano")),
    Param("mano_dir", "", "folder with MANO_*.pkl for hand_model mano"),
    Param("readout", "disks", "distance to the object surfels' disks or to their centres",
          one_of("disks", "centres")),
    Param("readout_extent", 1.0, "disk radius in standard deviations of the surfel (>= 0)", at_least(0.0)),
    Param("readout_min_opacity", 0.1, "object surfels fainter than this are left out (>= 0)", at_least(0.0)),
    Param("hand_readout", "mesh", "hand side of the readout: the fitted hand mesh or the hand surfels",
          one_of("mesh", "surfels")),
    Param("vertex_values", "corners", "a vertex's contact: the value at the vertex (corners, with hand_readout "
          "mesh), or the mean over its faces", one_of("faces", "corners")),
    Param("readout_offset", 0.001, "metres taken off every readout distance (>= 0, below tau)", at_least(0.0)),
    Param("end_grace", 2.0, "seconds to wait for the last frame after the fitting node's end of stream and the "
          "last surfels",
          at_least(0.0)),
    Param("output_wait", 10.0, "seconds to wait, before the first output, for the readers that said they are ready",
          at_least(0.0)),
)


class ContactNode(DytactNode):
    """Surfels -> contacts. See the module docstring."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("dytact_contact", PARAMS, **kwargs)
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Header
        from visualization_msgs.msg import MarkerArray

        from ..msg.sync import Synchronizer
        from ..stages.contact import ContactStage

        self.stage = ContactStage(self.param("tau"), self.param("hand_model"), self.param("mano_dir") or None,
                                  self.param("readout"), self.param("readout_extent"),
                                  self.param("readout_min_opacity"), self.param("hand_readout"),
                                  self.param("vertex_values"), self.param("readout_offset"))
        self.sync = Synchronizer(list(self.stage.inputs), queue_size=64)
        self.pubs = {
            CONTACT_INSTANT: self.create_publisher(PointCloud2, CONTACT_INSTANT, topic_qos(CONTACT_INSTANT)),
            CONTACT_ACCUMULATED: self.create_publisher(PointCloud2, CONTACT_ACCUMULATED,
                                                       topic_qos(CONTACT_ACCUMULATED)),
            CONTACT_MARKERS: self.create_publisher(MarkerArray, CONTACT_MARKERS, topic_qos(CONTACT_MARKERS)),
        }
        self.end_pub = self.create_publisher(Header, CONTACT_END_OF_STREAM, topic_qos(CONTACT_END_OF_STREAM))
        from std_msgs.msg import String

        # The readout settings (tau first of all), latched, for recorders and export.
        self.config_pub = self.create_publisher(String, CONTACT_CONFIG, topic_qos(CONTACT_CONFIG))
        self.config_pub.publish(config_msg(self.stage.settings()))
        # Before the surfels: the executor takes what is ready in the order it was created.
        self.create_subscription(Header, SEQUENCE, self._on_sequence, topic_qos(SEQUENCE))
        subs = {topic: self.create_subscription(PointCloud2, topic, lambda msg, t=topic: self._on_surfels(t, msg),
                                                topic_qos(topic))
                for topic in self.stage.inputs}
        self.create_subscription(Header, FIT_END_OF_STREAM, self._on_end, topic_qos(FIT_END_OF_STREAM))
        from .ready import ReadyWatcher

        self.ready = ReadyWatcher(self)
        self.announce_ready(subs, listed=[FIT_END_OF_STREAM])
        self.end_stamp: int | None = None
        self.end_since = 0.0
        self._ending = False  # an "end" is queued for the worker
        self._following: int | None = None  # the id of the sequence after this one, once the fitting node said it
        self.done_stamp = -1
        self.skipped = 0  # frames whose clouds could not be read
        self.last_input = time.monotonic()
        self._lock = threading.Lock()
        # Contacts of a frame take a KD-tree query: off the executor, in order.
        self._work: queue.Queue = queue.Queue()
        self._worker = threading.Thread(target=self._run, name="dytact_contact_worker", daemon=True)
        self._worker.start()
        self.create_timer(0.25, self._tick)

    def _on_surfels(self, topic: str, msg: Any) -> None:
        from ..msg.convert import stamp_to_ns

        self.last_input = time.monotonic()
        with self._lock:
            sets = self.sync.add(topic, stamp_to_ns(msg.header.stamp), msg)
        for s in sets:
            mesh = s.messages[HAND_MESH].payload if HAND_MESH in s.messages else None
            self._work.put((s.messages[SURFELS_HAND].payload, s.messages[SURFELS_OBJECT].payload, s.stamp_ns, mesh))

    def _on_sequence(self, msg: Any) -> None:
        """The fitting node starts sequence ``msg.frame_id``; its outputs follow."""
        if self.param("one_shot"):
            return
        try:
            sequence = int(msg.frame_id)
        except ValueError:
            self.get_logger().warning(f"ignoring {self.resolved(SEQUENCE)} {msg.frame_id!r}: not a sequence id")
            return
        self._work.put(("sequence", sequence))

    def _on_end(self, msg: Any) -> None:
        from ..msg.convert import stamp_to_ns

        self.end_stamp = stamp_to_ns(msg.stamp)
        self.end_since = time.monotonic()

    def _tick(self) -> None:
        if self.end_stamp is None or self.finished.is_set() or self._ending:
            return
        if self.done_stamp >= self.end_stamp or \
                time.monotonic() - max(self.end_since, self.last_input) > self.param("end_grace"):
            self._ending = True
            self._work.put("end")

    def _run(self) -> None:
        self.run_worker(self._work_loop, "contact")

    def _work_loop(self) -> None:
        from dytact_core.errors import DytactError

        while True:
            item = self._work.get()
            if item is None:
                return
            if item == "end":
                if not self.finished.is_set() and self.end_stamp is not None:
                    self._finish()
                continue
            if item[0] == "sequence":
                self._next_sequence(item[1])
                continue
            hand, obj, stamp, mesh = item
            try:
                published, contacts = self.stage.add(hand, obj, stamp, mesh)
            except DytactError as exc:
                self.skipped += 1
                self.get_logger().error(f"frame at {stamp} ns skipped: {exc}")
                continue
            self.publish_outputs(self.pubs, published.messages)
            self.done_stamp = stamp
            self.get_logger().debug(f"frame {stamp}: " + ", ".join(f"{s} {len(c)}" for s, c in contacts.items()))

    def _finish(self) -> None:
        with self._lock:
            unpaired = int(sum(self.sync.drops.values())) + self.sync.held
        self.end_stream(self.pubs, self.end_pub, self.stage.last_stamp, "contact")
        done = f"done: {self.stage.frames} frames"
        lost = []
        if unpaired:
            lost.append(f"{unpaired} surfel cloud(s) without their pair")
        if self.skipped:
            lost.append(f"{self.skipped} frame(s) that could not be read")
        if self.stage.frames and self.done_stamp < self.end_stamp:
            lost.append(f"the last frame ({self.end_stamp} ns) never came within end_grace")
        if not self.param("one_shot"):
            done = f"sequence {self.stage.sequence} {done}"
        if self.stage.frames and not lost:
            self.get_logger().info(done)
            if self.param("one_shot"):
                self.finished.set()
        elif self.param("one_shot"):
            self.fail(done + (f", lost {'; '.join(lost)}" if lost else ""))
        else:  # a service goes on with the next sequence; the log says what this one lost
            self.get_logger().error(done + (f", lost {'; '.join(lost)}" if lost else ""))
        if not self.param("one_shot"):
            following, self._following = self._following, None
            self._reset(self.stage.sequence if following is None else following)

    def _next_sequence(self, sequence: int) -> None:
        """The fitting node started `sequence` (worker thread). The frames of the one before may still be on
        their way (the id and the surfels come on different topics): with frames and no end of it done, the
        id waits for :meth:`_finish`; so it does when this sequence's end has come but is not done (an empty
        sequence ends after end_grace)."""
        if self.stage.frames or self.end_stamp is not None:
            self._following = sequence
        else:
            self._reset(sequence)

    def _reset(self, sequence: int) -> None:
        """Start `sequence` afresh: its map, pairing and end of stream its own."""
        from ..msg.sync import Synchronizer

        with self._lock:
            self.sync = Synchronizer(list(self.stage.inputs), queue_size=64)
        self.stage.reset(sequence)
        self.end_stamp = None
        self.done_stamp = -1
        self.skipped = 0
        self._ending = False

    def close(self) -> None:
        self._work.put(None)
        self._worker.join(timeout=10.0)


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(ContactNode, argv, "DyTact contact node.", params=PARAMS)
