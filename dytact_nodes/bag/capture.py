"""Capture folder <-> bag, losslessly, under the DyTact topic contract (bags/README.md).

A capture becomes, at each frame stamp (log time = header stamp = capture time):

- ``/capture/<cam>/camera_info`` (CameraInfo) and ``/capture/<cam>/image_raw`` (rgb8)
  for every camera, ``/capture/<cam>/mask`` (mono8) when the capture has masks;
- ``/hand/<side>/mano`` (JointState) for every tracked hand;

and once, at the first stamp, the latched ``/capture/<cam>/extrinsics``
(TransformStamped world -> ``<cam>_optical_frame``), ``/object/init_cloud``
(PointCloud2 x y z float64 + rgb) and ``/tf_static`` (all camera frames),
and the latched ``/capture/<cam>/background`` (rgb8, the camera's background
plate) when the capture has plates.

What the topics cannot carry goes into the MCAP file itself:

- metadata record ``dytact/capture``: the capture's ``meta``, camera order, the
  exact calibration (a quaternion loses the last bit of R), and the dtypes of
  the MANO arrays, so that reading back gives the same arrays bit for bit;
- attachments ``gt.npz``, ``gt/heldout_cameras.json``, ``gt/heldout/...png``
  and ``gt/heldout_masks/...png``: the ground-truth files of the capture
  folder, byte for byte (held-out views are not part of the topic contract,
  so a player does not publish them).

Reading groups messages into frames with the exact-stamp
:class:`~dytact_nodes.msg.sync.Synchronizer` (``epsilon_ns > 0`` switches to
approximate matching for bags from other recorders); incomplete frames are
counted, logged skips.
"""
from __future__ import annotations

import json
import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from dytact_core.cameras import Camera
from dytact_core.errors import BagError, CaptureError, DytactError
from dytact_core.jsonio import loads_json
from dytact_core.paths import atomic_output, check_component, check_relative, read_json_object

from ..msg.convert import (
    camera_from_msgs,
    camera_info_msg,
    cloud_points,
    extrinsics_msg,
    image_from_cdr,
    image_to_msg,
    joint_state_to_mano,
    mano_to_joint_state,
    optical_frame,
    pointcloud_from_msg,
    pointcloud_to_msg,
    rgb_from_float,
    rgb_to_float,
    stamp_to_ns,
    tf_message_cdr,
)
from ..msg.definitions import TF_MESSAGE
from ..msg.frames import TF_STATIC
from ..msg.sync import Synchronizer
from .mcap import BagReader, BagWriter, bag_kind

log = logging.getLogger(__name__)

CAPTURE_RECORD = "dytact/capture"
BAG_FORMAT_VERSION = "1"
INIT_CLOUD = "/object/init_cloud"
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
IMAGE_TOPIC = re.compile(r"^/capture/([^/]+)/image_raw$")
MANO_TOPIC = re.compile(r"^/hand/(left|right)/mano$")
MANO_KEYS = ("global_orient", "hand_pose", "betas", "transl")
# Message type of each contract topic, by its last name component.
_CONTRACT_TYPES = {
    "image_raw": "sensor_msgs/msg/Image",
    "mask": "sensor_msgs/msg/Image",
    "background": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "extrinsics": "geometry_msgs/msg/TransformStamped",
    "mano": "sensor_msgs/msg/JointState",
    "init_cloud": "sensor_msgs/msg/PointCloud2",
}
# What a topic under a contract prefix that ends in a contract kind must look like: one camera
# (or side) between them. Anything else (`/capture/../../evil/image_raw`) would be passed over.
_CAMERA_KIND = re.compile(r"^/capture/.*/(image_raw|mask|camera_info|extrinsics|background)$")
_CAMERA_TOPIC = re.compile(r"^/capture/([^/]+)/(image_raw|mask|camera_info|extrinsics|background)$")
_MANO_KIND = re.compile(r"^/hand/.*/mano$")
COLOR_ENCODINGS = ("rgb8", "bgr8")
MASK_ENCODINGS = ("mono8",)


