"""Contract messages (CDR bytes) -> synchronized frames, MANO parameters, the cameras, the object cloud and the
background plates."""
from __future__ import annotations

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

    Parameters
    ----------
    inputs : the cameras, sides, masks and plates to synchronize
    epsilon_ns : 0 matches frames by exact stamp, > 0 within epsilon (ns)
    queue_size : incomplete frames held per topic
    buffer_frames : complete frames held while a per-sequence input is missing (>= 1)
    warn : called with a message when the buffer drops a frame
    """

    def __init__(self, inputs: Inputs, epsilon_ns: int = 0, queue_size: int = 64, buffer_frames: int = 64,
                 warn: Callable[[str], None] | None = None) -> None:
        if not inputs.cameras:
            raise ConfigError("FrameAssembler: no cameras to synchronize")
        if not inputs.sides:
            raise ConfigError("FrameAssembler: no tracked hand (/hand/<side>/mano) to synchronize")
        if int(buffer_frames) < 1:
            raise ConfigError(f"FrameAssembler: buffer_frames must be >= 1, got {buffer_frames}")
        self.inputs = inputs
        self.buffer_frames = int(buffer_frames)
        self.warn = warn
        self.buffer_dropped = 0  # frames pushed out of a full buffer
        self.sync = Synchronizer(inputs.frame_topics(), policy="approximate" if epsilon_ns else "exact",
                                 epsilon_ns=epsilon_ns, queue_size=queue_size)
        self.extrinsics: dict[str, Any] = {}
        self.infos: dict[str, Any] = {}  # camera -> its first CameraInfo
        self.plates: dict[str, np.ndarray] = {}  # camera -> its first background plate, (H, W, 3) uint8 RGB
        self.cloud: np.ndarray | None = None
        self.cameras: list | None = None
        self.heard: Counter[str] = Counter()  # messages received per topic
        self.dropped_frames = 0
        self.frames_out = 0
        self._pending: set[int] = set()  # stamps seen but not in a frame yet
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
            if stamp > self._last:
                self._pending.add(stamp)
            self._held += self.sync.add(topic, stamp, payload)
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
        """End of stream: frames still incomplete count as dropped; returns what became ready."""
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
            self._pending.discard(s.stamp_ns)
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
