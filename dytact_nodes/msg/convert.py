"""Conversions between ROS 2 messages and DyTact's plain data, with no per-element loops.

ROS types appear only here, at the edge:

- ``sensor_msgs/Image`` (rgb8, bgr8, mono8; rows padded to ``step``) <-> uint8 arrays;
- ``sensor_msgs/CameraInfo`` + ``geometry_msgs/TransformStamped``
  (world -> ``camN_optical_frame``) <-> :class:`dytact_core.cameras.Camera`.
  CameraInfo follows OpenCV (a pixel's centre at its integer index), the
  project puts pixel centres at +0.5: the principal point moves by half a
  pixel on the way (:data:`HALF_PIXEL`);
- ``sensor_msgs/JointState`` <-> MANO parameters (names :data:`MANO_JOINT_STATE_NAMES`);
- ``sensor_msgs/PointCloud2`` <-> structured numpy arrays with any fields
  (replacing ``sensor_msgs_py``, which the wheels do not ship);
- ``visualization_msgs/MarkerArray`` for contact visualization;
- ``tf2_msgs/TFMessage`` CDR bytes for ``/tf_static`` (no Python class is installed).

Every decoder checks what it is given and raises :class:`BagError` naming
the topic (``where``), field and value. Time stamps are integer nanoseconds.
"""
from __future__ import annotations

import array
import struct
from typing import Any, NamedTuple, Sequence

import numpy as np

from dytact_core.cameras import Camera
from dytact_core.errors import BagError, CalibrationError

# MANO's 15 articulated joints, in parameter order.
JOINT_NAMES = (
    "index1", "index2", "index3", "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3", "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)
MANO_JOINT_STATE_NAMES = (
    tuple(f"global_orient_{a}" for a in "xyz")
    + tuple(f"{j}_r{a}" for j in JOINT_NAMES for a in "xyz")
    + tuple(f"transl_{a}" for a in "xyz")
    + tuple(f"beta_{i}" for i in range(10))
)
# Slices of the 61-vector in MANO_JOINT_STATE_NAMES order.
MANO_LAYOUT = {"global_orient": slice(0, 3), "hand_pose": slice(3, 48), "transl": slice(48, 51),
               "betas": slice(51, 61)}

IMAGE_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}

_NS = 1_000_000_000


def optical_frame(camera_name: str) -> str:
    """``camN`` -> ``camN_optical_frame``."""
    return f"{camera_name}_optical_frame"


# ---------------------------------------------------------------------------
# time
# ---------------------------------------------------------------------------
def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> int nanoseconds."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def set_stamp(stamp: Any, ns: int) -> None:
    """Write int nanoseconds into a ``builtin_interfaces/Time`` in place."""
    ns = int(ns)
    if ns < 0:
        raise BagError(f"stamp {ns} ns is negative")
    stamp.sec, stamp.nanosec = divmod(ns, _NS)


def _header(msg: Any, stamp_ns: int, frame_id: str) -> None:
    set_stamp(msg.header.stamp, stamp_ns)
    msg.header.frame_id = frame_id