def camera_topics(name: str) -> dict[str, str]:
    """Topic names of one camera."""
    base = f"/capture/{name}"
    return {k: f"{base}/{k}" for k in ("image_raw", "camera_info", "mask", "extrinsics", "background")}


def mano_topic(side: str) -> str:
    return f"/hand/{side}/mano"


def contract_type(topic: str) -> str:
    """The message type the topic contract gives an input topic (by its last name component)."""
    return _CONTRACT_TYPES[topic.rsplit("/", 1)[1]]


def check_contract_topics(topics: Mapping[str, Any], where: str, wanted: Iterable[str] | None = None) -> None:
    """Refuse topics that break the contract before any message is read: the one check of
    ``bag to-capture``, ``process``, ``replay`` and the bag summaries.

    Parameters
    ----------
    topics : topic name -> its info (with ``type_name``), as :attr:`BagReader.topics`
    where : the bag, for the message
    wanted : the contract topics whose type is checked (default: every contract topic present)

    Raises
    ------
    BagError naming the topic when a topic under ``/capture/`` ending in a
    camera kind (``image_raw``, ``mask``, ``camera_info``, ``extrinsics``, ``background``)
    does not name exactly one camera by a plain name, when one under
    ``/hand/`` ending in ``mano`` is not ``/hand/left/mano`` or
    ``/hand/right/mano`` (either would be passed over: a camera or a hand
    would silently disappear), or when a contract topic has another
    message type than the contract's (``std_msgs/msg/String`` images).
    """
    # Image topics first: a camera is named by its image_raw topic.
    for topic in sorted(topics, key=lambda t: (not t.endswith("/image_raw"), t)):
        if _CAMERA_KIND.match(topic):
            m = _CAMERA_TOPIC.match(topic)
            if not m:
                raise BagError(f"{where}: topic {topic!r} does not name one camera: expected "
                               f"/capture/<cam>/{topic.rsplit('/', 1)[1]}")
            # A camera name becomes the folder of its images in a capture.
            check_component(m.group(1), f"{where}: topic {topic!r}", "camera name", BagError)
        elif _MANO_KIND.match(topic) and not MANO_TOPIC.match(topic):
            raise BagError(f"{where}: topic {topic!r} does not name a hand: expected /hand/left/mano or "
                           "/hand/right/mano")
    present = [t for t in topics if _CAMERA_TOPIC.match(t) or MANO_TOPIC.match(t) or t == INIT_CLOUD]
    for topic in sorted(present if wanted is None else set(wanted) & set(topics)):
        expected = contract_type(topic)
        if topics[topic].type_name != expected:
            raise BagError(f"{where}: topic {topic!r} has type {topics[topic].type_name!r}, expected {expected!r}")


