"""Contact results on disk: one `.npz` of plain arrays, readable without DyTact.

One schema for both writers: ``dytact fit`` (:func:`contacts_to_arrays`,
from the fit's contacts) and ``dytact export`` (``dytact_nodes.bag.export``,
from an output bag). Both build the file with :func:`schema_arrays`, and
:func:`check_contacts` holds every file to the table below. T frames,
S hands; per side s: P_s contact points over all frames, V and F the hand
template's vertices and faces. Schema version 2:

==============================  ============  =====================================================
key                             shape, dtype  meaning
==============================  ============  =====================================================
``version``                     () int64      2
``tau``                         () float64    contact threshold, metres (NaN when unknown)
``config``                      () str        JSON of the settings the writer knows:
                                              {"fit": FitConfig, "contact": readout settings}
``stamps_ns``                   (T,) int64    frame capture stamps, nanoseconds
``sides``                       (S,) str      hands present, sorted ("left", "right")
``{s}/faces``                   (F, 3) int64  faces of the hand template the face ids refer to
``{s}/canonical_vertices``      (V, 3)        template vertices at rest, ``hand_canonical`` (float64)
``{s}/contact_offsets``         (T + 1,)      frame t's points are rows offsets[t]:offsets[t+1] (int64)
``{s}/contact_frame``           (P_s,) int64  frame index of each contact point
``{s}/contact_positions``       (P_s, 3)      world positions, metres (float64)
``{s}/contact_normals``         (P_s, 3)      unit normals of the readout points (float64)
``{s}/contact_distance``        (P_s,)        distance to the object, metres (float64)
``{s}/contact_value``           (P_s,)        contact value c = 1 - d / tau in (0, 1] (float64)
``{s}/contact_face_id``         (P_s,) int64  row of ``{s}/faces`` the readout point lies on
``{s}/accumulated_vertex``      (V,) float64  sum over frames of the vertex's contact value
``{s}/frames_in_contact``       (V,) int64    frames in which the vertex's value was > 0
==============================  ============  =====================================================

Optional keys, written where the writer has them (:data:`OPTIONAL_TOP`, :data:`OPTIONAL_SIDE`):

==============================  ============  =====================================================
``{s}/accumulated_face``        (F,) float64  sum over frames of the face's value (``dytact fit``;
                                              an output bag does not carry it)
``{s}/vertex_contact``          (T, V)        each frame's contact per vertex (float64; ``dytact fit``:
                                              the accumulator's frame maps, ``dytact export``: the
                                              step between consecutive maps; the rows sum to
                                              ``{s}/accumulated_vertex``)
``object_poses``                (T, K, 4, 4)  fitted object -> world transforms (float64; export)
``{s}/mano_global_orient``      (T, 3)        tracked MANO parameters of each frame (float64;
``{s}/mano_hand_pose``          (T, 45)       export, when the bag has ``/hand/<s>/mano``)
``{s}/mano_betas``              (T, 10)
``{s}/mano_transl``             (T, 3)
==============================  ============  =====================================================

    data = np.load("contacts.npz")
    a, b = data["right/contact_offsets"][5:7]
    points = data["right/contact_positions"][a:b]          # frame 5's contact points (world)
    faces = data["right/faces"][data["right/contact_face_id"][a:b]]   # the template faces they lie on

Version 1 files (two layouts: ``dytact fit``'s ``{s}/positions`` ... and
``dytact export``'s ``{s}/contact_*`` without faces) are refused by
:func:`load_contacts` with a message saying how to rewrite them.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from dytact_core.contact import AccumulatedContact, InstantContact
from dytact_core.errors import CaptureError

CONTACTS_VERSION = 2
# Per-side required keys: name -> (dtype, shape in letters; P points, T frames, V vertices, F faces).
SIDE_FIELDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "faces": ("int64", ("F", "3")),
    "canonical_vertices": ("float64", ("V", "3")),
    "contact_offsets": ("int64", ("T+1",)),
    "contact_frame": ("int64", ("P",)),
    "contact_positions": ("float64", ("P", "3")),
    "contact_normals": ("float64", ("P", "3")),
    "contact_distance": ("float64", ("P",)),
    "contact_value": ("float64", ("P",)),
    "contact_face_id": ("int64", ("P",)),
    "accumulated_vertex": ("float64", ("V",)),
    "frames_in_contact": ("int64", ("V",)),
}
TOP_FIELDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "version": ("int64", ()), "tau": ("float64", ()), "config": ("str", ()),
    "stamps_ns": ("int64", ("T",)), "sides": ("str", ("S",)),
}
OPTIONAL_SIDE = ("accumulated_face", "vertex_contact", "mano_global_orient", "mano_hand_pose", "mano_betas",
                 "mano_transl")
OPTIONAL_TOP = ("object_poses",)
POINT_FIELDS = ("positions", "normals", "distance", "value", "face_id")  # the contact_* columns


def template_faces(sides: Any, hand_model: str = "procedural", mano_dir: str | None = None
                   ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """side -> (canonical vertices (V, 3) float64, faces (F, 3) int64) of the hand template."""
    from dytact_core.evaluate import canonical_hand

    out = {}
    for side in sides:
        verts, faces = canonical_hand(str(side), hand_model, mano_dir)
        out[str(side)] = (np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64))
    return out


def schema_arrays(
    stamps_ns: np.ndarray,  # [T]
    tau: float,
    config: Mapping[str, Any],
    templates: Mapping[str, tuple[np.ndarray, np.ndarray]],  # side -> ([V, 3], [F, 3])
    points: Mapping[str, Mapping[str, np.ndarray]],  # side -> {"frame": [P], positions [P, 3], ...}
    accumulated: Mapping[str, tuple[np.ndarray, np.ndarray]],  # side -> ([V] value, [V] frames in contact)
    optional: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of the schema above; the one place both writers make them.

    `points[side]` holds each contact point's frame index (P,), sorted, and
    the :data:`POINT_FIELDS` columns; `optional` any of the optional keys.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    out: dict[str, np.ndarray] = {
        "version": np.array(CONTACTS_VERSION, dtype=np.int64),
        "tau": np.array(float(tau)),
        "config": np.array(json.dumps(dict(config), sort_keys=True)),
        "stamps_ns": stamps,
        "sides": np.array(sorted(templates), dtype=str),
    }
    for side in sorted(templates):
        verts, faces = templates[side]
        cols = points[side]
        frame = np.asarray(cols["frame"], dtype=np.int64).reshape(-1)
        out[f"{side}/faces"] = np.asarray(faces, dtype=np.int64)
        out[f"{side}/canonical_vertices"] = np.asarray(verts, dtype=np.float64)
        counts = np.bincount(frame, minlength=len(stamps)) if len(frame) else np.zeros(len(stamps), np.int64)
        out[f"{side}/contact_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        out[f"{side}/contact_frame"] = frame
        for name in POINT_FIELDS:
            dtype = np.int64 if name == "face_id" else np.float64
            shape = (-1, 3) if name in ("positions", "normals") else (-1,)
            out[f"{side}/contact_{name}"] = np.asarray(cols[name], dtype=dtype).reshape(shape)
        value, frames_in_contact = accumulated[side]
        out[f"{side}/accumulated_vertex"] = np.asarray(value, dtype=np.float64)
        out[f"{side}/frames_in_contact"] = np.asarray(frames_in_contact, dtype=np.int64)
    out.update(optional or {})
    check_contacts(out, "contacts")
    return out


def contacts_to_arrays(
    instant: list[dict[str, InstantContact]],
    accumulated: dict[str, AccumulatedContact],
    stamps_ns: np.ndarray,
    tau: float,
    *,
    config: Any | None = None,
    contact_settings: Mapping[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """The schema's arrays from a fit's contacts (``dytact fit``, the batch runner).

    `config` (a FitConfig) names the hand template the face ids refer to
    (``hand_model``, ``mano_dir``) and goes into ``config``; without it the
    built-in procedural template is assumed and checked against the face
    count. `contact_settings` are the readout settings (default: tau).
    """
    hand_model = getattr(config, "hand_model", "procedural")
    templates = template_faces(sorted(accumulated), hand_model, getattr(config, "mano_dir", None))
    points, maps, optional = {}, {}, {}
    for side, acc in accumulated.items():
        verts, faces = templates[side]
        if acc.per_face.shape[0] != faces.shape[0] or acc.per_vertex.shape[0] != verts.shape[0]:
            raise CaptureError(f"contacts: side {side!r} has {acc.per_face.shape[0]} faces and "
                               f"{acc.per_vertex.shape[0]} vertices, the {hand_model} template {faces.shape[0]} "
                               f"and {verts.shape[0]}; pass the fit's config (its hand_model and mano_dir)")
        per_frame = [(j, frame[side]) for j, frame in enumerate(instant) if side in frame]
        cols: dict[str, np.ndarray] = {"frame": np.concatenate(
            [np.full(len(c), j, dtype=np.int64) for j, c in per_frame] or [np.zeros(0, np.int64)])}
        for name in POINT_FIELDS:
            parts = [getattr(c, name) for _, c in per_frame]
            cols[name] = np.concatenate(parts) if parts else np.zeros((0, 3) if name in ("positions", "normals") else 0)
        points[side] = cols
        maps[side] = (acc.per_vertex, acc.frames_in_contact)
        optional[f"{side}/accumulated_face"] = np.asarray(acc.per_face, dtype=np.float64)
        if acc.per_frame_vertex is not None:
            optional[f"{side}/vertex_contact"] = np.asarray(acc.per_frame_vertex, dtype=np.float64)
    settings: dict[str, Any] = {"contact": dict(contact_settings or {"tau": float(tau)})}
    if config is not None:
        settings["fit"] = config.to_dict()
    return schema_arrays(stamps_ns, tau, settings, templates, points, maps, optional)


def contacts_from_arrays(arrays: Mapping[str, np.ndarray]
                         ) -> tuple[list[dict[str, InstantContact]], dict[str, AccumulatedContact]]:
    """A ``dytact fit`` file read back as per-frame InstantContacts and AccumulatedContacts.

    Needs ``{s}/accumulated_face`` (written by ``dytact fit``, not by ``dytact export``).
    """
    stamps = arrays["stamps_ns"]
    instant: list[dict[str, InstantContact]] = [{} for _ in range(len(stamps))]
    acc = {}
    for side in map(str, arrays["sides"]):
        if f"{side}/accumulated_face" not in arrays:
            raise CaptureError(f"contacts: field '{side}/accumulated_face' is missing (an export of a bag has none)")
        offsets = arrays[f"{side}/contact_offsets"]
        for j in range(len(stamps)):
            rows = slice(int(offsets[j]), int(offsets[j + 1]))
            instant[j][side] = InstantContact(*(arrays[f"{side}/contact_{k}"][rows] for k in
                                                ("positions", "normals", "distance", "value")), side,
                                              arrays[f"{side}/contact_face_id"][rows], int(stamps[j]))
        acc[side] = AccumulatedContact(side, arrays[f"{side}/accumulated_face"], arrays[f"{side}/accumulated_vertex"],
                                       arrays[f"{side}/frames_in_contact"], len(stamps),
                                       arrays.get(f"{side}/vertex_contact"))
    return instant, acc


def _dtype_ok(value: np.ndarray, dtype: str) -> bool:
    return value.dtype.kind == "U" if dtype == "str" else value.dtype == np.dtype(dtype)


def check_contacts(arrays: Mapping[str, np.ndarray], where: str) -> None:
    """Raise CaptureError naming the first key of `arrays` that breaks the schema (missing, dtype, shape)."""
    def field(key: str, dtype: str, shape: tuple[str, ...], sizes: dict[str, int]) -> None:
        if key not in arrays:
            raise CaptureError(f"{where}: field {key!r} is missing")
        value = np.asarray(arrays[key])
        if not _dtype_ok(value, dtype) or value.ndim != len(shape):
            raise CaptureError(f"{where}: field {key!r} is {value.dtype} {value.shape}, expected {dtype} {shape}")
        for letter, n in zip(shape, value.shape):
            expected = int(letter) if letter.isdigit() else sizes.setdefault(letter, n)
            if n != expected:
                raise CaptureError(f"{where}: field {key!r} has shape {value.shape}, expected {letter} = {expected}")

    sizes: dict[str, int] = {}
    for key, (dtype, shape) in TOP_FIELDS.items():
        field(key, dtype, shape, sizes)
    if int(arrays["version"]) != CONTACTS_VERSION:
        raise CaptureError(f"{where}: field 'version' is {int(arrays['version'])}, expected {CONTACTS_VERSION}")
    for side in map(str, arrays["sides"]):
        side_sizes = {"T": sizes["T"], "T+1": sizes["T"] + 1}
        for name, (dtype, shape) in SIDE_FIELDS.items():
            field(f"{side}/{name}", dtype, shape, side_sizes)
        face_id = arrays[f"{side}/contact_face_id"]
        if len(face_id) and (face_id.min() < 0 or face_id.max() >= side_sizes["F"]):
            raise CaptureError(f"{where}: field '{side}/contact_face_id' spans [{face_id.min()}, {face_id.max()}], "
                               f"outside the {side_sizes['F']} faces of '{side}/faces'")
        if int(arrays[f"{side}/contact_offsets"][-1]) != side_sizes["P"]:
            raise CaptureError(f"{where}: field '{side}/contact_offsets' ends at "
                               f"{int(arrays[f'{side}/contact_offsets'][-1])}, expected {side_sizes['P']} points")
    known = set(TOP_FIELDS) | set(OPTIONAL_TOP) | {f"{s}/{k}" for s in map(str, arrays["sides"])
                                               for k in (*SIDE_FIELDS, *OPTIONAL_SIDE)}
    unknown = sorted(set(arrays) - known)
    if unknown:
        raise CaptureError(f"{where}: field(s) {unknown} are not in the contacts schema (version {CONTACTS_VERSION})")


def save_contacts(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Check the arrays against the schema, then write them atomically (temporary file, then rename)."""
    path = Path(path)
    check_contacts(arrays, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    tmp.replace(path)
    return path


def load_contacts(path: str | Path) -> dict[str, np.ndarray]:
    """Read a contacts file (schema version 2); errors name the file and the field.

    Version 1 files are refused with a message: they lack the template faces
    (and ``dytact fit``'s used other key names), so rewrite them with the
    ``dytact fit`` or ``dytact export`` of this version.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: contacts file does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise CaptureError(f"{path}: not a readable .npz ({exc})") from None
    if "version" in arrays and arrays["version"].shape == () and int(arrays["version"]) == 1:
        raise CaptureError(f"{path}: contacts schema version 1 (before the template faces and the one layout of "
                           f"version {CONTACTS_VERSION}); rerun `dytact fit` on the capture or `dytact export` on "
                           "the output bag to rewrite it")
    check_contacts(arrays, str(path))
    return arrays


def read_hdf5(path: str | Path) -> dict[str, np.ndarray]:
    """An HDF5 export (``dytact export --format hdf5``) back as the same flat dict of arrays (strings decoded).

    Needs h5py (``pip install 'dytact[hdf5]'``)."""
    try:
        import h5py
    except ImportError:
        raise CaptureError(f"{path}: reading HDF5 needs h5py: pip install 'dytact[hdf5]'") from None

    out: dict[str, np.ndarray] = {}
    try:
        with h5py.File(path, "r") as f:
            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset):
                    value = obj[()]
                    out[name] = value.astype(str) if value.dtype.kind == "S" else np.asarray(value)
            f.visititems(visit)
    except OSError as exc:
        raise CaptureError(f"{path}: not a readable HDF5 file ({exc})") from None
    return out
