"""The DyTact ROS pipeline: bag -> frames -> fitted surfels -> contacts -> bag.

Three stages hold all the work, with no ROS node in them, so the live nodes
and the offline path run the same code on the same bytes:

- :class:`FrameAssembler`: contract messages (CDR bytes) -> synchronized
  frames and MANO parameters, the cameras and the object cloud; counts the
  frames that cannot be synchronized;
- :class:`FitStage`: frames -> :class:`dytact_core.stream.StreamingFitter`
  -> per-frame surfel clouds and per-window diagnostics;
- :class:`ContactStage`: a frame's hand and object surfel clouds ->
  instant contacts, the accumulated map and markers.

:func:`process` runs them over a bag directly, without DDS (deterministic);
:func:`replay` runs the player, fitting, contact and recorder nodes over
real DDS, in one process with a multi-threaded executor or one process per
node. Both write the same topics and, for the same configuration, the same
contacts. Time is integer nanoseconds.
"""
from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from dytact_core.errors import BagError, ConfigError
from dytact_core.paths import atomic_output

from .bag import BagReader, BagWriter
from .capture_bag import INIT_CLOUD, camera_topics, mano_topic
from .convert import camera_from_msgs, contact_markers, image_from_cdr, joint_state_to_mano, pointcloud_from_msg
from .messages import (
    CONFIG_METADATA,
    CONTACT_ACCUMULATED,
    CONTACT_CONFIG,
    CONTACT_INSTANT,
    CONTACT_MARKERS,
    DIAGNOSTICS,
    FIT_CONFIG,
    HAND_MESH,
    OBJECT_POSES,
    SURFELS_HAND,
    SURFELS_OBJECT,
    accumulated_msg,
    config_msg,
    diagnostics_msg,
    hand_mesh_msg,
    progress_text,
    hand_meshes_from_msg,
    hand_surfels_from_msg,
    instant_msg,
    object_surfels_from_msg,
    poses_msg,
    surfel_msgs,
    window_values,
)
from .msgdefs import message_class
from .sync import Synchronizer

_IMAGE = re.compile(r"^/capture/([A-Za-z][A-Za-z0-9_]*)/image_raw$")
_MANO = re.compile(r"^/hand/(left|right)/mano$")
_NAT = re.compile(r"(\d+)")


def _natural(name: str) -> list:
    return [int(p) if p.isdigit() else p for p in _NAT.split(name)]


@dataclass(frozen=True)
class Inputs:
    """Which contract inputs a stream has: camera names (in order), hand sides, masks or not."""

    cameras: tuple[str, ...]
    sides: tuple[str, ...]
    masks: bool

    @classmethod
    def from_topics(cls, topics: Iterable[str], masks: str = "auto") -> "Inputs":
        """Discover the inputs from topic names; `masks` is "auto" (use them if every camera has one), "on", "off"."""
        topics = set(topics)
        cams = tuple(sorted((m.group(1) for t in topics if (m := _IMAGE.match(t))), key=_natural))
        sides = tuple(sorted(m.group(1) for t in topics if (m := _MANO.match(t))))
        if masks not in ("auto", "on", "off"):
            raise ConfigError(f"inputs: masks must be auto|on|off, got {masks!r}")
        use = masks == "on" or (masks == "auto" and bool(cams) and all(camera_topics(c)["mask"] in topics
                                                                          for c in cams))
        return cls(cams, sides, use)

    def frame_topics(self) -> list[str]:
        """The per-frame topics that one synchronized frame needs."""
        kinds = ("image_raw", "mask") if self.masks else ("image_raw",)
        return [camera_topics(c)[k] for c in self.cameras for k in kinds] + [mano_topic(s) for s in self.sides]

    def sequence_topics(self) -> list[str]:
        """The per-sequence inputs: each camera's calibration and extrinsics, the object cloud. One
        message of each is enough (a bag repeats ``camera_info`` with every frame; the first counts)."""
        return ([camera_topics(c)[k] for c in self.cameras for k in ("camera_info", "extrinsics")]
                + [INIT_CLOUD])

    def all_topics(self) -> list[str]:
        return self.frame_topics() + self.sequence_topics()


