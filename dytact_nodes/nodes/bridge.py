"""The tracker bridge: a hand tracker's and an object source's results to the topics the fitting node reads.

The example to follow when plugging in a tracker (docs/live_rig.md has the
whole input contract). It reads the tracking part of a capture folder (what
``dytact import`` writes: ``capture.json``'s frame stamps, ``mano.npz``,
``object_init.ply``; no image is read) and

- publishes ``/object/init_cloud`` (PointCloud2 x y z float64 + rgb, frame
  ``world``, latched) once at start-up;
- for every image on ``/capture/<camera>/image_raw`` publishes, for each
  hand, ``/hand/<side>/mano`` (JointState, the 61 MANO values in
  :data:`dytact_nodes.msg.convert.MANO_JOINT_STATE_NAMES` order, frame
  ``world``) stamped with that image's stamp, so that the fitting node's
  exact synchronization pairs them. ``match`` says which frame of the file
  an image gets: ``stamp``, the frame with the image's stamp (images whose
  stamp the file lacks get none, with a warning), or ``order``, the k-th
  image the k-th frame (a tracker that runs on the images as they come).

A live tracker does the same with its own estimate in place of the file's:
one JointState per hand per camera frame, with the frame's stamp. A hand
it lost should still be published (its last estimate, or a prediction):
the fitting node fits only frames that have every hand.

Like the fitting node, it subscribes once the camera topic has a publisher,
with ``reliability`` (auto: best effort where the camera driver offers only
that), says on ``/dytact/ready`` that it is ready (a player can wait for
``dytact_bridge``), and before its first output waits at most
``output_wait`` seconds for the readers that said they are ready. It runs
until stopped.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

from .base import DytactNode, Param, at_least, one_of, run_node
from .qos import RELIABILITY_MODES, topic_qos

PARAMS = (
    Param("capture", "", "capture folder whose tracking to publish (what `dytact import` writes)"),
    Param("camera", "cam0", "camera whose image stamps drive the hand poses"),
    Param("match", "stamp", "frame of the file an image gets: stamp (the frame with its stamp) | order (the k-th "
          "image, the k-th frame)", one_of("stamp", "order")),
    Param("hands", [], "sides to publish (empty: every hand of the capture)"),
    Param("reliability", "auto", "the image subscription: auto | reliable | best_effort",
          one_of(*RELIABILITY_MODES)),
    Param("output_wait", 10.0, "seconds to wait, before the first output, for the readers that said they are ready",
          at_least(0.0)),
)


class BridgeNode(DytactNode):
    """Capture folder tracking + camera stamps -> /hand/<side>/mano and /object/init_cloud."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("dytact_bridge", PARAMS, **kwargs)
        from sensor_msgs.msg import JointState, PointCloud2

        from dytact_core.capture import load_tracking
        from dytact_core.errors import ConfigError

        from ..bag.capture import INIT_CLOUD, camera_topics, init_cloud_array, mano_topic
        from ..msg.convert import pointcloud_to_msg
        from .ready import ReadyWatcher

        if not self.param("capture"):
            raise ConfigError("bridge: parameter 'capture' is empty; give the capture folder to publish")
        self.tracking = load_tracking(self.param("capture"))
        sides = list(self.param("hands")) or sorted(self.tracking.hands)
        unknown = sorted(set(sides) - set(self.tracking.hands))
        if unknown:
            raise ConfigError(f"bridge: parameter 'hands' names {unknown}; {self.tracking.source} has "
                              f"{sorted(self.tracking.hands)}")
        self.sides = sides
        self.frame_of = {int(s): t for t, s in enumerate(self.tracking.stamps_ns)}
        self.image_topic = camera_topics(self.param("camera"))["image_raw"]
        self.pubs = {mano_topic(s): self.create_publisher(JointState, mano_topic(s), topic_qos(mano_topic(s)))
                     for s in sides}
        self.cloud_pub = self.create_publisher(PointCloud2, INIT_CLOUD, topic_qos(INIT_CLOUD))
        first = int(self.tracking.stamps_ns[0]) if len(self.tracking.stamps_ns) else 0
        self.cloud_pub.publish(pointcloud_to_msg(init_cloud_array(self.tracking.object_points,
                                                                  self.tracking.object_colors), first, "world"))
        self.ready = ReadyWatcher(self)
        self.images = 0
        self.published = 0
        self.done: set[int] = set()  # stamps already answered (a camera may repeat an image)
        self._sub = None
        self._last_warning = 0.0
        self._timer = self.create_timer(0.1, self._subscribe)

    def _subscribe(self) -> None:
        from sensor_msgs.msg import Image

        from .qos import stream_qos, with_reliability

        if self._sub is not None or not self.count_publishers(self.resolved(self.image_topic)):
            return
        qos = with_reliability(self, self.image_topic, stream_qos(), self.param("reliability"))
        self._sub = self.create_subscription(Image, self.image_topic, self._on_image, qos)
        self._timer.cancel()
        self.announce_ready({self.image_topic: self._sub})
        self.get_logger().info(f"publishing {', '.join(self.resolved(t) for t in self.pubs)} for the images on "
                               f"{self.resolved(self.image_topic)} ({len(self.tracking.stamps_ns)} frames of "
                               f"{self.tracking.source}, match {self.param('match')})")

    def _on_image(self, msg: Any) -> None:
        from ..msg.convert import mano_to_joint_state, stamp_to_ns

        stamp = stamp_to_ns(msg.header.stamp)
        if stamp in self.done:
            return
        self.done.add(stamp)
        if self.param("match") == "stamp":
            t = self.frame_of.get(stamp)
        else:
            t = self.images if self.images < len(self.tracking.stamps_ns) else None
        self.images += 1
        if t is None:
            self._warn(f"no hand poses for the image at {stamp} ns ({self.tracking.source} has "
                       f"{len(self.tracking.stamps_ns)} frames; match {self.param('match')})")
            return
        messages = []
        for side in self.sides:
            seq = self.tracking.hands[side]
            topic = f"/hand/{side}/mano"
            messages.append((topic, mano_to_joint_state(seq.global_orient[t], seq.hand_pose[t], seq.betas[t],
                                                        seq.transl[t], stamp)))
        self.publish_outputs(self.pubs, messages)
        self.published += 1

    def _warn(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warning > 2.0:
            self._last_warning = now
            self.get_logger().warning(text)


def main(argv: Sequence[str] | None = None) -> int:
    def add(p):
        p.add_argument("capture", nargs="?", help="capture folder (or -p capture:=...)")

    def overrides(a):
        return {"capture": a.capture} if a.capture else {}

    return run_node(BridgeNode, argv, "Publish a capture folder's hand poses and object cloud for a live rig.",
                    add, overrides, params=PARAMS)