# ---------------------------------------------------------------------------
# Image
# ---------------------------------------------------------------------------
def image_to_msg(
    image: np.ndarray,  # [H, W, 3] RGB or [H, W] uint8
    stamp_ns: int,
    frame_id: str,
    encoding: str = "rgb8",
    step: int | None = None,
) -> Any:
    """Build a ``sensor_msgs/Image`` from an RGB or grey uint8 array.

    Parameters
    ----------
    image : (H, W, 3) uint8 RGB for rgb8/bgr8, (H, W) uint8 for mono8
    stamp_ns : int, nanoseconds
    frame_id : str
    encoding : {"rgb8", "bgr8", "mono8"}
    step : int, optional
        Row length in bytes; larger than ``W * channels`` pads each row with zeros.
    """
    from sensor_msgs.msg import Image

    image = np.asarray(image)
    if encoding not in IMAGE_CHANNELS:
        raise BagError(f"{frame_id}: field 'encoding' is {encoding!r}, expected one of {sorted(IMAGE_CHANNELS)}")
    channels = IMAGE_CHANNELS[encoding]
    want = "(H, W)" if channels == 1 else "(H, W, 3)"
    if image.dtype != np.uint8 or image.ndim != (2 if channels == 1 else 3) or (
            channels == 3 and image.shape[2] != 3):
        raise BagError(f"{frame_id}: {encoding} image must be {want} uint8, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    row = w * channels
    step = row if step is None else int(step)
    if step < row:
        raise BagError(f"{frame_id}: field 'step' is {step}, smaller than width * channels = {row}")
    pixels = image[..., ::-1] if encoding == "bgr8" else image
    if step == row:
        data = np.ascontiguousarray(pixels).tobytes()
    else:
        padded = np.zeros((h, step), dtype=np.uint8)
        padded[:, :row] = pixels.reshape(h, row)
        data = padded.tobytes()
    msg = Image()
    _header(msg, stamp_ns, frame_id)
    msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step = h, w, encoding, 0, step
    msg.data = data
    return msg


def _image_array(buffer: Any, height: int, width: int, encoding: str, step: int, where: str) -> np.ndarray:
    """The checks and reshaping shared by both image decoders; returns RGB or grey."""
    if encoding not in IMAGE_CHANNELS:
        raise BagError(f"{where}: field 'encoding' is {encoding!r}, expected one of {sorted(IMAGE_CHANNELS)}")
    channels = IMAGE_CHANNELS[encoding]
    row = width * channels
    if step < row:
        raise BagError(f"{where}: field 'step' is {step}, smaller than width {width} * {channels} channels")
    flat = np.frombuffer(buffer, dtype=np.uint8)
    if flat.size < step * height:
        raise BagError(f"{where}: field 'data' has {flat.size} bytes, expected step {step} * height {height}"
                       f" = {step * height}")
    rows = flat[:step * height].reshape(height, step)[:, :row]
    image = rows.reshape(height, width) if channels == 1 else rows.reshape(height, width, 3)
    return image[..., ::-1] if encoding == "bgr8" else image


def image_from_msg(msg: Any, where: str = "image") -> np.ndarray:
    """``sensor_msgs/Image`` -> (H, W, 3) uint8 RGB (rgb8, bgr8) or (H, W) uint8 (mono8).

    The result shares memory with the message buffer where the layout
    allows (rgb8/mono8, with or without row padding); copy it before
    changing either.
    """
    return _image_array(msg.data, int(msg.height), int(msg.width), str(msg.encoding), int(msg.step), where)


class ImageView(NamedTuple):
    """An image decoded straight from CDR bytes."""

    stamp_ns: int
    frame_id: str
    encoding: str
    image: np.ndarray  # [H, W, 3] RGB or [H, W]


def image_from_cdr(data: bytes | memoryview, where: str = "image") -> ImageView:
    """Decode a CDR-serialized ``sensor_msgs/Image`` without building an rclpy message.

    The pixels are a zero-copy view of ``data`` (for rgb8/mono8); this is the
    bag reader's fast path, equal to ``image_from_msg(deserialize_message(data, Image))``.
    """
    buf = memoryview(data).cast("B")
    try:
        if bytes(buf[:2]) != b"\x00\x01":
            raise BagError(f"{where}: CDR encapsulation {bytes(buf[:2]).hex()} is not little-endian CDR")
        # Offsets below count from the end of the 4-byte encapsulation header (CDR alignment origin).
        sec, nanosec, n = struct.unpack_from("<iII", buf, 4)
        pos = 16
        frame_id = bytes(buf[pos:pos + n - 1]).decode("utf-8")
        pos += n
        pos += -(pos - 4) % 4
        height, width, n = struct.unpack_from("<III", buf, pos)
        pos += 12
        encoding = bytes(buf[pos:pos + n - 1]).decode("utf-8")
        pos += n
        pos += 1  # is_bigendian, meaningless for 8-bit encodings
        pos += -(pos - 4) % 4
        step, size = struct.unpack_from("<II", buf, pos)
        pos += 8
    except (struct.error, UnicodeDecodeError) as exc:
        raise BagError(f"{where}: not a CDR sensor_msgs/Image ({exc})") from None
    if pos + size > len(buf):
        raise BagError(f"{where}: field 'data' claims {size} bytes, message has {len(buf) - pos}")
    pixels = _image_array(buf[pos:pos + size], height, width, encoding, step, where)
    return ImageView(sec * _NS + nanosec, frame_id, encoding, pixels)


# ---------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------
def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:  # [3, 3] -> [4] xyzw
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    k = int(np.argmax([R[0, 0], R[1, 1], R[2, 2], tr]))
    if k == 3:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], 0.25 * s * s]) / s
    else:
        i, j, m = k, (k + 1) % 3, (k + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[m, m])
        q = np.empty(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[m] = (R[m, i] + R[i, m]) / s
        q[3] = (R[m, j] - R[j, m]) / s
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:  # [4] xyzw -> [3, 3]
    """Rotation matrix of a quaternion (x, y, z, w); it is normalized first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# CameraInfo's K has pixel centres at integer coordinates (OpenCV, camera
# drivers, image_geometry); Camera.K has them at +0.5. cx, cy differ by this.
HALF_PIXEL = 0.5


def _ros_k(K: np.ndarray) -> np.ndarray:
    """Camera.K (pixel centres at +0.5) -> CameraInfo K (centres at integers)."""
    out = np.array(K, dtype=np.float64)
    out[:2, 2] -= HALF_PIXEL
    return out


def camera_info_msg(camera: Camera, stamp_ns: int) -> Any:
    """``sensor_msgs/CameraInfo`` of a distortion-free camera: K, P = [K | 0], R = I, plumb_bob zeros.

    K and P are in ROS's convention: the principal point is half a pixel less
    than in ``camera.K``.
    """
    from sensor_msgs.msg import CameraInfo

    msg = CameraInfo()
    _header(msg, stamp_ns, optical_frame(camera.name))
    msg.height, msg.width = camera.height, camera.width
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    K = _ros_k(camera.K)
    msg.k = K.reshape(9).tolist()
    msg.r = np.eye(3).reshape(9).tolist()
    msg.p = np.hstack([K, np.zeros((3, 1))]).reshape(12).tolist()
    return msg


def extrinsics_msg(camera: Camera, stamp_ns: int, parent_frame: str = "world") -> Any:
    """``geometry_msgs/TransformStamped`` world -> camN_optical_frame (the camera's pose in the world)."""
    from geometry_msgs.msg import TransformStamped

    msg = TransformStamped()
    _header(msg, stamp_ns, parent_frame)
    msg.child_frame_id = optical_frame(camera.name)
    center = -camera.R.T @ camera.t
    tr, rot = msg.transform.translation, msg.transform.rotation
    tr.x, tr.y, tr.z = (float(v) for v in center)
    rot.x, rot.y, rot.z, rot.w = (float(v) for v in rotation_to_quaternion(camera.R.T))
    return msg


def camera_to_msgs(camera: Camera, stamp_ns: int) -> tuple[Any, Any]:
    """``(CameraInfo, TransformStamped)`` of one camera."""
    return camera_info_msg(camera, stamp_ns), extrinsics_msg(camera, stamp_ns)


def camera_from_msgs(info: Any, transform: Any, name: str | None = None, where: str = "camera") -> Camera:
    """Rebuild a :class:`Camera` from its CameraInfo and world -> optical frame transform.

    Raises
    ------
    BagError
        Distortion is non-zero, frames disagree, or the values are not a
        valid calibration (non-finite, non-positive focal length...).
    """
    frame = str(info.header.frame_id)
    if name is None:
        name = frame[:-len("_optical_frame")] if frame.endswith("_optical_frame") else frame
    if str(transform.child_frame_id) != frame:
        raise BagError(f"{where}: extrinsics child_frame_id {transform.child_frame_id!r} "
                       f"does not match camera_info frame_id {frame!r}")
    d = np.asarray(info.d, dtype=np.float64)
    if d.size and not np.all(d == 0):
        raise BagError(f"{where}: field 'd' is {d.tolist()}; DyTact needs undistorted images (all zeros)")
    k = np.asarray(info.k, dtype=np.float64)
    tr, rot = transform.transform.translation, transform.transform.rotation
    center = np.array([tr.x, tr.y, tr.z])
    quat = np.array([rot.x, rot.y, rot.z, rot.w])
    for field, value in (("k", k), ("translation", center), ("rotation", quat)):
        if not np.all(np.isfinite(value)):
            raise BagError(f"{where}: field {field!r} has non-finite values {value.tolist()}")
    if np.linalg.norm(quat) < 1e-9:
        raise BagError(f"{where}: field 'rotation' is the zero quaternion")
    R = quaternion_to_rotation(quat).T
    K = k.reshape(3, 3).copy()
    K[:2, 2] += HALF_PIXEL  # ROS's integer pixel centres -> the project's +0.5
    try:
        return Camera(name=name, K=K, R=R, t=-R @ center,
                      width=int(info.width), height=int(info.height), where=where)
    except CalibrationError as exc:
        raise BagError(str(exc)) from None


# ---------------------------------------------------------------------------
# MANO as JointState
# ---------------------------------------------------------------------------
def mano_to_joint_state(
    global_orient: np.ndarray,  # [3]
    hand_pose: np.ndarray,  # [45]
    betas: np.ndarray,  # [10]
    transl: np.ndarray,  # [3]
    stamp_ns: int,
    frame_id: str = "world",
) -> Any:
    """One frame of MANO parameters as a self-contained ``sensor_msgs/JointState``."""
    from sensor_msgs.msg import JointState

    parts = {"global_orient": global_orient, "hand_pose": hand_pose, "betas": betas, "transl": transl}
    values = np.empty(len(MANO_JOINT_STATE_NAMES), dtype=np.float64)
    for key, sl in MANO_LAYOUT.items():
        arr = np.asarray(parts[key], dtype=np.float64).reshape(-1)
        if arr.size != sl.stop - sl.start:
            raise BagError(f"{frame_id}: MANO field {key!r} has {arr.size} values, expected {sl.stop - sl.start}")
        values[sl] = arr
    msg = JointState()
    _header(msg, stamp_ns, frame_id)
    msg.name = list(MANO_JOINT_STATE_NAMES)
    msg.position = array.array("d", values.tobytes())
    return msg


def joint_state_to_mano(msg: Any, where: str = "joint_state") -> dict[str, np.ndarray]:
    """``sensor_msgs/JointState`` -> ``{"global_orient" (3,), "hand_pose" (45,), "betas" (10,), "transl" (3,)}``.

    Names may come in any order. Raises :class:`BagError` on missing,
    extra or repeated names, a position count that differs from the name
    count, and non-finite values.
    """
    names = [str(n) for n in msg.name]
    position = np.asarray(msg.position, dtype=np.float64)
    if position.shape != (len(names),):
        raise BagError(f"{where}: field 'position' has {position.size} values for {len(names)} names")
    index = {n: i for i, n in enumerate(names)}
    if len(index) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise BagError(f"{where}: field 'name' repeats {dup}")
    missing = [n for n in MANO_JOINT_STATE_NAMES if n not in index]
    extra = sorted(set(names) - set(MANO_JOINT_STATE_NAMES))
    if missing or extra:
        raise BagError(f"{where}: field 'name' is missing {missing[:6]}{'...' if len(missing) > 6 else ''}"
                       f" and has unexpected {extra[:6]}")
    values = position[[index[n] for n in MANO_JOINT_STATE_NAMES]]
    bad = ~np.isfinite(values)
    if bad.any():
        k = int(np.argmax(bad))
        raise BagError(f"{where}: field 'position' of {MANO_JOINT_STATE_NAMES[k]!r} is {values[k]}")
    return {key: values[sl] for key, sl in MANO_LAYOUT.items()}


# ---------------------------------------------------------------------------
# PointCloud2
# ---------------------------------------------------------------------------
# sensor_msgs/PointField datatypes.
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_DTYPE_POINTFIELD = {np.dtype(v).newbyteorder("<"): k for k, v in _POINTFIELD_DTYPES.items()}


def pointcloud_to_msg(points: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
    """Pack a structured array (fields of int/uint 8-32 bit, float32/64, or fixed sub-arrays of them)
    into a dense, little-endian ``sensor_msgs/PointCloud2`` with height 1.

    Parameters
    ----------
    points : (N,) structured array, e.g. ``dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")]``
    """
    from sensor_msgs.msg import PointCloud2, PointField

    points = np.asarray(points)
    if points.dtype.names is None or points.ndim != 1:
        raise BagError(f"{frame_id}: point cloud must be a 1-D structured array, got {points.shape} {points.dtype}")
    fields = []
    for name in points.dtype.names:
        ftype, offset = points.dtype.fields[name][:2]
        base, count = (ftype.base, int(np.prod(ftype.shape))) if ftype.shape else (ftype, 1)
        key = base.newbyteorder("<") if base.byteorder in "<>=" else base
        if key not in _DTYPE_POINTFIELD:
            raise BagError(f"{frame_id}: field {name!r} has dtype {base}, which PointCloud2 cannot carry")
        fields.append(PointField(name=name, offset=offset, datatype=_DTYPE_POINTFIELD[key], count=count))
    little = points.astype(points.dtype.newbyteorder("<"), copy=False)
    msg = PointCloud2()
    _header(msg, stamp_ns, frame_id)
    msg.height, msg.width = 1, len(points)
    msg.fields = fields
    msg.is_bigendian = False
    msg.point_step = points.dtype.itemsize
    msg.row_step = points.dtype.itemsize * len(points)
    msg.is_dense = bool(all(np.isfinite(little[n]).all() for n in points.dtype.names
                            if little.dtype[n].base.kind == "f"))
    msg.data = np.ascontiguousarray(little).tobytes()
    return msg


def pointcloud_from_msg(msg: Any, where: str = "point_cloud") -> np.ndarray:
    """Unpack a ``sensor_msgs/PointCloud2`` into an (N,) structured array, N = height * width.

    Field offsets, padding and byte order are honoured; the result is a
    view of the message buffer when the byte order is native.
    """
    if not msg.fields:
        raise BagError(f"{where}: field 'fields' is empty")
    names, formats, offsets = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        if f.datatype not in _POINTFIELD_DTYPES:
            raise BagError(f"{where}: field {f.name!r} has unknown datatype {f.datatype}")
        base = np.dtype(order + _POINTFIELD_DTYPES[f.datatype])
        names.append(str(f.name))
        formats.append(base if f.count <= 1 else np.dtype((base, (int(f.count),))))
        offsets.append(int(f.offset))
    step = int(msg.point_step)
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    except ValueError as exc:
        raise BagError(f"{where}: fields do not fit point_step {step} ({exc})") from None
    n_rows, n_cols = int(msg.height), int(msg.width)
    row_step = int(msg.row_step)
    if row_step < n_cols * step:
        raise BagError(f"{where}: field 'row_step' is {row_step}, smaller than width * point_step = {n_cols * step}")
    raw = np.frombuffer(msg.data, dtype=np.uint8)
    if raw.size < row_step * n_rows:
        raise BagError(f"{where}: field 'data' has {raw.size} bytes, expected row_step * height = {row_step * n_rows}")
    rows = raw[:row_step * n_rows].reshape(n_rows, row_step)[:, :n_cols * step]
    return np.ascontiguousarray(rows).reshape(-1).view(dtype)


def cloud_points(cloud: np.ndarray) -> np.ndarray:  # structured [N] -> [N, 3] float64
    """The x, y, z fields of a cloud read by :func:`pointcloud_from_msg`, as (N, 3) float64 points."""
    return np.stack([cloud[k].astype(np.float64) for k in "xyz"], axis=1)


def rgb_to_float(colors: np.ndarray) -> np.ndarray:  # [N, 3] uint8 -> [N] float32
    """Pack RGB as the float32 ``rgb`` field RViz and PCL use (bits 0x00RRGGBB)."""
    c = np.asarray(colors, dtype=np.uint32)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).view(np.float32)


def rgb_from_float(rgb: np.ndarray) -> np.ndarray:  # [N] float32 -> [N, 3] uint8
    """Inverse of :func:`rgb_to_float`."""
    bits = np.ascontiguousarray(rgb, dtype=np.float32).view(np.uint32)
    return np.stack([(bits >> 16) & 255, (bits >> 8) & 255, bits & 255], axis=1).astype(np.uint8)


# ---------------------------------------------------------------------------
# MarkerArray
# ---------------------------------------------------------------------------
def heat_colors(values: np.ndarray) -> np.ndarray:  # [P] in [0, 1] -> [P, 4] float
    """Blue (0) to red (1) RGBA."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    return np.stack([v, 0.2 * (1 - np.abs(2 * v - 1)), 1 - v, np.ones_like(v)], axis=1)


def contact_markers(
    points: np.ndarray,  # [P, 3]
    values: np.ndarray,  # [P]
    stamp_ns: int,
    frame_id: str = "world",
    namespace: str = "contact",
    marker_id: int = 0,
    scale: float = 0.003,
) -> Any:
    """A ``visualization_msgs/MarkerArray`` with one SPHERE_LIST marker of heat-coloured contact points.

    A DELETEALL marker comes first so viewers drop the previous frame's points.
    """
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA
    from visualization_msgs.msg import Marker, MarkerArray

    points = np.asarray(points, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or values.shape != (points.shape[0],):
        raise BagError(f"{namespace}: contact points {points.shape} and values {values.shape} "
                       "must be (P, 3) and (P,)")
    if not (np.isfinite(points).all() and np.isfinite(values).all()):
        raise BagError(f"{namespace}: contact points or values are not finite")
    clear = Marker()
    _header(clear, stamp_ns, frame_id)
    clear.ns, clear.action = namespace, Marker.DELETEALL
    marker = Marker()
    _header(marker, stamp_ns, frame_id)
    marker.ns, marker.id, marker.type, marker.action = namespace, int(marker_id), Marker.SPHERE_LIST, Marker.ADD
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = float(scale)
    marker.color.a = 1.0
    marker.points = [Point(x=x, y=y, z=z) for x, y, z in points.tolist()]
    marker.colors = [ColorRGBA(r=r, g=g, b=b, a=a) for r, g, b, a in heat_colors(values).tolist()]
    return MarkerArray(markers=[clear, marker])


def markers_to_contacts(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Points (P, 3) and red channel (P,) (the heat value) of the ADD markers, in order."""
    from visualization_msgs.msg import Marker

    pts, vals = [], []
    for m in msg.markers:
        if m.action == Marker.ADD:
            pts.append(np.array([[p.x, p.y, p.z] for p in m.points], dtype=np.float64).reshape(-1, 3))
            vals.append(np.array([c.r for c in m.colors], dtype=np.float64))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(pts), np.concatenate(vals)


# ---------------------------------------------------------------------------
# tf2_msgs/TFMessage (no installed class: CDR written directly)
# ---------------------------------------------------------------------------
def _cdr_string(out: bytearray, text: str) -> None:
    raw = text.encode("utf-8") + b"\x00"
    out += b"\x00" * (-(len(out) - 4) % 4)
    out += struct.pack("<I", len(raw)) + raw


def tf_message_cdr(transforms: Sequence[Any]) -> bytes:
    """CDR bytes of a ``tf2_msgs/TFMessage`` holding ``geometry_msgs/TransformStamped`` messages."""
    out = bytearray(b"\x00\x01\x00\x00")
    out += struct.pack("<I", len(transforms))
    for tf in transforms:
        out += b"\x00" * (-(len(out) - 4) % 4)
        out += struct.pack("<iI", tf.header.stamp.sec, tf.header.stamp.nanosec)
        _cdr_string(out, tf.header.frame_id)
        _cdr_string(out, tf.child_frame_id)
        out += b"\x00" * (-(len(out) - 4) % 8)
        t, r = tf.transform.translation, tf.transform.rotation
        out += struct.pack("<7d", t.x, t.y, t.z, r.x, r.y, r.z, r.w)
    return bytes(out)