_TYPES = {
    "image_raw": "sensor_msgs/msg/Image", "mask": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo", "extrinsics": "geometry_msgs/msg/TransformStamped",
    "mano": "sensor_msgs/msg/JointState", "init_cloud": "sensor_msgs/msg/PointCloud2",
}


def input_type(topic: str) -> str:
    """The contract's message type of an input topic."""
    return _TYPES[topic.rsplit("/", 1)[1]]


# ---------------------------------------------------------------------------
# frames
# ---------------------------------------------------------------------------
class FrameAssembler:
    """Contract messages -> synchronized frames, exactly as the fitting node sees them.

    Feed it CDR payloads with :meth:`add`; it returns the frames that became
    ready, as ``(Frame, mano)`` with ``mano`` side -> {global_orient,
    hand_pose, betas, transl}. Images, masks and MANO parameters are
    synchronized by stamp; the per-sequence inputs (each camera's
    ``camera_info`` and extrinsics, the object cloud: the first message of
    each counts) may come at any time, and complete frames wait for them
    in a buffer of `buffer_frames`. A frame pushed out of a full buffer is
    dropped (counted) and `warn` is called with a line that says what the
    frames wait for.

    Parameters
    ----------
    inputs : the cameras, sides and masks to synchronize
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
        self.cloud: np.ndarray | None = None
        self.cameras: list | None = None
        self.heard: Counter[str] = Counter()  # messages received per topic
        self.dropped_frames = 0
        self.frames_out = 0
        self._pending: set[int] = set()  # stamps seen but not in a frame yet
        self._last = -1  # stamp of the last frame out
        self._held: list = []  # synchronized sets waiting for calibration or the cloud
        self._camera_of = {camera_topics(c)[k]: c for c in inputs.cameras for k in ("extrinsics", "camera_info")}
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
                stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
                payload = joint_state_to_mano(msg, where=where) if topic.endswith("/mano") else msg
            if stamp > self._last:
                self._pending.add(stamp)
            self._held += self.sync.add(topic, stamp, payload)
        elif topic == INIT_CLOUD:
            if self.cloud is None:
                self.cloud = pointcloud_from_msg(self._decode(topic, data), where=where)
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
        return self.cloud is not None and all(c in self.extrinsics and c in self.infos for c in self.inputs.cameras)

    def _release(self) -> list[tuple[Any, dict]]:
        from dytact_core.capture import Frame

        if not self._held or not self._ready():
            return []
        if self.cameras is None:
            self.cameras = [camera_from_msgs(self.infos[c], self.extrinsics[c], name=c,
                                             where=f"topic {camera_topics(c)['camera_info']!r}")
                            for c in self.inputs.cameras]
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
        from .convert import rgb_from_float

        points = np.stack([self.cloud[k].astype(np.float64) for k in "xyz"], axis=1)
        colors = rgb_from_float(self.cloud["rgb"]) if "rgb" in (self.cloud.dtype.names or ()) else None
        return points, colors


# ---------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------
@dataclass
class Published:
    """What a stage wants sent: (topic, message, stamp_ns) in order."""

    messages: list[tuple[str, Any, int]] = field(default_factory=list)

    def add(self, topic: str, msg: Any, stamp_ns: int) -> None:
        self.messages.append((topic, msg, int(stamp_ns)))


class FitStage:
    """Frames -> StreamingFitter -> surfel clouds per final frame and diagnostics per window.

    Parameters
    ----------
    config : FitConfig (window >= 1)
    on_window : called with a one-line progress text after each fitted window
    on_progress : called while a window fits, every `log_every` steps, with
        :func:`dytact_core.stream.progress_values` plus ``window`` (its number)
    """

    def __init__(self, config: Any, on_window: Callable[[str], None] | None = None,
                 on_progress: Callable[[dict], None] | None = None) -> None:
        if config.window < 1:
            raise ConfigError(f"fit stage: window must be >= 1 for a stream, got {config.window}")
        self.config = config
        self.on_window = on_window
        self.on_progress = on_progress
        self.fitter = None
        self.stamps: list[int] = []
        self.reported = 0
        self.frames_published = 0
        self.last_stamp = 0

    def add(self, frame: Any, mano: dict, assembler: FrameAssembler) -> Published:
        from dytact_core.stream import StreamingFitter

        if self.fitter is None:
            points, colors = assembler.object_points
            self.fitter = StreamingFitter(assembler.cameras, points, colors, self.config, source="stream",
                                          on_progress=self._progress if self.on_progress else None)
        self.stamps.append(int(frame.stamp_ns))
        return self._publish(self.fitter.add_frame(frame, mano), assembler)

    def finish(self, assembler: FrameAssembler) -> Published:
        if self.fitter is None:
            return Published()
        return self._publish(self.fitter.finish(), assembler)

    def cancel(self) -> None:
        """Stop a fit in progress (from another thread): the fitting call raises FitError."""
        if self.fitter is not None:
            self.fitter.cancel()

    def _progress(self, values: dict) -> None:
        self.on_progress({**values, "window": len(self.fitter.reports) + 1})

    def _publish(self, results: list, assembler: FrameAssembler) -> Published:
        import torch

        out = Published()
        for report in self.fitter.reports[self.reported:]:
            self.reported += 1
            values = window_values(report, self.reported, len(self.stamps), assembler.dropped_frames,
                                   assembler.dropped_messages)
            text = (f"window {self.reported}: frames {report.start}-{report.stop - 1}, "
                    f"{report.seconds:.1f} s, loss {values['loss']}, psnr {values['psnr']}, "
                    f"{report.surfels} surfels, {assembler.dropped_frames} frames dropped")
            if self.on_window:
                self.on_window(text)
            out.add(DIAGNOSTICS, diagnostics_msg(values, self.stamps[report.stop - 1], text,
                                                 level=1 if assembler.dropped_frames else 0),
                    self.stamps[report.stop - 1])
        for r in results:
            model = self.fitter.state.model
            hand, obj = surfel_msgs(r.surfels, r.stamp_ns)
            out.add(SURFELS_HAND, hand, r.stamp_ns)
            out.add(SURFELS_OBJECT, obj, r.stamp_ns)
            out.add(HAND_MESH, hand_mesh_msg(r.meshes, r.stamp_ns), r.stamp_ns)
            with torch.no_grad():
                poses = np.stack([o.pose_matrix(r.index).double().numpy() for o in model.objects])
            out.add(OBJECT_POSES, poses_msg(poses, r.stamp_ns), r.stamp_ns)
            self.frames_published += 1
            self.last_stamp = r.stamp_ns
        return out


# ---------------------------------------------------------------------------
# contacts
# ---------------------------------------------------------------------------
class ContactStage:
    """A frame's surfel clouds -> instant contacts, the accumulated map and markers.

    The hand cloud carries each surfel's side and face, so the accumulated
    map attaches to the template through the same binding as in the model.

    Parameters
    ----------
    tau : contact threshold, metres
    hand_model, mano_dir : which template the fitting node bound the surfels to
    readout, readout_extent, readout_min_opacity, hand_readout : as in FitConfig;
        hand_readout "mesh" reads the hand side from ``/dytact/hand/mesh``
        (six samples per template face), "surfels" from the hand surfel cloud
    """

    def __init__(self, tau: float = 0.004, hand_model: str = "procedural", mano_dir: str | None = None,
                 readout: str = "disks", readout_extent: float = 1.0, readout_min_opacity: float = 0.0,
                 hand_readout: str = "mesh") -> None:
        if not tau > 0:
            raise ConfigError(f"contact stage: tau must be positive, got {tau}")
        if readout not in ("centres", "disks"):
            raise ConfigError(f"contact stage: readout must be 'centres' or 'disks', got {readout!r}")
        if hand_readout not in ("mesh", "surfels"):
            raise ConfigError(f"contact stage: hand_readout must be 'mesh' or 'surfels', got {hand_readout!r}")
        self.hand_readout = hand_readout
        self.tau = float(tau)
        self.readout = (readout, float(readout_extent), float(readout_min_opacity))
        self.hand_model = hand_model
        self.mano_dir = mano_dir
        self.accumulators: dict = {}
        self.canonical: dict[str, np.ndarray] = {}
        self.frames = 0
        self.last_stamp = 0

    def settings(self) -> dict[str, Any]:
        """What the contacts depend on, for ``/dytact/contact/config``."""
        readout, extent, min_opacity = self.readout
        return {"tau": self.tau, "hand_model": self.hand_model, "readout": readout, "readout_extent": extent,
                "readout_min_opacity": min_opacity, "hand_readout": self.hand_readout}

    def _accumulator(self, side: str):
        from dytact_core.contact import ContactAccumulator
        from dytact_core.evaluate import canonical_hand

        if side not in self.accumulators:
            verts, faces = canonical_hand(side, self.hand_model, self.mano_dir)
            self.canonical[side] = verts
            self.accumulators[side] = ContactAccumulator(faces, verts.shape[0], side)
        return self.accumulators[side]

    @property
    def inputs(self) -> tuple[str, ...]:
        """The topics one frame's contacts need."""
        return (SURFELS_HAND, SURFELS_OBJECT) + ((HAND_MESH,) if self.hand_readout == "mesh" else ())

    def _mesh_points(self, meshes: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        from dytact_core.contact import face_samples

        out = {}
        for side, verts in meshes.items():
            faces = self._accumulator(side).faces
            if len(verts) != self.canonical[side].shape[0]:
                raise BagError(f"{HAND_MESH}: hand {side!r} has {len(verts)} vertices, the {self.hand_model} "
                               f"template {self.canonical[side].shape[0]}")
            pts, normals, fid = face_samples(verts, faces)
            out[side] = {"positions": pts, "normals": normals, "face_id": fid}
        return out

    def add(self, hand_msg: Any, object_msg: Any, stamp_ns: int, mesh_msg: Any = None) -> tuple[Published, dict]:
        """One frame; returns the messages to publish and side -> InstantContact.
        `mesh_msg` (``/dytact/hand/mesh``) is needed with hand_readout "mesh"."""
        from dytact_core.contact import instant_contacts
        from dytact_core.pipeline import object_surface

        if self.hand_readout == "mesh":
            if mesh_msg is None:
                raise BagError(f"contact stage: hand_readout 'mesh' needs {HAND_MESH} at {stamp_ns} ns")
            hands = self._mesh_points(hand_meshes_from_msg(mesh_msg))
        else:
            hands = hand_surfels_from_msg(hand_msg)
        o = object_surfels_from_msg(object_msg)
        readout, extent, min_opacity = self.readout
        surface = object_surface(o["positions"], o["normals"], o["scales"], o["opacity"], readout, extent, min_opacity)
        contacts = {}
        for side, h in hands.items():
            contact, values = instant_contacts(h["positions"], h["normals"], h["face_id"], surface.centres, side=side,
                                               stamp_ns=stamp_ns, tau=self.tau, object_normals=surface.normals,
                                               object_radii=surface.radii)
            self._accumulator(side).add(h["face_id"], values)
            contacts[side] = contact
        self.frames += 1
        self.last_stamp = int(stamp_ns)
        out = Published()
        out.add(CONTACT_INSTANT, instant_msg(contacts, stamp_ns), stamp_ns)
        out.add(CONTACT_ACCUMULATED, accumulated_msg(self.accumulated, self.canonical, stamp_ns), stamp_ns)
        points = np.concatenate([c.positions for c in contacts.values()] or [np.zeros((0, 3))])
        values = np.concatenate([c.value for c in contacts.values()] or [np.zeros(0)])
        out.add(CONTACT_MARKERS, contact_markers(points, values, stamp_ns), stamp_ns)
        return out, contacts

    @property
    def accumulated(self) -> dict:
        return {side: acc.result() for side, acc in self.accumulators.items()}


# ---------------------------------------------------------------------------
# offline
# ---------------------------------------------------------------------------
@dataclass
class RunSummary:
    """What a run produced, read back from its output bag."""

    out: Path
    frames: int
    stamps_ns: list[int]
    contact_points: list[int]
    windows: list[dict[str, str]]
    dropped_frames: int
    seconds: float
    node_reports: dict[str, str] = field(default_factory=dict)  # node -> what it reported as lost (replay)

    def lines(self) -> list[str]:
        fit = [float(w["seconds"]) for w in self.windows]
        mean = f"{np.mean(fit):.1f}" if fit else "-"
        out = [f"{self.frames} frames, {len(self.windows)} windows (mean fit {mean} s per window), "
               f"{sum(self.contact_points)} contact points, {self.dropped_frames} frames dropped, "
               f"{self.seconds:.1f} s -> {self.out}"]
        out += [f"{node} reported {what}" for node, what in sorted(self.node_reports.items())]
        return out


def input_frames(bag: str | Path) -> int:
    """Frames the bag offers: the most messages on any one tracked hand's MANO topic
    (every frame carries one per hand)."""
    with BagReader(bag) as reader:
        inputs = bag_inputs(reader)
        counts = {t: 0 for t in (mano_topic(side) for side in inputs.sides)}
        for m in reader.messages(list(counts)):
            counts[m.topic] += 1
    return max(counts.values(), default=0)


def summarize(out: str | Path, seconds: float, expected_frames: int | None = None) -> RunSummary:
    """Read a run's output bag back: frames, contact counts, window diagnostics.

    Frames dropped are the most any window reported, or, when more, the input
    frames (`expected_frames`) that never reached the output: a fitting node
    that got no complete frame reports no window at all."""
    from .messages import diagnostics_values, instant_from_msg

    stamps, counts, windows = [], [], []
    with BagReader(out) as reader:
        for m in reader.decoded([CONTACT_INSTANT, DIAGNOSTICS]):
            if m.topic == CONTACT_INSTANT:
                stamps.append(m.log_time_ns)
                counts.append(len(instant_from_msg(m.msg)))
            else:
                windows += diagnostics_values(m.msg)
    dropped = max([int(w["dropped_frames"]) for w in windows] + [0])
    if expected_frames is not None:
        dropped = max(dropped, expected_frames - len(stamps))
    return RunSummary(Path(out), len(stamps), stamps, counts, windows, dropped, seconds)


def bag_inputs(reader: BagReader, masks: str = "auto") -> Inputs:
    """The contract inputs present in a bag, or a BagError naming what is missing."""
    inputs = Inputs.from_topics(reader.topics, masks)
    if not inputs.cameras:
        raise BagError(f"{reader.path}: no /capture/<cam>/image_raw topics (have {sorted(reader.topics)})")
    if not inputs.sides:
        raise BagError(f"{reader.path}: no /hand/<side>/mano topics (have {sorted(reader.topics)})")
    missing = [t for t in inputs.all_topics() if t not in reader.topics]
    if missing:
        raise BagError(f"{reader.path}: missing input topic(s) {missing}")
    return inputs


PROGRESS_PERIOD_S = 10.0  # seconds between `process`'s progress lines while a window fits


def progress_lines(log: Callable[[str], None], period: float) -> Callable[[dict], None]:
    """An `on_progress` for :class:`FitStage` that logs a line (step, loss, PSNR, ETA) every `period` seconds."""
    last = [time.monotonic()]

    def report(values: dict) -> None:
        now = time.monotonic()
        if now - last[0] >= period and values["step"] < values["iterations"]:
            last[0] = now
            log(progress_text(values))
    return report


def _refuse_output(out: Path) -> None:
    """`process` and `replay` never replace an output (they have no --overwrite)."""
    if out.exists() or out.is_symlink():
        raise BagError(f"{out}: output exists already, not overwriting (remove it first)")


def process(
    bag: str | Path,
    out: str | Path,
    config: Any,
    tau: float | None = None,
    log: Callable[[str], None] = print,
    epsilon_ns: int = 0,
) -> RunSummary:
    """Run the pipeline over `bag` without DDS and write the output topics to `out` (.mcap).

    The same stages as the nodes, on the same bytes, in the bag's order:
    deterministic for a fixed configuration (seed, threads). `out` must
    not exist; it is written beside itself and renamed into place when
    complete, so a failure leaves nothing that blocks a rerun.
    """
    t0 = time.perf_counter()
    out = Path(out)
    _refuse_output(out)
    contact = ContactStage(config.tau if tau is None else tau, config.hand_model, config.mano_dir,
                           config.readout, config.readout_extent, config.readout_min_opacity, config.hand_readout)
    fit = FitStage(config, on_window=log, on_progress=progress_lines(log, PROGRESS_PERIOD_S))
    with atomic_output(out, inputs=[bag]) as staged, BagReader(bag) as reader, BagWriter(staged) as writer:
        inputs = bag_inputs(reader)
        assembler = FrameAssembler(inputs, epsilon_ns=epsilon_ns)
        log(f"process {bag}: {len(inputs.cameras)} cameras, hands {list(inputs.sides)}, "
            f"masks {'on' if inputs.masks else 'off'}, preset {config.preset}, {config.iterations} steps, "
            f"window {config.window} stride {config.stride or config.window}")

        def emit(published: Published) -> None:
            pending = {}
            for topic, msg, stamp in published.messages:
                writer.write(topic, msg, stamp)
                if topic in contact.inputs:
                    pending[topic] = msg
                    if len(pending) == len(contact.inputs):
                        more, _ = contact.add(pending[SURFELS_HAND], pending[SURFELS_OBJECT], stamp,
                                              pending.get(HAND_MESH))
                        for t, m, s in more.messages:
                            writer.write(t, m, s)
                        pending = {}

        for side in inputs.sides:
            writer.add_topic(mano_topic(side), input_type(mano_topic(side)))
        configs = {FIT_CONFIG: config.to_dict(), CONTACT_CONFIG: contact.settings()}
        first = True
        for m in reader.messages(inputs.all_topics()):
            if first:  # the settings, latched, at the start of the stream
                for topic, values in configs.items():
                    writer.write(topic, config_msg(values), m.log_time_ns)
                    writer.add_metadata(CONFIG_METADATA[topic], {"json": config_msg(values).data})
                first = False
            if _MANO.match(m.topic):
                # The tracked hand poses go to the output too, so that it is self-contained.
                writer.write_raw(m.topic, bytes(m.data), m.log_time_ns)
            for frame, mano in assembler.add(m.topic, m.data):
                emit(fit.add(frame, mano, assembler))
        for frame, mano in assembler.finish():
            emit(fit.add(frame, mano, assembler))
        emit(fit.finish(assembler))
        if not fit.frames_published:
            raise BagError(f"{bag}: no complete frame (waiting for {assembler.waiting_for()})")
    return summarize(out, time.perf_counter() - t0, input_frames(bag))


# ---------------------------------------------------------------------------
# over DDS
# ---------------------------------------------------------------------------
def replay_arguments(config: Any, bag: str | Path, out: str | Path, tau: float | None = None,
                     rate: float = 1.0) -> dict[str, Any]:
    """The launch arguments (:data:`dytact_nodes.wiring.ARGUMENTS`) that run `config` over `bag` into `out`."""
    return {
        "bag": str(bag), "out": str(out), "record": True, "rate": float(rate), "preset": config.preset,
        "iterations": config.iterations, "window": config.window, "stride": config.stride, "device": config.device,
        "mano_dir": config.mano_dir or "", "seed": config.seed, "threads": config.threads,
        "overrides": _overrides_json(config), "tau": float(config.tau if tau is None else tau),
        "readout": config.readout, "readout_extent": float(config.readout_extent),
        "readout_min_opacity": float(config.readout_min_opacity), "hand_readout": config.hand_readout,
    }


def _overrides_json(config: Any) -> str:
    """The fields of `config` that differ from its preset (besides the node's own parameters), as JSON."""
    import json

    from dytact_core.fit import preset

    base = preset(config.preset).to_dict()
    mine = config.to_dict()
    own = {"preset", "iterations", "window", "stride", "device", "mano_dir", "hand_model", "seed", "threads"}
    diff = {}
    for key, value in mine.items():
        if key in own:
            continue
        if isinstance(value, dict):
            diff.update({f"{key}.{k}": v for k, v in value.items() if base[key].get(k) != v})
        elif base[key] != value:
            diff[key] = value
    return json.dumps(diff, sort_keys=True)


def _ros_args(params: dict[str, Any]) -> list[str]:
    import json

    args = ["--ros-args"]
    for key, value in params.items():
        text = json.dumps(value) if isinstance(value, (list, bool)) else str(value)
        if isinstance(value, str):
            # YAML would turn "on"/"off"/"" into booleans or null: quote every string.
            text = "'" + value.replace("'", "''") + "'"
        args += ["-p", f"{key}:={text}"]
    return args


def replay(
    bag: str | Path,
    out: str | Path,
    config: Any,
    tau: float | None = None,
    rate: float = 1.0,
    processes: bool = False,
    timeout: float = 3600.0,
    log: Callable[[str], None] = print,
) -> RunSummary:
    """Play `bag` to the fitting and contact nodes over DDS and record their outputs to `out`.

    One process with a MultiThreadedExecutor, or (``processes``) one
    process per node, with the parameters the launch file gives them
    (:func:`dytact_nodes.wiring.node_parameters` of :func:`replay_arguments`):
    the player starts once the other nodes have said they are ready
    (:mod:`dytact_nodes.ready`). Returns when the recorder has the whole
    stream (the end-of-stream signals have passed through every node) or
    raises :class:`BagError` after `timeout` seconds, or as soon as a node
    fails (a node that lost frames still passes the stream on; the summary
    counts them and names the nodes that reported it). The recorder writes `out` as
    it goes; a run that fails or times out removes it, so nothing blocks a
    rerun, and one stopped with Ctrl-C keeps it, readable, with its summary.

    Raises
    ------
    ConfigError
        `rate` or `timeout` is not a finite number > 0; before anything starts.
    BagError
        `out` exists, the bag lacks an input, or the run fails or times out.
    """
    t0 = time.perf_counter()
    for name, value in (("rate", rate), ("timeout", timeout)):
        if not math.isfinite(value) or value <= 0:
            raise ConfigError(f"replay: --{name} {value!r} must be a finite number > 0")
    out = Path(out)
    _refuse_output(out)
    from .wiring import node_parameters

    with BagReader(bag) as reader:
        inputs = bag_inputs(reader)
    params = node_parameters(replay_arguments(config, bag, out, tau, rate))
    log(f"replay {bag}: {len(inputs.cameras)} cameras, hands {list(inputs.sides)}, preset {config.preset}, "
        f"{config.iterations} steps, window {config.window} stride {config.stride or config.window}, "
        f"{'one process per node' if processes else 'one process'}")
    try:
        if processes:
            reported = _replay_processes(params, timeout, log)
        else:
            reported = _replay_one_process(params, timeout, log)
    except KeyboardInterrupt:
        raise  # stopped on purpose: the recorder closed the bag, what it has stays readable
    except Exception:
        # `out` did not exist before the run: whatever is there now is this run's partial bag.
        if out.is_dir() and not out.is_symlink():
            shutil.rmtree(out, ignore_errors=True)
        else:
            out.unlink(missing_ok=True)
        raise
    summary = summarize(out, time.perf_counter() - t0, input_frames(bag))
    summary.node_reports = reported
    return summary


def _replay_one_process(params: dict[str, dict], timeout: float, log: Callable[[str], None]) -> dict[str, str]:
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from dytact_core.errors import FitError

    from .contact_node import ContactNode
    from .fit_node import FitNode
    from .node_base import to_parameter
    from .player import PlayerNode
    from .recorder import RecorderNode

    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = []
    executor = None
    try:
        def overrides(p: dict) -> list:
            return [to_parameter(k, v) for k, v in p.items()]

        # In the launch file's order; the player waits until the others say they are ready.
        recorder = RecorderNode(context=context, parameter_overrides=overrides(params["record"]))
        nodes.append(recorder)
        nodes.append(ContactNode(context=context, parameter_overrides=overrides(params["contact"])))
        fit = FitNode(context=context, parameter_overrides=overrides(params["fit"]), on_window=log)
        nodes.append(fit)
        player = PlayerNode(context=context, parameter_overrides=overrides(params["play"]))
        nodes.append(player)
        executor = MultiThreadedExecutor(num_threads=4, context=context)
        for node in nodes:
            executor.add_node(node)
        deadline = time.monotonic() + timeout
        while not recorder.done.is_set():
            if not context.ok():
                raise KeyboardInterrupt  # Ctrl-C or SIGTERM: rclpy's handler shut the context down
            if time.monotonic() > deadline:
                raise BagError(f"replay: no end of stream after {timeout:.0f} s "
                               f"(recorder has {recorder.count} messages)")
            executor.spin_once(timeout_sec=0.1)
            if fit.error:
                raise FitError(f"replay: the fitting node failed: {fit.error}")
            failed = [node for node in nodes if node.error]
            if failed:
                raise BagError(f"replay: the {failed[0].get_name()} node failed: {failed[0].error}")
            if player.failure:
                raise BagError(f"replay: {player.failure}")
        return {node.get_name(): node.failure for node in nodes if node.failure}
    finally:
        # The recorder first: whatever happens to the others, its bag gets its summary.
        for node in nodes:
            node.close()
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        for node in nodes:
            node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)