# ---------------------------------------------------------------------------
# capture -> bag
# ---------------------------------------------------------------------------
def write_capture(writer: BagWriter, capture: Any, *, tf_static: bool = True) -> None:
    """Write an in-memory :class:`dytact_core.capture.Capture` as contract topics.

    Ground truth is not written here (see :func:`capture_dir_to_bag`).
    """
    capture.validate()
    for cam in capture.cameras:
        if not _NAME.match(cam.name):
            raise BagError(f"{writer.path}: camera name {cam.name!r} is not a valid ROS topic token "
                           "(letters, digits, underscores, starting with a letter)")
    first = int(capture.frames[0].stamp_ns)
    has_masks = capture.frames[0].masks is not None
    writer.add_metadata(CAPTURE_RECORD, {
        "version": BAG_FORMAT_VERSION,
        "camera_names": json.dumps(capture.camera_names),
        "cameras": json.dumps([c.to_dict() for c in capture.cameras]),
        "hands": json.dumps(sorted(capture.hands)),
        "mano_dtypes": json.dumps({s: {k: str(getattr(m, k).dtype) for k in MANO_KEYS}
                                   for s, m in capture.hands.items()}),
        "has_masks": json.dumps(has_masks),
        "num_frames": str(capture.num_frames),
        "meta": json.dumps(capture.meta, sort_keys=True),
    })
    # Register every topic up front, so channel order (and `bag info`) follows the contract.
    for cam in capture.cameras:
        topics = camera_topics(cam.name)
        writer.add_topic(topics["extrinsics"], "geometry_msgs/msg/TransformStamped")
        if capture.backgrounds is not None:
            writer.add_topic(topics["background"], "sensor_msgs/msg/Image")
        writer.add_topic(topics["camera_info"], "sensor_msgs/msg/CameraInfo")
        writer.add_topic(topics["image_raw"], "sensor_msgs/msg/Image")
        if has_masks:
            writer.add_topic(topics["mask"], "sensor_msgs/msg/Image")
    for side in sorted(capture.hands):
        writer.add_topic(mano_topic(side), "sensor_msgs/msg/JointState")
    writer.add_topic(INIT_CLOUD, "sensor_msgs/msg/PointCloud2")

    extrinsics = [extrinsics_msg(cam, first) for cam in capture.cameras]
    for cam, tf in zip(capture.cameras, extrinsics):
        writer.write(camera_topics(cam.name)["extrinsics"], tf, first)
    if capture.backgrounds is not None:
        for cam, plate in zip(capture.cameras, capture.backgrounds):
            writer.write(camera_topics(cam.name)["background"], image_to_msg(plate, first, optical_frame(cam.name)),
                         first)
    if tf_static:
        writer.add_topic(TF_STATIC, TF_MESSAGE)
        writer.write_raw(TF_STATIC, tf_message_cdr(extrinsics), first)
    writer.write(INIT_CLOUD, pointcloud_to_msg(init_cloud_array(capture.object_points, capture.object_colors),
                                               first, "world"), first)
    infos = [camera_info_msg(cam, 0) for cam in capture.cameras]
    for t, frame in enumerate(capture.frames):
        stamp = int(frame.stamp_ns)
        for c, cam in enumerate(capture.cameras):
            topics = camera_topics(cam.name)
            info = infos[c]
            info.header.stamp.sec, info.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            writer.write(topics["camera_info"], info, stamp)
            writer.write(topics["image_raw"], image_to_msg(frame.images[c], stamp, optical_frame(cam.name)), stamp)
            if has_masks:
                writer.write(topics["mask"], image_to_msg(frame.masks[c], stamp, optical_frame(cam.name),
                                                          encoding="mono8"), stamp)
        for side in sorted(capture.hands):
            seq = capture.hands[side]
            writer.write(mano_topic(side), mano_to_joint_state(
                seq.global_orient[t], seq.hand_pose[t], seq.betas[t], seq.transl[t], stamp), stamp)


def init_cloud_array(points: np.ndarray, colors: np.ndarray | None) -> np.ndarray:
    """(M,) structured x, y, z float64 (+ rgb float32-packed) for ``/object/init_cloud``."""
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        fields.append(("rgb", "<f4"))
    cloud = np.zeros(len(points), dtype=fields)
    for i, k in enumerate("xyz"):
        cloud[k] = points[:, i]
    if colors is not None:
        cloud["rgb"] = rgb_to_float(colors)
    return cloud


def ground_truth_files(capture_dir: Path) -> dict[str, Path]:
    """Relative name -> path of the ground-truth files of a capture folder (sorted)."""
    files = {}
    if (capture_dir / "gt.npz").is_file():
        files["gt.npz"] = capture_dir / "gt.npz"
    gt = capture_dir / "gt"
    if gt.is_dir():
        for p in sorted(gt.rglob("*")):
            if p.is_file():
                files[p.relative_to(capture_dir).as_posix()] = p
    return files


