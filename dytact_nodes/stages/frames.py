"""Contract messages (CDR bytes) -> synchronized frames, MANO parameters, the cameras, the object cloud and the
background plates."""
from __future__ import annotations

import bisect
from collections import Counter
from typing import Any, Callable

import numpy as np

from dytact_core.errors import BagError, ConfigError

from ..bag.capture import COLOR_ENCODINGS, INIT_CLOUD, camera_topics, mano_topic
from ..msg.convert import (camera_from_msgs, cloud_points, image_from_cdr, joint_state_to_mano, pointcloud_from_msg,
                           rgb_from_float, stamp_to_ns)
from ..msg.definitions import message_class
from ..msg.sync import Synchronizer
from .inputs import Inputs, input_type

REORDER_FRAMES = 4  # frames a frame may complete late and still be fitted, in stamp order
QUEUE_FRAMES = 64  # incomplete frames the synchronizer holds per topic


class FrameAssembler:
    """Contract messages -> synchronized frames, exactly as the fitting node sees them.

    Feed it CDR payloads with :meth:`add`; it returns the frames that became
    ready, as ``(Frame, mano)`` with ``mano`` side -> {global_orient,
    hand_pose, betas, transl}. Images, masks and MANO parameters are
    synchronized by stamp; the per-sequence inputs (each camera's
    ``camera_info`` and extrinsics, its background plate when `inputs` has
    them, the object cloud: the first message of each counts) may come at
    any time, and complete frames wait for them
    in a buffer of `buffer_frames`. A frame pushed out of a full buffer is
    dropped (counted) and `warn` is called with a line that says what the
    frames wait for.

    Frames come out in stamp order. A frame that completes out of order
    (published 0, 3, 1, 4, 2) is put back in place by a reorder buffer of
    `reorder_frames` (:class:`dytact_nodes.msg.sync.Synchronizer`'s
    ``reorder``), so frames come out that many frames after they completed;
    :meth:`finish` releases the rest. A frame later than that is dropped:
    counted in :attr:`dropped_frames` and :attr:`late_frames`, with a `warn`
    line.

    Parameters
    ----------
    inputs : the cameras, sides, masks and plates to synchronize
    epsilon_ns : 0 matches frames by exact stamp, > 0 within epsilon (ns)
    queue_size : incomplete frames held per topic
    buffer_frames : complete frames held while a per-sequence input is missing (>= 1)
    reorder_frames : frames a frame may complete late and still be fitted in order (>= 0;
        with `epsilon_ns`, < `queue_size`)
    warn : called with a message when a frame is dropped (buffer full, too late)
    """

    def __init__(self, inputs: Inputs, epsilon_ns: int = 0, queue_size: int = QUEUE_FRAMES, buffer_frames: int = 64,
                 reorder_frames: int = REORDER_FRAMES, warn: Callable[[str], None] | None = None) -> None:
        if not inputs.cameras:
            raise ConfigError("FrameAssembler: no cameras to synchronize")
        if not inputs.sides:
            raise ConfigError("FrameAssembler: no tracked hand (/hand/<side>/mano) to synchronize")
        if int(buffer_frames) < 1:
            raise ConfigError(f"FrameAssembler: buffer_frames must be >= 1, got {buffer_frames}")
        if int(reorder_frames) < 0:
            raise ConfigError(f"FrameAssembler: reorder_frames must be >= 0, got {reorder_frames}")
        if epsilon_ns and int(reorder_frames) >= queue_size:
            raise ConfigError(f"FrameAssembler: reorder_frames must be < queue_size ({queue_size}) with epsilon_ns, "
                              f"got {reorder_frames}")
        self.inputs = inputs
        self.buffer_frames = int(buffer_frames)
        self.warn = warn
        self.buffer_dropped = 0  # frames pushed out of a full buffer
        self.reorder_frames = int(reorder_frames)
        self.sync = Synchronizer(inputs.frame_topics(), policy="approximate" if epsilon_ns else "exact",
                                 epsilon_ns=epsilon_ns, queue_size=queue_size, reorder=self.reorder_frames)
        self.extrinsics: dict[str, Any] = {}
        self.infos: dict[str, Any] = {}  # camera -> its first CameraInfo
        self.plates: dict[str, np.ndarray] = {}  # camera -> its first background plate, (H, W, 3) uint8 RGB
        self.cloud: np.ndarray | None = None
        self.cameras: list | None = None
        self.heard: Counter[str] = Counter()  # messages received per topic
        self.dropped_frames = 0
        self.late_frames = 0  # frames dropped for completing after a newer frame had left the reorder buffer
        self.frames_out = 0
        self._pending: set[int] = set()  # stamps seen but not in a frame yet
        # Ascending: the stamps of the frames the synchronizer emitted, and of the frames counted as dropped
        # (a late message of either is a duplicate or an already counted loss, not a new one).
        self._emitted: list[int] = []
        self._lost: list[int] = []
        self._epsilon = int(epsilon_ns)
        self._last = -1  # stamp of the last frame out
        self._held: list = []  # synchronized sets waiting for calibration or the cloud
        self._camera_of = {camera_topics(c)[k]: c for c in inputs.cameras
                           for k in ("extrinsics", "camera_info", "background")}
        self._classes = {t: message_class(input_type(t)) for t in inputs.all_topics()}
        self._frame_topics = set(inputs.frame_topics())

    def waiting_for(self) -> list[str]:
        """Input topics that have not delivered a single message yet."""
        return [t for t in self.inputs.all_topics() if not self.heard[t]]

    def missing_sequence_inputs(self) -> list[str]:
        """Per-sequence topics whose message has not arrived: what held frames wait for."""
        return [t for t in self.inputs.sequence_topics() if not self.heard[t]]

    @property
    def held_frames(self) -> int:
        """Complete frames waiting for a per-sequence input."""
        return len(self._held)

    @property
    def dropped_messages(self) -> int:
        return int(sum(self.sync.drops.values()))

    def _decode(self, topic: str, data: bytes) -> Any:
        from rclpy.serialization import deserialize_message

        return deserialize_message(bytes(data), self._classes[topic])

    def add(self, topic: str, data: bytes | memoryview) -> list[tuple[Any, dict]]:
        """One message's CDR payload; returns the frames that became ready."""
        if topic not in self._classes:
            return []
        self.heard[topic] += 1
        where = f"topic {topic!r}"
        if topic in self._frame_topics:
            if topic.endswith(("/image_raw", "/mask")):
                view = image_from_cdr(data, where=where)
                stamp, payload = view.stamp_ns, np.array(view.image)
            else:
                msg = self._decode(topic, data)
                stamp = stamp_to_ns(msg.header.stamp)
                payload = joint_state_to_mano(msg, where=where) if topic.endswith("/mano") else msg
            gate = self.sync.last_emitted
            if gate is not None and stamp < gate:
                self._count_late(stamp, gate)
            elif stamp > self._last:
                self._pending.add(stamp)
            sets = self.sync.add(topic, stamp, payload)
            self._emitted += [s.stamp_ns for s in sets]
            self._held += sets
        elif topic == INIT_CLOUD:
            if self.cloud is None:
                self.cloud = pointcloud_from_msg(self._decode(topic, data), where=where)
        elif topic.endswith("/background"):
            # Latched and static, like the extrinsics: the first plate of each camera is the one.
            if self._camera_of[topic] not in self.plates:
                view = image_from_cdr(data, where=where)
                if view.encoding not in COLOR_ENCODINGS:
                    raise BagError(f"{where}: field 'encoding' is {view.encoding!r}, expected one of "
                                   f"{list(COLOR_ENCODINGS)} (a background plate is a colour image)")
                self.plates[self._camera_of[topic]] = np.array(view.image)
        elif topic.endswith("/camera_info"):
            # Calibration is per sequence: the first message of each camera counts (the fitter's cameras are fixed).
            if self._camera_of[topic] not in self.infos:
                self.infos[self._camera_of[topic]] = self._decode(topic, data)
        elif self._camera_of[topic] not in self.extrinsics:
            self.extrinsics[self._camera_of[topic]] = self._decode(topic, data)
        self._bound()
        return self._release()

    def _count_late(self, stamp: int, gate: int) -> None:
        """A message older than the last frame out of the reorder buffer: a lost frame, unless its frame
        went out already or was counted (within epsilon, for the approximate policy)."""
        for known in (self._emitted, self._lost):
            at = bisect.bisect_left(known, stamp - self._epsilon)
            if at < len(known) and known[at] <= stamp + self._epsilon:
                return
        bisect.insort(self._lost, stamp)
        self._pending.discard(stamp)
        self.late_frames += 1
        self.dropped_frames += 1
        if self.warn:
            self.warn(f"dropped the frame at {stamp} ns: it completed after the frame at {gate} ns had gone to "
                      f"the fitter, more than {self.reorder_frames} frames late ({self.late_frames} so far; "
                      "parameter reorder_frames holds more)")

    def _bound(self) -> None:
        """Drop the oldest complete frames beyond `buffer_frames` (they wait for a per-sequence input)."""
        if self._ready():
            return
        while len(self._held) > self.buffer_frames:
            s = self._held.pop(0)
            self._pending.discard(s.stamp_ns)
            self.dropped_frames += 1
            self.buffer_dropped += 1
            if self.warn:
                self.warn(f"frame buffer full ({self.buffer_frames} frames wait for "
                          f"{', '.join(self.missing_sequence_inputs())}): dropped the frame at {s.stamp_ns} ns "
                          f"({self.buffer_dropped} so far; parameter buffer_frames holds more)")

    def finish(self) -> list[tuple[Any, dict]]:
        """End of stream: the reorder buffer is released, frames still incomplete count as dropped; returns
        what became ready."""
        sets = self.sync.drain()
        self._emitted += [s.stamp_ns for s in sets]
        self._held += sets
        self._bound()
        self.sync.flush()
        out = self._release()
        self.dropped_frames += len(self._pending)
        self._pending.clear()
        return out

    def _ready(self) -> bool:
        return self.cloud is not None and all(c in self.extrinsics and c in self.infos
                                              and (c in self.plates or not self.inputs.backgrounds)
                                              for c in self.inputs.cameras)

    def _release(self) -> list[tuple[Any, dict]]:
        from dytact_core.capture import Frame

        if not self._held or not self._ready():
            return []
        if self.cameras is None:
            cameras = [camera_from_msgs(self.infos[c], self.extrinsics[c], name=c,
                                        where=f"topic {camera_topics(c)['camera_info']!r}")
                       for c in self.inputs.cameras]
            for cam in cameras:
                plate = self.plates.get(cam.name)
                if plate is not None and plate.shape[:2] != (cam.height, cam.width):
                    raise BagError(f"topic {camera_topics(cam.name)['background']!r}: background plate "
                                   f"{plate.shape[1]}x{plate.shape[0]}, camera_info says {cam.width}x{cam.height}")
            self.cameras = cameras
        out = []
        for s in self._held:
            images = [s.messages[camera_topics(c)["image_raw"]].payload for c in self.inputs.cameras]
            masks = ([s.messages[camera_topics(c)["mask"]].payload for c in self.inputs.cameras]
                     if self.inputs.masks else None)
            for cam, img in zip(self.cameras, images):
                if img.shape[:2] != (cam.height, cam.width):
                    raise BagError(f"topic {camera_topics(cam.name)['image_raw']!r} at {s.stamp_ns} ns: image "
                                   f"{img.shape[1]}x{img.shape[0]}, camera_info says {cam.width}x{cam.height}")
            mano = {side: s.messages[mano_topic(side)].payload for side in self.inputs.sides}
            # Stamps older than a complete frame can no longer complete (the synchronizer dropped them).
            older = [p for p in self._pending if p < s.stamp_ns]
            self.dropped_frames += len(older)
            self._pending.difference_update(older)
            for p in older:
                bisect.insort(self._lost, p)
            # Every stamp of the frame (they differ within epsilon for the approximate policy).
            self._pending.difference_update(m.stamp_ns for m in s.messages.values())
            self._last = s.stamp_ns
            self.frames_out += 1
            out.append((Frame(stamp_ns=int(s.stamp_ns), images=images, masks=masks), mano))
        self._held = []
        return out

    @property
    def object_points(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The object cloud as (M, 3) float64 points and (M, 3) uint8 colours or None."""
        points = cloud_points(self.cloud)
        colors = rgb_from_float(self.cloud["rgb"]) if "rgb" in (self.cloud.dtype.names or ()) else None
        return points, colors

    @property
    def backgrounds(self) -> list[np.ndarray] | None:
        """One (H, W, 3) uint8 RGB background plate per camera (in camera order), or None without plates
        (``Capture.backgrounds``); complete once a frame has been released."""
        if not self.inputs.backgrounds:
            return None
        return [self.plates[c] for c in self.inputs.cameras]
