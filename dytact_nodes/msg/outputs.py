"""DyTact outputs <-> ROS 2 messages: surfels, contacts, diagnostics, end of stream.

The numpy side is plain arrays; ROS types appear only where a message is
built or read (on top of :mod:`dytact_nodes.msg.convert`'s PointCloud2 packing).
Point fields (all little-endian, frame ``world`` unless said otherwise):

``/dytact/surfels/hand`` (both hands in one cloud)
    x y z, normal_x normal_y normal_z, scale_u scale_v, opacity (float32),
    rgb (float32, packed 0x00RRGGBB), face_id (int32: the template face the
    surfel is bound to), side (uint8: 0 left, 1 right)
``/dytact/surfels/object``
    the same minus face_id and side, plus object (uint8: object group index)
``/dytact/hand/mesh`` (both hands in one cloud)
    x y z (float32: the vertices of the hand mesh the surfels are bound to,
    posed with the fit's corrections, in template vertex order), side (uint8);
    what the contact node reads contacts from with ``hand_readout: mesh``
``/dytact/object/poses`` (geometry_msgs/PoseArray)
    the fitted pose (object -> world) of every object at the frame, by object index
``/dytact/contact/instant``
    x y z, normal_x normal_y normal_z (float32), value (float32, c in (0, 1]),
    distance (float32, metres), face_id (int32), side (uint8)
``/dytact/contact/accumulated`` (frame ``hand_canonical``: the template hand at rest)
    x y z (float32, canonical template vertex), rgb (float32 heat of value /
    max value), value (float64, sum of c over frames), frames_in_contact
    (uint32), side (uint8); one row per template vertex of every hand, left first.
    The header stamp is the last frame accumulated.
``/dytact/fit/config``, ``/dytact/contact/config`` (``std_msgs/String``, latched)
    the settings the output was made with, as JSON: the fitting node's whole
    ``FitConfig`` (``FitConfig.to_dict``), the contact node's readout
    (tau, hand_model, readout, readout_extent, readout_min_opacity,
    hand_readout). A bag also keeps them as MCAP metadata records
    (:data:`CONFIG_METADATA`), which ``dytact export`` reads tau from.
``/diagnostics``
    one ``DiagnosticStatus`` per fitted window, name ``dytact/fit``, values
    below (:data:`WINDOW_KEYS`), among them the window's fit health
    (:data:`HEALTH_KEYS`, :func:`window_health`); level 1 (WARN) when the
    window dropped frames or its health has warnings, whose sentences then
    follow the status message's first line; while a window fits, every
    ``progress_period`` seconds, one named ``dytact/fit/progress``
    (:data:`PROGRESS_KEYS`: step, loss, PSNR, ETA...).
``/dytact/end_of_stream``, ``/dytact/fit/end_of_stream``, ``/dytact/contact/end_of_stream``
    ``std_msgs/Header``: the player, fitting node and contact node say they
    are done; stamp = the last stamp they sent (ns), frame_id = who sent it.

Every field sits at a multiple of its own size, and point_step is a multiple
of 4 (padding bytes are zero), as PCL and RViz expect.

Surfel positions and normals are float32 in the model, so the clouds carry
them exactly and contacts computed from a cloud equal those computed from
the model.
"""
from __future__ import annotations

import json
from typing import Any, Mapping

import numpy as np

from dytact_core.contact import AccumulatedContact, InstantContact
from dytact_core.errors import BagError
from dytact_core.jsonio import loads_json

from .convert import heat_colors, pointcloud_from_msg, pointcloud_to_msg, rgb_from_float, rgb_to_float, set_stamp