def capture_dir_to_bag(capture_dir: str | Path, out: str | Path, *, tf_static: bool = True,
                       compression: str = "zstd", chunk_size: int = 4 << 20, overwrite: bool = False) -> Path:
    """Convert a capture folder (``dytact_core.capture`` format) into a bag; returns the bag path.

    The ground-truth files travel as attachments, unchanged. An existing
    `out` is refused unless `overwrite`; the bag is written beside it and
    renamed into place when complete (:func:`dytact_core.paths.atomic_output`).
    """
    from dytact_core.capture import load_capture

    capture_dir = Path(capture_dir)
    out = Path(out)
    capture = load_capture(capture_dir, load_gt=False)
    header = read_json_object(capture_dir / "capture.json", CaptureError)
    gt_files = ground_truth_files(capture_dir) if header.get("has_gt") else {}
    first = int(capture.frames[0].stamp_ns)
    with atomic_output(out, overwrite, inputs=[capture_dir], kind=bag_kind(out)) as staged:
        writer = BagWriter(staged, compression=compression, chunk_size=chunk_size)
        try:
            write_capture(writer, capture, tf_static=tf_static)
            for name, path in gt_files.items():
                media = {".npz": "application/x-npz", ".json": "application/json", ".png": "image/png"}
                writer.attach(name, path.read_bytes(), media.get(path.suffix, "application/octet-stream"), first)
        finally:
            writer.close()
    return out


# ---------------------------------------------------------------------------
# bag -> capture
# ---------------------------------------------------------------------------
@dataclass
class BagCapture:
    """What :func:`read_capture` found: the capture, ground-truth files and counted skips."""

    capture: Any
    gt_files: dict[str, bytes]
    skipped: Counter = field(default_factory=Counter)


