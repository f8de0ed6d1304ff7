"""The fitting node: synchronized capture topics in, per-frame surfels and per-window diagnostics out.

Subscribes (CDR bytes, decoded by :class:`dytact_nodes.stages.frames.FrameAssembler`,
the same code the offline ``dytact process`` runs) to every camera's
``image_raw`` and optional ``mask``, to ``/hand/<side>/mano``, and to the
per-sequence inputs: each camera's ``camera_info`` and ``extrinsics`` (and
``background``, its background plate, where the capture has plates) and
the ``/object/init_cloud``, transient_local when their publishers offer it
(the player does; :func:`dytact_nodes.nodes.qos.subscription_qos`). Frames
synchronized by stamp are put in stamp order by a reorder buffer of
``reorder_frames`` (a frame that completes after a newer one, up to that
many frames late, still goes to the fitter in its place; a later one is
dropped and counted), wait, in a buffer of ``buffer_frames``, until the
per-sequence inputs have arrived, then go to a worker thread that fits each
window (:class:`dytact_core.stream.StreamingFitter`, warm-started from the
last) and publishes ``/dytact/surfels/hand``, ``/dytact/surfels/object``,
``/dytact/hand/mesh`` and ``/dytact/object/poses`` for every frame that became final, and one
``/diagnostics`` status per window (loss, PSNR, surfels, seconds, dropped
frames and messages, and the window's fit health: training-view PSNR, the
corrected hands' distance from the tracker, what gave the foreground; WARN,
with a WARN log line, when the health has warnings). Where this ROS install
has tf2_msgs (an apt install; the pip wheels have none) it also publishes
``/tf_static`` once the extrinsics and the object cloud are in: the camera
frames and the display transform world -> hand_canonical (:mod:`dytact_nodes.msg.frames`).

Start-up: the node subscribes once every input topic has a publisher in the
graph (with cameras or hands discovered, or masks or backgrounds ``auto``, once the
graph's answer has not changed for ``discovery_settle`` seconds), and says
on ``/dytact/ready`` that it is ready once each subscription has matched
(:mod:`dytact_nodes.nodes.ready`). Until then it logs what it waits for. Before
its first output it waits (at most ``output_wait`` seconds) until its
publishers have matched the nodes that said they are ready to read them.

End of stream: when ``/dytact/end_of_stream`` (std_msgs/Header from the
player) has arrived and every frame topic has delivered its stamp, or
``end_grace`` seconds after the signal and the last input without one (its
last frame was dropped), or ``idle_timeout`` seconds without any input (0: never), the node
releases the reorder buffer, flushes the last, partial window and publishes
``/dytact/fit/end_of_stream`` (stamp = the last frame it published). A node
that got no frame, or dropped any (incomplete, too late for the reorder
buffer, pushed out of a full ``buffer_frames``), says so in an ERROR and
exits 1.

That is one sequence. With ``one_shot`` (what ``dytact replay`` runs) the
node then exits; otherwise (a live rig's service) it starts the next
sequence, with sequence id + 1 announced latched on ``/dytact/sequence``
(std_msgs/Header, ``frame_id`` the id) before its outputs, and in each
window's diagnostics; what arrives meanwhile goes to the next sequence, and a
sequence that gets no per-sequence input of its own takes the last one's
(docs/live_rig.md).

Parameters: ``one_shot``, ``preset`` (paper|cpu|tiny), ``iterations`` (0: the preset's),
``window`` (>= 1), ``stride`` (0: = window), ``device``, ``mano_dir`` (''
: the built-in hand), ``seed``, ``threads`` (0: torch's default),
``overrides`` (JSON object of further FitConfig fields), ``cameras`` and
``hands`` (empty: discovered from the topic names), ``masks`` (auto|on|off;
auto: on when every camera has a mask topic), ``backgrounds`` (auto|on|off;
the same for ``/capture/<cam>/background``), ``reliability`` (auto|reliable|best_effort, of the input
subscriptions: :func:`dytact_nodes.nodes.qos.with_reliability`), ``epsilon_ms`` (0: exact
stamps), ``end_grace``, ``idle_timeout``, ``discovery_settle``,
``buffer_frames``, ``reorder_frames``, ``output_wait``. They are read when the inputs are
subscribed.
"""
from __future__ import annotations

import queue
import threading
import time
from typing import Any, Callable, Sequence

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

from dytact_core.errors import ConfigError
from dytact_core.jsonio import loads_json