SIDE_CODES = {"left": 0, "right": 1}
SIDE_NAMES = {v: k for k, v in SIDE_CODES.items()}
WORLD = "world"
CANONICAL = "hand_canonical"
SURFELS_HAND = "/dytact/surfels/hand"
SURFELS_OBJECT = "/dytact/surfels/object"
HAND_MESH = "/dytact/hand/mesh"
CONTACT_INSTANT = "/dytact/contact/instant"
CONTACT_ACCUMULATED = "/dytact/contact/accumulated"
CONTACT_MARKERS = "/dytact/contact/markers"
DIAGNOSTICS = "/diagnostics"
OBJECT_POSES = "/dytact/object/poses"
FIT_CONFIG = "/dytact/fit/config"
CONTACT_CONFIG = "/dytact/contact/config"
# The metadata record each config topic is also stored as in a bag: name -> {"json": text}.
CONFIG_METADATA = {FIT_CONFIG: "dytact_fit_config", CONTACT_CONFIG: "dytact_contact_config"}
OUTPUT_TOPICS = (SURFELS_HAND, SURFELS_OBJECT, HAND_MESH, OBJECT_POSES, CONTACT_INSTANT, CONTACT_ACCUMULATED, CONTACT_MARKERS,
                 DIAGNOSTICS, FIT_CONFIG, CONTACT_CONFIG)
# The fit health of a window (dytact_core.fit.health.fit_health) as diagnostic values:
# training_psnr (dB, all training views of the window's frames), hand_offset_mm (JSON object
# side -> mm: the corrected hand's mean distance from the tracked one), foreground and background
# (what told the fit the foreground from the background, and where its background came from) and
# warnings (JSON list of sentences; empty when the fit looks sound).
HEALTH_KEYS = ("training_psnr", "hand_offset_mm", "foreground", "background", "warnings")
WINDOW_KEYS = ("window", "start", "stop", "seconds", "iterations", "surfels", "loss", "psnr",
               "frames", "dropped_frames", "dropped_messages") + HEALTH_KEYS

_F = "<f4"
# Field order and alignment follow PCL: x y z, then normal_x normal_y normal_z,
# then the rest, every field at an offset that is a multiple of its size
# (numpy's C-struct layout, align=True) and point_step a multiple of 4.
_SURFEL_BASE = [("x", _F), ("y", _F), ("z", _F), ("normal_x", _F), ("normal_y", _F), ("normal_z", _F),
                ("scale_u", _F), ("scale_v", _F), ("opacity", _F), ("rgb", _F)]
HAND_SURFEL_DTYPE = np.dtype(_SURFEL_BASE + [("face_id", "<i4"), ("side", "u1")], align=True)
OBJECT_SURFEL_DTYPE = np.dtype(_SURFEL_BASE + [("object", "u1")], align=True)
INSTANT_DTYPE = np.dtype([("x", _F), ("y", _F), ("z", _F), ("normal_x", _F), ("normal_y", _F), ("normal_z", _F),
                          ("value", _F), ("distance", _F), ("face_id", "<i4"), ("side", "u1")], align=True)
HAND_MESH_DTYPE = np.dtype([("x", _F), ("y", _F), ("z", _F), ("side", "u1")], align=True)
ACCUMULATED_DTYPE = np.dtype([("x", _F), ("y", _F), ("z", _F), ("rgb", _F), ("value", "<f8"),
                              ("frames_in_contact", "<u4"), ("side", "u1")], align=True)
OUTPUT_DTYPES = {SURFELS_HAND: HAND_SURFEL_DTYPE, SURFELS_OBJECT: OBJECT_SURFEL_DTYPE, HAND_MESH: HAND_MESH_DTYPE,
                 CONTACT_INSTANT: INSTANT_DTYPE, CONTACT_ACCUMULATED: ACCUMULATED_DTYPE}


def _require(cloud: np.ndarray, dtype: np.dtype, where: str) -> None:
    missing = [n for n in dtype.names if n not in (cloud.dtype.names or ())]
    if missing:
        raise BagError(f"{where}: point cloud lacks field(s) {missing} (has {list(cloud.dtype.names or ())})")