def node_command(name: str, params: dict[str, Any]) -> list[str]:
    """The command line that runs node `name` (play, fit, contact, record) with `params`."""
    return [sys.executable, "-m", "dytact_nodes.cli", "node", name, *_ros_args(params)]


def _replay_processes(params: dict[str, dict], timeout: float, log: Callable[[str], None]) -> dict[str, str]:
    """Start the nodes in the launch file's order, wait for the recorder; fail fast when a node fails.

    Exit code 1 of the fitting or contact node means it lost frames but
    passed the stream on: the run goes on, and the node is reported. Any
    other failure (the player not getting the nodes ready, a node refusing
    its parameters) ends the run with a BagError naming the node."""
    from .wiring import NODE_NAMES, START_ORDER

    procs: dict[str, subprocess.Popen] = {}
    reported: dict[str, str] = {}
    try:
        for name in START_ORDER:
            procs[name] = subprocess.Popen(node_command(name, params[name]))
        deadline = time.monotonic() + timeout
        while procs["record"].poll() is None:
            for name, p in procs.items():
                code = p.poll()
                if code in (None, 0) or name in reported:
                    continue
                if code == 1 and name in ("fit", "contact"):
                    reported[NODE_NAMES[name]] = "lost frames (exit 1; its log says which)"
                    continue
                raise BagError(f"replay --processes: the {NODE_NAMES[name]} node exited with code {code} "
                               "(its log is above)")
            if time.monotonic() > deadline:
                raise BagError(f"replay --processes: the recorder saw no end of stream after {timeout:.0f} s")
            time.sleep(0.1)
        code = procs["record"].returncode
        if code not in (0, 1):
            raise BagError(f"replay --processes: the recorder exited with code {code}")
        if code == 1:
            reported[NODE_NAMES["record"]] = "an incomplete stream (exit 1; its log says what)"
        for name, p in procs.items():
            try:
                code = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                raise BagError(f"replay --processes: the {NODE_NAMES[name]} node did not exit after the stream "
                               "ended") from None
            if code == 1 and name in ("fit", "contact"):
                reported.setdefault(NODE_NAMES[name], "lost frames (exit 1; its log says which)")
            elif code != 0 and name != "record":
                raise BagError(f"replay --processes: the {NODE_NAMES[name]} node exited with code {code}")
        return reported
    finally:
        _stop(procs.values())


def _stop(procs: Iterable[subprocess.Popen], grace: float = 5.0) -> None:
    """SIGINT every process still running, then SIGKILL what does not exit within `grace` seconds."""
    import signal

    procs = [p for p in procs if p.poll() is None]
    for p in procs:
        p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=grace)


__all__ = ["ContactStage", "FitStage", "FrameAssembler", "Inputs", "RunSummary", "bag_inputs", "node_command",
           "process", "replay", "replay_arguments", "summarize"]