def natural_key(name: str) -> list:
    """Sort key that puts ``cam2`` before ``cam10``."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _record(reader: BagReader) -> dict[str, Any]:
    raw = reader.metadata().get(CAPTURE_RECORD)
    if raw is None:
        return {}
    record = {k: loads_json(v, f"{reader.path}: metadata {CAPTURE_RECORD!r} field {k!r}", BagError)
              if k not in ("version", "num_frames") else v for k, v in raw.items()}
    shapes = {
        "camera_names": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
        "cameras": lambda v: isinstance(v, list) and all(isinstance(x, dict) for x in v),
        "mano_dtypes": lambda v: isinstance(v, dict) and all(isinstance(x, dict) for x in v.values()),
        "meta": lambda v: isinstance(v, dict),
    }
    for key, ok in shapes.items():
        if key in record and not ok(record[key]):
            raise BagError(f"{reader.path}: metadata {CAPTURE_RECORD!r} field {key!r} has the wrong form: "
                           f"{str(record[key])[:80]!r}")
    return record


def read_capture(reader: BagReader, *, epsilon_ns: int = 0, skip_bad: bool = False) -> BagCapture:
    """Rebuild a :class:`dytact_core.capture.Capture` from contract topics.

    Parameters
    ----------
    reader : BagReader
    epsilon_ns : int
        0 matches frames by exact stamp; > 0 matches within epsilon (ns).
    skip_bad : bool
        Skip (and count) messages that break the contract instead of
        raising :class:`BagError`; and a damaged ground-truth attachment:
        the capture then has no ground truth.

    Raises
    ------
    BagError
        No camera topics, a camera without camera_info or extrinsics, a bad
        image encoding or size, bad MANO names or values, no complete frame,
        a ground-truth attachment whose CRC does not match.
    """
    from dytact_core.capture import Capture, Frame, ManoSequence

    where = str(reader.path)
    topics = reader.topics
    record = _record(reader)
    check_contract_topics(topics, where)
    names = sorted((m.group(1) for t in topics if (m := IMAGE_TOPIC.match(t))), key=natural_key)
    if not names:
        raise BagError(f"{where}: no /capture/<cam>/image_raw topics (have {sorted(topics)})")
    if sorted(record.get("camera_names", [])) == sorted(names):
        names = list(record["camera_names"])
    elif "camera_names" in record:
        log.warning("%s: metadata %r names cameras %s, the topics have %s: reading the topics' cameras", where,
                    CAPTURE_RECORD, record["camera_names"], names)
    for name in names:
        for kind in ("camera_info", "extrinsics"):
            if camera_topics(name)[kind] not in topics:
                raise BagError(f"{where}: camera {name!r} has {camera_topics(name)['image_raw']!r} but no "
                               f"{camera_topics(name)[kind]!r} topic")
    sides = sorted(m.group(1) for t in topics if (m := MANO_TOPIC.match(t)))
    if not sides:
        raise BagError(f"{where}: no /hand/<side>/mano topics (have {sorted(topics)})")
    has_masks = all(camera_topics(n)["mask"] in topics for n in names)
    with_plate = [n for n in names if camera_topics(n)["background"] in topics]
    if with_plate and len(with_plate) != len(names):
        missing = [n for n in names if n not in with_plate]
        raise BagError(f"{where}: cameras {with_plate} have a background plate topic, but {missing} have no "
                       f"{camera_topics(missing[0])['background']!r} (a capture has a plate for every camera or none)")

    frame_topics = [camera_topics(n)[k] for n in names for k in
                    (("camera_info", "image_raw", "mask") if has_masks else ("camera_info", "image_raw"))]
    frame_topics += [mano_topic(s) for s in sides]
    sync = Synchronizer(frame_topics, policy="approximate" if epsilon_ns else "exact",
                        epsilon_ns=epsilon_ns, queue_size=64)
    extrinsics: dict[str, Any] = {}
    plates: dict[str, np.ndarray] = {}
    cloud = None
    sets = []
    skipped: Counter[str] = Counter()
    camera_of = {camera_topics(n)[k]: n for n in names
                 for k in ("camera_info", "extrinsics", "image_raw", "mask", "background")}

    wanted = set(frame_topics) | {camera_topics(n)["extrinsics"] for n in names} | {INIT_CLOUD}
    wanted |= {camera_topics(n)["background"] for n in with_plate}
    for m in reader.messages(wanted):
        try:
            if m.topic.endswith(("/image_raw", "/mask", "/background")):
                allowed = MASK_ENCODINGS if m.topic.endswith("/mask") else COLOR_ENCODINGS
                view = image_from_cdr(m.data, where=f"{where}: topic {m.topic!r}")
                if view.encoding not in allowed:
                    raise BagError(f"{where}: topic {m.topic!r} at {view.stamp_ns} ns: field 'encoding' is "
                                   f"{view.encoding!r}, expected one of {list(allowed)}")
                if m.topic.endswith("/background"):
                    # Latched and static: the first plate of each camera is the one.
                    plates.setdefault(camera_of[m.topic], np.array(view.image))
                else:
                    sets += sync.add(m.topic, view.stamp_ns, np.array(view.image))
                continue
            msg = reader.decode(m)
            if m.topic.endswith("/camera_info"):
                sets += sync.add(m.topic, _stamp(msg), msg)
            elif m.topic.endswith("/extrinsics"):
                extrinsics[camera_of[m.topic]] = msg
            elif m.topic == INIT_CLOUD:
                cloud = pointcloud_from_msg(msg, where=f"{where}: topic {m.topic!r}")
            else:
                mano = joint_state_to_mano(msg, where=f"{where}: topic {m.topic!r} at {m.log_time_ns} ns")
                sets += sync.add(m.topic, _stamp(msg), mano)
        except BagError as exc:
            if not skip_bad:
                raise
            skipped["bad_message"] += 1
            log.warning("%s (skipped)", exc)
    sync.flush()
    for reason, n in sync.drops.items():
        skipped[f"unsynchronized_{reason}"] += n
        log.warning("%s: %d messages not in any complete frame (%s), skipped", where, n, reason)
    if not sets:
        raise BagError(f"{where}: no complete frame: every frame misses one of {frame_topics}")
    for name in names:
        if name not in extrinsics:
            raise BagError(f"{where}: topic {camera_topics(name)['extrinsics']!r} has no message")
    for name in with_plate:
        if name not in plates:
            raise BagError(f"{where}: topic {camera_topics(name)['background']!r} has no message")

    cameras, first_k = [], {}
    for name in names:
        info = sets[0].messages[camera_topics(name)["camera_info"]].payload
        cam = camera_from_msgs(info, extrinsics[name], name=name,
                               where=f"{where}: topic {camera_topics(name)['camera_info']!r}")
        cameras.append(_exact_calibration(cam, record, where))
        first_k[name] = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
    frames = []
    for s in sets:
        images, masks = [], []
        for cam in cameras:
            topics_c = camera_topics(cam.name)
            info = s.messages[topics_c["camera_info"]].payload
            if (int(info.width), int(info.height)) != (cam.width, cam.height):
                raise BagError(f"{where}: topic {topics_c['camera_info']!r} at {s.stamp_ns} ns changes size to "
                               f"{info.width}x{info.height} from {cam.width}x{cam.height}")
            k = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
            if not np.allclose(k, first_k[cam.name], rtol=0, atol=1e-9):
                raise BagError(f"{where}: topic {topics_c['camera_info']!r} at {s.stamp_ns} ns changes field 'k' "
                               f"to {k.reshape(-1).tolist()} (DyTact needs a fixed calibration)")
            for kind, out in (("image_raw", images), ("mask", masks)):
                if kind == "mask" and not has_masks:
                    continue
                img = s.messages[topics_c[kind]].payload
                if img.shape[:2] != (cam.height, cam.width):
                    raise BagError(f"{where}: topic {topics_c[kind]!r} at {s.stamp_ns} ns has size "
                                   f"{img.shape[1]}x{img.shape[0]}, camera_info says {cam.width}x{cam.height}")
                out.append(img)
        frames.append(Frame(stamp_ns=int(s.stamp_ns), images=images, masks=masks if has_masks else None))
    hands = {}
    for side in sides:
        per = [s.messages[mano_topic(side)].payload for s in sets]
        hands[side] = ManoSequence(side, *(
            np.stack([p[k] for p in per]).astype(_mano_dtype(record, side, k, where)) for k in MANO_KEYS))
    if cloud is None:
        raise BagError(f"{where}: topic {INIT_CLOUD!r} has no message (the object initialization is required)")
    points = cloud_points(cloud)
    colors = rgb_from_float(cloud["rgb"]) if "rgb" in (cloud.dtype.names or ()) else None
    capture = Capture(cameras=cameras, frames=frames, hands=hands, object_points=points, object_colors=colors,
                      backgrounds=[plates[n] for n in names] if with_plate else None,
                      meta=record.get("meta", {}), source=where)
    try:
        capture.validate()
    except DytactError as exc:
        raise BagError(f"{where}: topics do not form a valid capture: {exc}") from None
    gt_files = {k: v for k, v in reader.attachments().items() if _is_ground_truth(k)}
    damaged = [k for k in reader.corrupt_attachments if _is_ground_truth(k) or k == "?"]
    if damaged and not skip_bad:
        raise BagError(f"{where}: ground-truth attachment {damaged[0]!r} is corrupt (CRC mismatch or malformed); "
                       "--skip-bad writes the capture without its ground truth")
    if damaged:
        gt_files = {}  # part of the ground truth is no ground truth: none at all (counted as corrupt_attachment)
    for name in gt_files:
        # Each name becomes a path under the output folder: checked here, before anything is written.
        check_relative(name, f"{where}: attachment", "name", BagError)
    skipped.update(reader.skipped)
    return BagCapture(capture, gt_files, skipped)


def _is_ground_truth(name: str) -> bool:
    """Whether an attachment is a ground-truth file of the capture (gt.npz, gt/...)."""
    return name == "gt.npz" or name.startswith("gt/")


def _mano_dtype(record: dict[str, Any], side: str, key: str, where: str) -> str:
    """The dtype the capture stored for one MANO array (float64 for bags from elsewhere)."""
    name = record.get("mano_dtypes", {}).get(side, {}).get(key, "float64")
    if name not in ("float32", "float64"):
        raise BagError(f"{where}: metadata {CAPTURE_RECORD!r} field 'mano_dtypes' has {name!r} for "
                       f"{side} {key}, expected 'float32' or 'float64'")
    return name


def _stamp(msg: Any) -> int:
    return stamp_to_ns(msg.header.stamp)


def _exact_calibration(cam: Camera, record: dict[str, Any], where: str) -> Camera:
    """The bit-exact calibration from the capture record when it agrees with the topics."""
    for d in record.get("cameras", []):
        if d.get("name") == cam.name:
            try:
                exact = Camera.from_dict(d, where=f"{where}: metadata {CAPTURE_RECORD!r}")
            except DytactError as exc:
                raise BagError(str(exc)) from None
            same = (exact.width, exact.height) == (cam.width, cam.height) and all(
                np.allclose(getattr(exact, k), getattr(cam, k), rtol=0, atol=1e-9) for k in ("K", "R", "t"))
            if same:
                return exact
            log.warning("%s: camera %r topics disagree with the exact calibration record; using the topics",
                        where, cam.name)
    return cam


def bag_to_capture_dir(bag: str | Path, out_dir: str | Path, *, epsilon_ns: int = 0,
                       skip_bad: bool = False, overwrite: bool = False) -> BagCapture:
    """Write the capture in ``bag`` as a capture folder (ground truth included when attached).

    An existing `out_dir` is refused unless `overwrite`. The folder is
    written and checked beside `out_dir`, then renamed into place, so a bad
    bag leaves `out_dir` untouched and an old capture is never mixed with
    the new one (:func:`dytact_core.paths.atomic_output`).

    Raises
    ------
    BagError
        See :func:`read_capture`; also when the attached ground truth does
        not fit the frames read.
    ConfigError
        `out_dir` exists (and not `overwrite`), or cannot be written.
    """
    from dytact_core.capture import load_capture, save_capture

    out_dir = Path(out_dir)
    with atomic_output(out_dir, overwrite, inputs=[bag], kind="folder") as staged:
        with BagReader(bag) as reader:
            result = read_capture(reader, epsilon_ns=epsilon_ns, skip_bad=skip_bad)
        save_capture(result.capture, staged)
        if result.gt_files:
            _write_ground_truth(bag, result, staged)
            try:
                result.capture = load_capture(staged)
            except DytactError as exc:
                raise BagError(f"{bag}: attached ground truth does not fit the capture ({exc})") from None
    result.capture.source = str(out_dir)
    return result


def _write_ground_truth(bag: str | Path, result: BagCapture, root: Path) -> None:
    """Write the attached ground-truth files (names checked by :func:`read_capture`) under `root`."""
    for name, data in result.gt_files.items():
        target = root / name
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
        except (FileExistsError, NotADirectoryError, IsADirectoryError):
            raise BagError(f"{bag}: attachment {name!r} is both a file and a folder among the "
                           f"attachments {sorted(result.gt_files)}") from None
    header_path = root / "capture.json"
    header = read_json_object(header_path, BagError)
    header["has_gt"] = True
    # Same layout as dytact_core.capture.save_capture, so the folder round-trips byte for byte.
    header_path.write_text(json.dumps(header, indent=1, sort_keys=True))