from ..msg.outputs import (DIAGNOSTICS, FIT_CONFIG, HAND_MESH, OBJECT_POSES, SURFELS_HAND, SURFELS_OBJECT,
                           config_msg, progress_msg, progress_text)
from ..stages.frames import QUEUE_FRAMES, REORDER_FRAMES
from .base import DytactNode, Param, at_least, one_of, run_node
from .qos import END_OF_STREAM, FIT_END_OF_STREAM, RELIABILITY_MODES, SEQUENCE, topic_qos

CARRY_WAIT_S = 1.0  # seconds a complete frame of a new sequence waits for a per-sequence input before the last one's
# Every topic having delivered the end-of-stream stamp ends a sequence once no input has come for this long:
# frames published out of order can still be on their way (a player sent 0, 3, 1, 4, 2; under load frame 2's
# last image came after every topic had reached frame 4, and the sequence ended without it).
END_SETTLE_S = 0.3

PARAMS = (
    Param("one_shot", False, "exit after the first sequence (what `dytact replay` runs); false: fit one sequence "
          "after another, each ended by the end of stream or idle_timeout"),
    Param("preset", "cpu", "fitting preset: paper | cpu | tiny", one_of("paper", "cpu", "tiny")),
    Param("iterations", 0, "steps per window (0: the preset's)", at_least(0)),
    Param("window", 8, "frames per window", at_least(1)),
    Param("stride", 0, "frames between window starts (0: equal to window)", at_least(0)),
    Param("device", "cpu", "torch device"),
    Param("mano_dir", "", "folder with MANO_*.pkl ('' : the built-in procedural hand)"),
    Param("seed", 0, "random seed", at_least(0)),
    Param("threads", 0, "torch threads (0: the preset's; cpu and tiny use 1)", at_least(0)),
    Param("overrides", "{}", "JSON object of further FitConfig fields, e.g. {\"density.enabled\": false}"),
    Param("cameras", [], "camera names in order (empty: discover /capture/<cam>/image_raw)"),
    Param("hands", [], "hand sides (empty: discover /hand/<side>/mano)"),
    Param("masks", "auto", "use /capture/<cam>/mask: auto | on | off", one_of("auto", "on", "off")),
    Param("backgrounds", "auto", "use the latched background plates /capture/<cam>/background: auto | on | off",
          one_of("auto", "on", "off")),
    Param("reliability", "auto", "input subscriptions: auto (best effort where a publisher offers only that, "
          "e.g. a camera driver's sensor-data profile; reliable elsewhere) | reliable | best_effort",
          one_of(*RELIABILITY_MODES)),
    Param("epsilon_ms", 0.0, "match stamps within this many ms (0: exact)", at_least(0.0)),
    Param("end_grace", 2.0, "seconds to wait for the last frame after the end-of-stream signal and the last input",
          at_least(0.0)),
    Param("idle_timeout", 0.0, "finish after this many seconds without input (0: never)", at_least(0.0)),
    Param("wait_log_period", 2.0, "seconds between 'waiting for' log lines", at_least(0.1)),
    Param("discovery_settle", 1.0, "seconds the discovered inputs must stay the same before subscribing",
          at_least(0.0)),
    Param("buffer_frames", 64, "complete frames held while a per-sequence input (calibration, extrinsics, "
          "object cloud) is missing", at_least(1)),
    Param("reorder_frames", REORDER_FRAMES, "frames a frame may complete late (published out of stamp order) "
          "and still be fitted in its place; frames reach the fitter this many frames late", at_least(0)),
    Param("output_wait", 10.0, "seconds to wait, before the first output, for the readers that said they are ready",
          at_least(0.0)),
    Param("progress_period", 5.0, "seconds between progress lines (step, loss, PSNR, ETA) in the log and on "
          "/diagnostics while a window fits (0: none)", at_least(0.0)),
)