def _xyz(cloud: np.ndarray, prefix: str = "") -> np.ndarray:  # [N] -> [N, 3] float64
    names = ("x", "y", "z") if not prefix else tuple(f"{prefix}_{a}" for a in "xyz")
    return np.stack([cloud[n].astype(np.float64) for n in names], axis=1)


def _rgb_bytes(rgb: np.ndarray) -> np.ndarray:  # [N, 3] float in [0, 1] -> [N, 3] uint8
    return np.clip(np.rint(np.asarray(rgb, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------
# surfels
# ---------------------------------------------------------------------------
def _fill_surfels(out: np.ndarray, group: Mapping[str, np.ndarray]) -> None:
    pos, nrm = np.asarray(group["positions"]), np.asarray(group["normals"])
    for i, a in enumerate("xyz"):
        out[a] = pos[:, i]
        out[f"normal_{a}"] = nrm[:, i]
    scales = np.asarray(group["scales"])
    out["scale_u"], out["scale_v"] = scales[:, 0], scales[:, 1]
    out["opacity"] = np.asarray(group["opacity"]).reshape(-1)
    out["rgb"] = rgb_to_float(_rgb_bytes(group["rgb"]))


def surfel_clouds(surfels: Mapping[str, Mapping[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One frame's surfel groups (``FrameResult.surfels``) -> (hand cloud, object cloud) structured arrays.

    Groups are ``hand_<side>`` (with ``face_id``) and ``object<k>``; hands
    go left then right, objects by index.
    """
    hands = sorted((g for g in surfels if g.startswith("hand_")), key=lambda g: SIDE_CODES[g[5:]])
    objects = sorted((g for g in surfels if g.startswith("object")), key=lambda g: int(g[6:] or 0))
    unknown = set(surfels) - set(hands) - set(objects)
    if unknown:
        raise BagError(f"surfels: unknown group(s) {sorted(unknown)}")
    parts = []
    for g in hands:
        arr = np.zeros(len(surfels[g]["positions"]), HAND_SURFEL_DTYPE)
        _fill_surfels(arr, surfels[g])
        arr["side"] = SIDE_CODES[g[5:]]
        arr["face_id"] = surfels[g]["face_id"]
        parts.append(arr)
    hand = np.concatenate(parts) if parts else np.zeros(0, HAND_SURFEL_DTYPE)
    parts = []
    for k, g in enumerate(objects):
        arr = np.zeros(len(surfels[g]["positions"]), OBJECT_SURFEL_DTYPE)
        _fill_surfels(arr, surfels[g])
        arr["object"] = k
        parts.append(arr)
    obj = np.concatenate(parts) if parts else np.zeros(0, OBJECT_SURFEL_DTYPE)
    return hand, obj


def surfel_msgs(surfels: Mapping[str, Mapping[str, np.ndarray]], stamp_ns: int) -> tuple[Any, Any]:
    """(hand, object) ``PointCloud2`` messages of one frame."""
    hand, obj = surfel_clouds(surfels)
    return pointcloud_to_msg(hand, stamp_ns, WORLD), pointcloud_to_msg(obj, stamp_ns, WORLD)


def hand_surfels_from_msg(msg: Any, where: str = SURFELS_HAND) -> dict[str, dict[str, np.ndarray]]:
    """A hand surfel cloud -> side -> {positions (N, 3), normals (N, 3), face_id (N,)} (float64, int64)."""
    cloud = pointcloud_from_msg(msg, where)
    _require(cloud, HAND_SURFEL_DTYPE, where)
    unknown = sorted(set(np.unique(cloud["side"]).tolist()) - set(SIDE_NAMES))
    if unknown:
        raise BagError(f"{where}: field 'side' has value(s) {unknown}, expected 0 (left) or 1 (right)")
    out = {}
    for code, side in SIDE_NAMES.items():
        sel = cloud[cloud["side"] == code]
        if len(sel):
            out[side] = {"positions": _xyz(sel), "normals": _xyz(sel, "normal"),
                         "face_id": sel["face_id"].astype(np.int64)}
    return out


def hand_mesh_msg(meshes: Mapping[str, np.ndarray], stamp_ns: int) -> Any:
    """``/dytact/hand/mesh`` of one frame from side -> (V, 3) vertices (left first)."""
    parts = []
    for side in sorted(meshes, key=SIDE_CODES.__getitem__):
        v = np.asarray(meshes[side])
        arr = np.zeros(len(v), HAND_MESH_DTYPE)
        arr["x"], arr["y"], arr["z"] = v[:, 0], v[:, 1], v[:, 2]
        arr["side"] = SIDE_CODES[side]
        parts.append(arr)
    cloud = np.concatenate(parts) if parts else np.zeros(0, HAND_MESH_DTYPE)
    return pointcloud_to_msg(cloud, stamp_ns, WORLD)


def hand_meshes_from_msg(msg: Any, where: str = HAND_MESH) -> dict[str, np.ndarray]:
    """``/dytact/hand/mesh`` -> side -> (V, 3) float64 vertices."""
    cloud = pointcloud_from_msg(msg, where)
    _require(cloud, HAND_MESH_DTYPE, where)
    unknown = sorted(set(np.unique(cloud["side"]).tolist()) - set(SIDE_NAMES))
    if unknown:
        raise BagError(f"{where}: field 'side' has value(s) {unknown}, expected 0 (left) or 1 (right)")
    return {side: _xyz(cloud[cloud["side"] == code]) for code, side in SIDE_NAMES.items()
            if np.any(cloud["side"] == code)}


def object_points_from_msg(msg: Any, where: str = SURFELS_OBJECT) -> np.ndarray:  # -> [M, 3]
    """Centres of every object surfel of an object cloud, float64."""
    cloud = pointcloud_from_msg(msg, where)
    _require(cloud, OBJECT_SURFEL_DTYPE, where)
    return _xyz(cloud)


def object_surfels_from_msg(msg: Any, where: str = SURFELS_OBJECT) -> dict[str, np.ndarray]:
    """Every object surfel of an object cloud, float64: positions (M, 3), normals
    (M, 3), scales (M, 2) and opacity (M,), what a contact readout measures against."""
    cloud = pointcloud_from_msg(msg, where)
    _require(cloud, OBJECT_SURFEL_DTYPE, where)
    return {"positions": _xyz(cloud), "normals": _xyz(cloud, "normal"),
            "scales": np.stack([cloud["scale_u"], cloud["scale_v"]], axis=1).astype(np.float64),
            "opacity": cloud["opacity"].astype(np.float64)}


def poses_msg(poses: np.ndarray, stamp_ns: int) -> Any:  # [K, 4, 4] object -> world
    """``/dytact/object/poses``: one Pose per object."""
    from geometry_msgs.msg import Pose, PoseArray

    from .convert import rotation_to_quaternion

    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise BagError(f"{OBJECT_POSES}: poses must be [K, 4, 4], got {poses.shape}")
    msg = PoseArray()
    set_stamp(msg.header.stamp, stamp_ns)
    msg.header.frame_id = WORLD
    for T in poses:
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
        q = rotation_to_quaternion(T[:3, :3])
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
        msg.poses.append(pose)
    return msg


def poses_from_msg(msg: Any) -> np.ndarray:  # -> [K, 4, 4]
    """Inverse of :func:`poses_msg`."""
    from .convert import quaternion_to_rotation

    out = np.tile(np.eye(4), (len(msg.poses), 1, 1))
    for k, p in enumerate(msg.poses):
        q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w])
        out[k, :3, :3] = quaternion_to_rotation(q)
        out[k, :3, 3] = (p.position.x, p.position.y, p.position.z)
    return out


# ---------------------------------------------------------------------------
# contacts
# ---------------------------------------------------------------------------
def instant_cloud(contacts: Mapping[str, InstantContact]) -> np.ndarray:
    """side -> InstantContact -> one (P,) structured array (left first)."""
    parts = []
    for side in sorted(contacts, key=SIDE_CODES.__getitem__):
        c = contacts[side]
        arr = np.zeros(len(c), INSTANT_DTYPE)
        for i, a in enumerate("xyz"):
            arr[a] = c.positions[:, i]
            arr[f"normal_{a}"] = c.normals[:, i]
        arr["distance"], arr["value"] = c.distance, c.value
        arr["side"], arr["face_id"] = SIDE_CODES[side], c.face_id
        parts.append(arr)
    return np.concatenate(parts) if parts else np.zeros(0, INSTANT_DTYPE)


def instant_msg(contacts: Mapping[str, InstantContact], stamp_ns: int) -> Any:
    """``/dytact/contact/instant`` of one frame."""
    return pointcloud_to_msg(instant_cloud(contacts), stamp_ns, WORLD)


def instant_from_msg(msg: Any, where: str = CONTACT_INSTANT) -> np.ndarray:
    """``/dytact/contact/instant`` -> (P,) structured array (:data:`INSTANT_DTYPE` fields)."""
    cloud = pointcloud_from_msg(msg, where)
    _require(cloud, INSTANT_DTYPE, where)
    return cloud


def accumulated_cloud(
    accumulated: Mapping[str, AccumulatedContact],
    canonical: Mapping[str, np.ndarray],  # side -> [V, 3] template vertices at rest
) -> np.ndarray:
    """Per template vertex of every hand: canonical position, value, frames in contact, heat colour."""
    parts = []
    sides = sorted(accumulated, key=SIDE_CODES.__getitem__)
    peak = max([float(accumulated[s].per_vertex.max(initial=0.0)) for s in sides] + [0.0])
    for side in sides:
        acc, verts = accumulated[side], np.asarray(canonical[side])
        if verts.shape != (acc.per_vertex.shape[0], 3):
            raise BagError(f"accumulated contact: hand {side!r} has {acc.per_vertex.shape[0]} vertices, "
                           f"canonical hand {verts.shape}")
        arr = np.zeros(len(verts), ACCUMULATED_DTYPE)
        for i, a in enumerate("xyz"):
            arr[a] = verts[:, i]
        arr["value"] = acc.per_vertex
        arr["frames_in_contact"] = acc.frames_in_contact
        heat = acc.per_vertex / peak if peak > 0 else np.zeros_like(acc.per_vertex)
        arr["rgb"] = rgb_to_float(_rgb_bytes(heat_colors(heat)[:, :3]))
        arr["side"] = SIDE_CODES[side]
        parts.append(arr)
    return np.concatenate(parts) if parts else np.zeros(0, ACCUMULATED_DTYPE)


# A contact node that runs over many sequences adds the sequence id to every point of its accumulated map.
SEQUENCE_FIELD = "sequence"
ACCUMULATED_SEQUENCE_DTYPE = np.dtype([(n, ACCUMULATED_DTYPE.fields[n][0]) for n in ACCUMULATED_DTYPE.names]
                                      + [(SEQUENCE_FIELD, "<u4")], align=True)


def accumulated_msg(accumulated: Mapping[str, AccumulatedContact], canonical: Mapping[str, np.ndarray],
                    stamp_ns: int, sequence: int | None = None) -> Any:
    """``/dytact/contact/accumulated`` (frame ``hand_canonical``); with `sequence`, its id in an added
    ``sequence`` (uint32) field, the other fields as they are."""
    cloud = accumulated_cloud(accumulated, canonical)
    if sequence is not None:
        keyed = np.zeros(len(cloud), ACCUMULATED_SEQUENCE_DTYPE)
        for name in ACCUMULATED_DTYPE.names:
            keyed[name] = cloud[name]
        keyed[SEQUENCE_FIELD] = sequence
        cloud = keyed
    return pointcloud_to_msg(cloud, stamp_ns, CANONICAL)


def accumulated_sequence(msg: Any, where: str = CONTACT_ACCUMULATED) -> int | None:
    """The sequence id an accumulated map carries (None: a one-shot run's map, which has no such field)."""
    cloud = pointcloud_from_msg(msg, where)
    if SEQUENCE_FIELD not in (cloud.dtype.names or ()) or not len(cloud):
        return None
    ids = np.unique(cloud[SEQUENCE_FIELD])
    if len(ids) != 1:
        raise BagError(f"{where}: one map holds several sequence ids {ids.tolist()}")
    return int(ids[0])


def accumulated_from_msg(msg: Any, where: str = CONTACT_ACCUMULATED) -> dict[str, dict[str, np.ndarray]]:
    """``/dytact/contact/accumulated`` -> side -> {vertices (V, 3), value (V,), frames_in_contact (V,), rgb (V, 3)}."""
    cloud = pointcloud_from_msg(msg, where)
    _require(cloud, ACCUMULATED_DTYPE, where)
    out = {}
    for code, side in SIDE_NAMES.items():
        sel = cloud[cloud["side"] == code]
        if len(sel):
            out[side] = {"vertices": _xyz(sel), "value": sel["value"].astype(np.float64),
                         "frames_in_contact": sel["frames_in_contact"].astype(np.int64),
                         "rgb": rgb_from_float(sel["rgb"])}
    return out


# ---------------------------------------------------------------------------
# diagnostics and end of stream
# ---------------------------------------------------------------------------
def window_values(report: Any, index: int, frames: int, dropped_frames: int, dropped_messages: int) -> dict[str, str]:
    """One fitted window (``dytact_core.stream.WindowReport``) as diagnostic key/values (strings)."""
    last = report.history[-1] if report.history else {}
    values = {
        "window": index, "start": report.start, "stop": report.stop, "seconds": f"{report.seconds:.3f}",
        "iterations": len(report.history) and last.get("window_step", 0), "surfels": report.surfels,
        "loss": f"{last['loss']:.6f}" if "loss" in last else "nan",
        "psnr": f"{last['psnr']:.3f}" if "psnr" in last else "nan",
        "frames": frames, "dropped_frames": dropped_frames, "dropped_messages": dropped_messages,
    }
    health = report.health or {}
    psnr = health.get("training_psnr")
    values.update({
        "training_psnr": "nan" if psnr is None else f"{psnr:.3f}",
        "hand_offset_mm": json.dumps({s: round(float(mm), 3) for s, mm in health.get("hand_offset_mm", {}).items()},
                                     sort_keys=True),
        "foreground": health.get("foreground", ""), "background": health.get("background", ""),
        "warnings": json.dumps(list(health.get("warnings", []))),
    })
    return {k: str(values[k]) for k in WINDOW_KEYS}


def window_health(values: Mapping[str, str], where: str = DIAGNOSTICS) -> dict[str, Any]:
    """The fit health in one window's diagnostic values (:func:`window_values`): training_psnr
    (float), hand_offset_mm (side -> float), foreground, background (str) and warnings (list of
    str); a status written before health was reported gives NaN, empty values and no warnings."""
    offsets = config_from_text(values["hand_offset_mm"], f"{where}: key 'hand_offset_mm'") \
        if values.get("hand_offset_mm") else {}
    warnings = loads_json(values["warnings"], f"{where}: key 'warnings'", BagError) if values.get("warnings") else []
    if not isinstance(warnings, list) or not all(isinstance(w, str) for w in warnings):
        raise BagError(f"{where}: key 'warnings' must be a JSON list of strings, got {values['warnings'][:80]!r}")
    try:
        psnr = float(values.get("training_psnr", "nan"))
        offsets = {str(side): float(mm) for side, mm in offsets.items()}
    except (TypeError, ValueError):
        raise BagError(f"{where}: keys 'training_psnr' and 'hand_offset_mm' must hold numbers, got "
                       f"{values.get('training_psnr')!r} and {values.get('hand_offset_mm')!r}") from None
    return {"training_psnr": psnr, "hand_offset_mm": offsets, "foreground": values.get("foreground", ""),
            "background": values.get("background", ""), "warnings": warnings}


def diagnostics_msg(values: Mapping[str, str], stamp_ns: int, message: str, level: int = 0) -> Any:
    """A ``DiagnosticArray`` holding one ``dytact/fit`` status (level 0 OK, 1 WARN)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(level=bytes([level]), name="dytact/fit", message=message, hardware_id="dytact")
    status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    set_stamp(msg.header.stamp, stamp_ns)
    return msg


PROGRESS_STATUS = "dytact/fit/progress"
PROGRESS_KEYS = ("window", "start", "stop", "step", "iterations", "loss", "psnr", "surfels", "seconds", "eta_s")


def progress_text(values: Mapping[str, Any]) -> str:
    """One line: where a window's fit stands, with its ETA."""
    from dytact_core.fit.progress import format_seconds

    return (f"window {values['window']} (frames {values['start']}-{values['stop'] - 1}): step "
            f"{values['step']}/{values['iterations']}, loss {values['loss']:.4f}, psnr {values['psnr']:.2f} dB, "
            f"{values['surfels']} surfels, ETA {format_seconds(values['eta_s'])}")


def progress_msg(values: Mapping[str, Any], stamp_ns: int) -> Any:
    """A ``DiagnosticArray`` with one ``dytact/fit/progress`` status (level 0) while a window fits."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(level=bytes([0]), name=PROGRESS_STATUS, message=progress_text(values),
                              hardware_id="dytact")
    status.values = [KeyValue(key=k, value=f"{values[k]:.6g}" if isinstance(values[k], float) else str(values[k]))
                     for k in PROGRESS_KEYS]
    msg = DiagnosticArray(status=[status])
    set_stamp(msg.header.stamp, stamp_ns)
    return msg


def is_progress(msg: Any) -> bool:
    """Whether a DiagnosticArray holds only fit progress (which recorders leave out by default)."""
    return bool(msg.status) and all(st.name == PROGRESS_STATUS for st in msg.status)


def diagnostics_values(msg: Any) -> list[dict[str, str]]:
    """Key/values of every ``dytact/fit`` status in a DiagnosticArray."""
    return [{kv.key: kv.value for kv in s.values} for s in msg.status if s.name == "dytact/fit"]


def config_msg(values: Mapping[str, Any]) -> Any:
    """``std_msgs/String`` holding `values` as JSON (``/dytact/fit/config``, ``/dytact/contact/config``)."""
    from std_msgs.msg import String

    return String(data=json.dumps(values, sort_keys=True))


def config_from_text(text: str, where: str) -> dict[str, Any]:
    """The settings in a config message's or metadata record's JSON text."""
    values = loads_json(text, where, BagError)
    if not isinstance(values, dict):
        raise BagError(f"{where}: expected a JSON object, got {type(values).__name__}")
    return values


def bag_configs(reader: Any) -> dict[str, dict[str, Any]]:
    """Config topic -> settings, from a bag's metadata records (or, failing those, its config topics)."""
    out: dict[str, dict[str, Any]] = {}
    records = reader.metadata()
    for topic, name in CONFIG_METADATA.items():
        if name in records:
            if "json" not in records[name]:
                raise BagError(f"{reader.path}: metadata {name!r} lacks field 'json'")
            out[topic] = config_from_text(records[name]["json"], f"{reader.path}: metadata {name!r}")
    missing = [t for t in CONFIG_METADATA if t not in out and t in reader.topics]
    for m in reader.decoded(missing) if missing else ():
        out[m.topic] = config_from_text(m.msg.data, f"{reader.path}: topic {m.topic!r}")
    return out


def end_of_stream_msg(stamp_ns: int, sender: str) -> Any:
    """``std_msgs/Header``: `sender` sent everything up to `stamp_ns`."""
    from std_msgs.msg import Header

    msg = Header(frame_id=sender)
    set_stamp(msg.stamp, stamp_ns)
    return msg