class FitNode(DytactNode):
    """Capture topics -> surfels and diagnostics. See the module docstring."""

    def __init__(self, on_window: Callable[[str], None] | None = None, **kwargs: Any) -> None:
        super().__init__("dytact_fit", PARAMS, **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Header

        self.on_window = on_window
        self.inputs_group = MutuallyExclusiveCallbackGroup()
        self.pubs = {
            SURFELS_HAND: self.create_publisher(PointCloud2, SURFELS_HAND, topic_qos(SURFELS_HAND)),
            SURFELS_OBJECT: self.create_publisher(PointCloud2, SURFELS_OBJECT, topic_qos(SURFELS_OBJECT)),
            HAND_MESH: self.create_publisher(PointCloud2, HAND_MESH, topic_qos(HAND_MESH)),
            OBJECT_POSES: self.create_publisher(PoseArray, OBJECT_POSES, topic_qos(OBJECT_POSES)),
            DIAGNOSTICS: self.create_publisher(DiagnosticArray, DIAGNOSTICS, topic_qos(DIAGNOSTICS)),
        }
        self.end_pub = self.create_publisher(Header, FIT_END_OF_STREAM, topic_qos(FIT_END_OF_STREAM))
        from std_msgs.msg import String

        # The settings the outputs are made with, latched, for recorders and export.
        self.config_pub = self.create_publisher(String, FIT_CONFIG, topic_qos(FIT_CONFIG))
        self.config_pub.publish(config_msg(self.config().to_dict()))
        self.sequence_pub = self.create_publisher(Header, SEQUENCE, topic_qos(SEQUENCE))
        self.sequence = 0
        self.inputs = None
        self._held: list[tuple[str, bytes]] = []  # the next sequence's inputs, while this one finishes
        self._held_end: int | None = None  # and its end of stream
        # Per-sequence inputs (topic -> CDR) this sequence took, and those of the one before, for a sequence
        # that gets none of one (a latched publisher that stays up sends once).
        self._sequence_inputs: dict[str, bytes] = {}
        self._carried: dict[str, bytes] = {}
        self._held_since: float | None = None
        self._next_sequence = threading.Event()  # the worker finished a sequence: _tick starts the next
        self.end_sub = self.create_subscription(Header, END_OF_STREAM, self._on_end, topic_qos(END_OF_STREAM),
                                                callback_group=self.inputs_group)
        self.tf_pub = self._tf_static_publisher()
        self._tf_sent = False
        from .ready import ReadyWatcher

        self.ready = ReadyWatcher(self)
        self.assembler = None
        self.stage = None
        self.end_stamp: int | None = None
        self.end_since = 0.0
        self.last_input = time.monotonic()
        self._discovered: tuple | None = None
        self._discovered_at = 0.0
        self._last_wait_log = 0.0
        self._flushing = False
        self._last_progress = 0.0
        self._closing = False
        self._work: queue.Queue = queue.Queue()
        self._worker = threading.Thread(target=self._run, name="dytact_fit_worker", daemon=True)
        self._worker.start()
        self.create_timer(0.25, self._tick, callback_group=self.inputs_group)

    def _tf_static_publisher(self) -> Any | None:
        """A latched /tf_static publisher, or None where no tf2_msgs is installed (the pip wheels)."""
        from dytact_core.errors import BagError

        from ..msg.definitions import TF_MESSAGE, message_class
        from ..msg.frames import TF_STATIC

        try:
            cls = message_class(TF_MESSAGE)
        except BagError:
            self.get_logger().info("not publishing /tf_static: this ROS install has no tf2_msgs (the pip wheels "
                                   "ship none); recorders and `dytact process` write it to the output bag")
            return None
        return self.create_publisher(cls, TF_STATIC, topic_qos(TF_STATIC))

    def _publish_tf_static(self) -> None:
        """Once every camera's extrinsics and the object cloud are in: the output's /tf_static."""
        from tf2_msgs.msg import TFMessage

        from ..msg.frames import output_transforms

        assembler = self.assembler
        if assembler.missing_sequence_inputs():
            return
        points, _ = assembler.object_points
        extrinsics = [assembler.extrinsics[c] for c in assembler.inputs.cameras]
        self.tf_pub.publish(TFMessage(transforms=output_transforms(extrinsics, points)))
        self._tf_sent = True

    def check_together(self, values: dict[str, Any]) -> str | None:
        if values["stride"] > values["window"]:
            return f"parameter 'stride' must be <= window ({values['window']}), got {values['stride']}"
        if values["epsilon_ms"] and values["reorder_frames"] >= QUEUE_FRAMES:
            # Approximate matching holds the frames it reorders in its per-topic queues.
            return (f"parameter 'reorder_frames' must be < {QUEUE_FRAMES} with epsilon_ms > 0, "
                    f"got {values['reorder_frames']}")
        try:
            extra = loads_json(values["overrides"] or "{}", "parameter 'overrides'", ConfigError)
        except ConfigError as exc:
            return f"{exc}, got {str(values['overrides'])[:80]!r}"
        if not isinstance(extra, dict):
            return f"parameter 'overrides' must be a JSON object, got {values['overrides']!r}"
        return None

    # -- set-up ------------------------------------------------------------------
    def config(self) -> Any:
        """The FitConfig the parameters describe."""
        from dytact_core.fit import preset

        extra = loads_json(self.param("overrides") or "{}", "parameter 'overrides'", ConfigError)
        changes = dict(window=self.param("window"), stride=self.param("stride"), device=self.param("device"),
                       seed=self.param("seed"), **extra)
        if self.param("threads"):  # 0 keeps the preset's (cpu, tiny: 1 thread, several times faster here)
            changes["threads"] = self.param("threads")
        if self.param("iterations"):
            changes["iterations"] = self.param("iterations")
        if self.param("mano_dir"):
            changes.update(hand_model="mano", mano_dir=self.param("mano_dir"))
        return preset(self.param("preset"), **changes)

    def _discover(self) -> Any | None:
        """The inputs to subscribe to, from the parameters and the ROS graph, once every one has a publisher.

        What is discovered (cameras, hands, masks ``auto``) is taken once the
        graph's answer has stayed the same for ``discovery_settle`` seconds:
        topics show up one by one.
        """
        from ..stages.inputs import Inputs, uses

        names = set(self.graph_topics())
        found = Inputs.from_topics(names, self.param("masks"), self.param("backgrounds"))
        cameras = tuple(self.param("cameras")) or found.cameras
        sides = tuple(self.param("hands")) or found.sides
        if not cameras or not sides:
            self._log_wait([f"{self.resolved('/capture')}/<cam>/image_raw" if not cameras else "",
                            f"{self.resolved('/hand')}/<side>/mano" if not sides else ""])
            return None
        inputs = Inputs(cameras, sides, uses(self.param("masks"), "mask", cameras, names, "masks"),
                        uses(self.param("backgrounds"), "background", cameras, names, "backgrounds"))
        unpublished = [t for t in inputs.all_topics() if not self.count_publishers(self.resolved(t))]
        if unpublished:
            self._discovered = None
            self._log_wait([self.resolved(t) for t in unpublished])
            return None
        discovered = not (self.param("cameras") and self.param("hands") and self.param("masks") != "auto"
                          and self.param("backgrounds") != "auto")
        now = time.monotonic()
        if discovered and inputs != self._discovered:
            self._discovered, self._discovered_at = inputs, now
            return None
        if discovered and now - self._discovered_at < self.param("discovery_settle"):
            return None
        return inputs

    def _subscribe(self, inputs: Any) -> None:
        from ..msg.definitions import message_class
        from ..stages.inputs import input_type
        from .qos import reliability_name, subscription_qos, with_reliability

        cfg = self.config()
        self.inputs = inputs
        self._sequence_topics = frozenset(inputs.sequence_topics())
        self._start_sequence()
        subs = {}
        frame_topics = set(inputs.frame_topics())
        best_effort = []
        for topic in inputs.all_topics():
            qos = topic_qos(topic) if topic in frame_topics else subscription_qos(self, topic)
            qos = with_reliability(self, topic, qos, self.param("reliability"))
            if reliability_name(qos) == "best effort":
                best_effort.append(self.resolved(topic))
            subs[topic] = self.create_subscription(message_class(input_type(topic)), topic,
                                                   lambda data, t=topic: self._on_input(t, data), qos, raw=True,
                                                   callback_group=self.inputs_group)
        self.announce_ready(subs, listed=[END_OF_STREAM])
        self.get_logger().info(
            f"fitting {len(inputs.cameras)} cameras {list(inputs.cameras)}, hands {list(inputs.sides)}, masks "
            f"{'on' if inputs.masks else 'off'}, background plates {'on' if inputs.backgrounds else 'off'}; preset "
            f"{cfg.preset}, {cfg.iterations} steps, window {cfg.window}, stride {cfg.stride or cfg.window}; inputs "
            f"under {self.resolved('/capture')}, {self.resolved('/hand')}, {self.resolved('/object')}"
            + (f"; best effort on {', '.join(best_effort)}" if best_effort else ""))

    def _start_sequence(self) -> None:
        """A fresh frame assembler and fit for sequence :attr:`sequence`, announced latched on /dytact/sequence."""
        from ..msg.outputs import end_of_stream_msg
        from ..stages.fit import FitStage
        from ..stages.frames import FrameAssembler

        self.assembler = FrameAssembler(self.inputs, epsilon_ns=int(self.param("epsilon_ms") * 1e6),
                                        buffer_frames=self.param("buffer_frames"),
                                        reorder_frames=self.param("reorder_frames"), warn=self.get_logger().error)
        self.stage = FitStage(self.config(), on_window=self._window_done,
                              on_progress=self._progress if self.param("progress_period") > 0 else None,
                              on_warning=self.get_logger().warning)
        if not self.param("one_shot"):
            self.stage.sequence = self.sequence
        self.end_stamp = None
        self._tf_sent = False
        self.sequence_pub.publish(end_of_stream_msg(0, str(self.sequence)))
        # Before its first output the contact node must know the id: the wait is short, a window takes longer.
        late = self.wait_acked({SEQUENCE: self.sequence_pub}, 5.0)
        if late and self.ready.nodes:
            self.get_logger().warning(f"sequence {self.sequence} starts before every reader acknowledged "
                                      f"{self.resolved(SEQUENCE)}")
        if not self.param("one_shot"):
            self.get_logger().info(f"sequence {self.sequence}: waiting for its frames")

    def _log_wait(self, topics: Sequence[str]) -> None:
        topics = [t for t in topics if t]
        now = time.monotonic()
        if topics and now - self._last_wait_log >= self.param("wait_log_period"):
            self._last_wait_log = now
            self.get_logger().info(f"waiting for: {', '.join(topics)}")

    # -- callbacks (executor threads; one at a time through inputs_group) ---------
    def _on_input(self, topic: str, data: bytes) -> None:
        from dytact_core.errors import DytactError

        self.last_input = time.monotonic()
        if self._flushing:
            if not self.param("one_shot"):  # the next sequence's: held until this one is done
                self._held.append((topic, data))
            return
        try:
            frames = self.assembler.add(topic, data)
        except DytactError as exc:
            self.get_logger().error(f"dropping a message: {exc}")
            return
        if topic in self._sequence_topics and topic not in self._sequence_inputs:
            self._sequence_inputs[topic] = bytes(data)
        self._queue(frames)

    def _queue(self, frames: list) -> None:
        if self.tf_pub is not None and not self._tf_sent:
            self._publish_tf_static()
        for frame, mano in frames:
            self._work.put(("frame", frame, mano))

    def _on_end(self, msg: Any) -> None:
        from ..msg.convert import stamp_to_ns

        if self._flushing and not self.param("one_shot"):  # the next sequence's end, already
            self._held_end = stamp_to_ns(msg.stamp)
            return
        self.end_stamp = stamp_to_ns(msg.stamp)
        self.end_since = time.monotonic()
        self.get_logger().info(f"end of stream at {self.end_stamp} ns")

    def _tick(self) -> None:
        if self.assembler is None:
            inputs = self._discover()
            if inputs is not None:
                self._subscribe(inputs)
            return
        if self._next_sequence.is_set():
            self._next_sequence.clear()
            self.sequence += 1
            self._start_sequence()
            self._carried, self._sequence_inputs, self._held_since = self._sequence_inputs, {}, None
            held, self._held = self._held, []
            self._flushing = False
            for topic, data in held:
                self._on_input(topic, data)
            if self._held_end is not None:
                self.end_stamp, self.end_since, self._held_end = self._held_end, time.monotonic(), None
            return
        if self._flushing:
            return
        waiting = self.assembler.waiting_for()
        if waiting:
            self._log_wait(waiting)
        now = time.monotonic()
        # The last frame may still be in the reorder buffer: that every topic delivered its stamp is enough.
        reached = self.assembler.sync.reached_ns
        quiet = now - max(self.end_since, self.last_input)
        ended = self.end_stamp is not None and ((reached is not None and reached >= self.end_stamp
                                                 and quiet > min(END_SETTLE_S, self.param("end_grace")))
                                                or quiet > self.param("end_grace"))
        idle = self.param("idle_timeout") and self.assembler.sync.received and \
            now - self.last_input > self.param("idle_timeout")
        if self._carried and self.assembler.held_frames:
            self._use_carried(at_end=bool(ended or idle))
        if ended or idle:
            self._flushing = True
            self._work.put(("finish",))

    def _use_carried(self, at_end: bool) -> None:
        """Complete frames have waited CARRY_WAIT_S (or the sequence ends) for a per-sequence input that has
        not come: the previous sequence's message of it goes to the assembler in its place."""
        from dytact_core.errors import DytactError

        now = time.monotonic()
        if self._held_since is None:
            self._held_since = now
        if now - self._held_since < CARRY_WAIT_S and not at_end:
            return
        missing = [t for t in self.assembler.missing_sequence_inputs() if t in self._carried]
        if missing:
            self.get_logger().info(f"sequence {self.sequence}: no {', '.join(self.resolved(t) for t in missing)} "
                                   f"came for it: using sequence {self.sequence - 1}'s")
        frames = []
        for topic in missing:
            data = self._carried.pop(topic)
            self._sequence_inputs[topic] = data
            try:
                frames += self.assembler.add(topic, data)
            except DytactError as exc:  # it was read once: cannot happen, but say so rather than stop
                self.get_logger().error(f"dropping a message: {exc}")
        self._carried = {}
        self._queue(frames)

    # -- worker thread -------------------------------------------------------------
    def _window_done(self, text: str) -> None:
        if self.on_window:
            self.on_window(text)
        else:
            self.get_logger().info(text)

    def _progress(self, values: dict) -> None:
        """Every `progress_period` seconds while a window fits: a log line and a /diagnostics status."""
        now = time.monotonic()
        if now - self._last_progress < self.param("progress_period") and values["step"] < values["iterations"]:
            return
        self._last_progress = now
        self.get_logger().info(progress_text(values))
        stamp = self.stage.stamps[-1] if self.stage.stamps else 0
        self.pubs[DIAGNOSTICS].publish(progress_msg(values, stamp))

    def _send(self, published: Any) -> None:
        self.publish_outputs(self.pubs, published.messages)

    def _run(self) -> None:
        self.run_worker(self._work_loop, "fitting")

    def _work_loop(self) -> None:
        from dytact_core.errors import DytactError

        while True:
            item = self._work.get()
            if item is None:
                return
            try:
                if item[0] == "frame":
                    self._send(self.stage.add(item[1], item[2], self.assembler))
                    continue
                for frame, mano in self.assembler.finish():
                    self._send(self.stage.add(frame, mano, self.assembler))
                held = self.assembler.held_frames
                missing = self.assembler.missing_sequence_inputs()
                self._send(self.stage.finish(self.assembler))
                self.end_stream(self.pubs, self.end_pub, self.stage.last_stamp, "fit")
                done = f"done: {self.stage.frames_published} frames, {self.assembler.dropped_frames} dropped"
                if not self.param("one_shot"):
                    done = f"sequence {self.sequence} {done}"
                if self.stage.frames_published and not self.assembler.dropped_frames:
                    self.get_logger().info(done)
                    self._sequence_done()
                    continue
                why = []
                if held:
                    why.append(f"{held} complete frame(s) never got {', '.join(missing)}")
                if self.assembler.late_frames:
                    why.append(f"{self.assembler.late_frames} frame(s) completed more than reorder_frames "
                               f"({self.assembler.reorder_frames}) frames late")
                waiting = self.assembler.waiting_for()
                if waiting:
                    why.append(f"nothing arrived on {', '.join(waiting)}")
                if self.assembler.dropped_messages:
                    why.append(f"{self.assembler.dropped_messages} message(s) could not be synchronized "
                               f"({dict(self.assembler.sync.drops)})")
                if self.param("one_shot"):
                    self.fail(done + (f": {'; '.join(why)}" if why else ""))
                else:  # a service goes on with the next sequence; the log says what this one lost
                    self.get_logger().error(done + (f": {'; '.join(why)}" if why else ""))
                    self._sequence_done()
            except DytactError as exc:
                if self._closing:
                    return
                self.error = str(exc)
                self.get_logger().error(f"fitting failed: {exc}")
                self.finished.set()
                return

    def _sequence_done(self) -> None:
        """One-shot: the node is done. Otherwise the executor starts the next sequence (:meth:`_tick`)."""
        if self.param("one_shot"):
            self.finished.set()
        else:
            self._next_sequence.set()

    def close(self) -> None:
        self._closing = True
        if self.stage is not None:
            self.stage.cancel()
        self._work.put(None)
        self._worker.join(timeout=30.0)


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(FitNode, argv, "DyTact fitting node.", params=PARAMS)
