"""The contacts schema as a Parquet table: one row per frame (``dytact export --format parquet``).

Robot-learning pipelines (LeRobot, Hugging Face ``datasets``) read Parquet
tables with one row per frame. This one holds the arrays of the contacts
schema (:mod:`dytact_core.export`) that have a frame axis, one row per frame
t; S the sides (``left``, ``right``), V and F the template's vertices and
faces, P_t frame t's contact points, K the objects:

==============================  =====================================  ===============================================
column                          arrow type                             value in row t
==============================  =====================================  ===============================================
``frame``                       int64                                  t
``stamp_ns``                    int64                                  ``stamps_ns[t]``, capture stamp, nanoseconds
``{s}_vertex_contact``          list<float64> (V)                      ``{s}/vertex_contact[t]``, each vertex's contact
``{s}_contact_positions``       list<fixed_size_list<float64, 3>>      frame t's contact points (world, metres)
``{s}_contact_normals``         list<fixed_size_list<float64, 3>>      their unit normals
``{s}_contact_distance``        list<float64>                          their distance d to the object, metres
``{s}_contact_value``           list<float64>                          their contact value c = 1 - d / tau
``{s}_contact_face_id``         list<int64>                            the template face each lies on
``object_poses``                list<fixed_size_list<float64, 16>>     each object's 4x4 object -> world pose, row-major
``{s}_mano_global_orient``      fixed_size_list<float64, 3>            the tracked MANO parameters (the hand pose),
``{s}_mano_hand_pose``          fixed_size_list<float64, 45>           where the export has them
``{s}_mano_betas``              fixed_size_list<float64, 10>
``{s}_mano_transl``             fixed_size_list<float64, 3>
==============================  =====================================  ===============================================

``{s}_vertex_contact``, ``object_poses`` and ``{s}_mano_*`` are there when the
export has them (see the schema's optional keys). The rest of the schema, the
arrays without a frame axis, is table metadata: the key ``dytact/<array>``
(``dytact/version``, ``dytact/tau``, ``dytact/config``, ``dytact/sides``,
``dytact/right/faces``, ``dytact/right/canonical_vertices``,
``dytact/right/accumulated_vertex`` ...) holds the array as JSON (nested
lists; ``config`` is the JSON of the settings itself). Floats are written
with Python's shortest repr, so they read back bit for bit;
:func:`read_table_contacts` rebuilds the schema's arrays exactly.

    import pyarrow.parquet as pq, json
    table = pq.read_table("contacts.parquet")
    faces = json.loads(table.schema.metadata[b"dytact/right/faces"])
    df = table.to_pandas()                 # or datasets.load_dataset("parquet", data_files=...)
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from dytact_core.errors import ConfigError
from dytact_core.export import OPTIONAL_SIDE, check_contacts

PARQUET_INSTALL = "pip install 'dytact[parquet]' (pyarrow, pandas)"
META_PREFIX = "dytact/"
POINT_COLUMNS = ("positions", "normals", "distance", "value", "face_id")  # {s}_contact_*
MANO_SIZES = {"mano_global_orient": 3, "mano_hand_pose": 45, "mano_betas": 10, "mano_transl": 3}
# Optional per-side arrays with a frame axis: each a column of its own.
FRAME_SIDE = ("vertex_contact", *MANO_SIZES)
assert set(FRAME_SIDE) <= set(OPTIONAL_SIDE)


def require_pyarrow():
    """The pyarrow module, or a ConfigError saying how to install it."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ConfigError(f"export --format parquet needs pyarrow, which is not installed: {PARQUET_INSTALL}") from None
    return pyarrow


def contacts_table(arrays: Mapping[str, np.ndarray]):
    """The contacts schema's `arrays` as a pyarrow Table, one row per frame (the layout above)."""
    pa = require_pyarrow()
    check_contacts(arrays, "contacts")
    stamps = np.asarray(arrays["stamps_ns"], dtype=np.int64)
    T = len(stamps)
    columns: dict[str, Any] = {"frame": pa.array(np.arange(T, dtype=np.int64)), "stamp_ns": pa.array(stamps)}
    per_frame = {"stamps_ns"}
    for side in map(str, arrays["sides"]):
        offsets = np.asarray(arrays[f"{side}/contact_offsets"], dtype=np.int32)
        for name in POINT_COLUMNS:
            key = f"{side}/contact_{name}"
            values = np.asarray(arrays[key])
            flat = pa.array(values.reshape(-1))
            if values.ndim == 2:
                flat = pa.FixedSizeListArray.from_arrays(flat, 3)
            columns[f"{side}_contact_{name}"] = pa.ListArray.from_arrays(pa.array(offsets), flat)
            per_frame.add(key)
        per_frame |= {f"{side}/contact_offsets", f"{side}/contact_frame"}
        for name in FRAME_SIDE:
            key = f"{side}/{name}"
            if key in arrays:
                values = np.asarray(arrays[key], dtype=np.float64).reshape(T, -1)
                columns[f"{side}_{name}"] = _fixed_rows(pa, values) if name in MANO_SIZES else pa.ListArray.from_arrays(
                    pa.array(np.arange(T + 1, dtype=np.int32) * values.shape[1]), pa.array(values.reshape(-1)))
                per_frame.add(key)
    if "object_poses" in arrays:
        poses = np.asarray(arrays["object_poses"], dtype=np.float64)
        K = poses.shape[1]
        inner = pa.FixedSizeListArray.from_arrays(pa.array(poses.reshape(-1)), 16)
        columns["object_poses"] = pa.ListArray.from_arrays(pa.array(np.arange(T + 1, dtype=np.int32) * K), inner)
        per_frame.add("object_poses")
    metadata = {f"{META_PREFIX}{key}".encode(): _to_json(key, value) for key, value in arrays.items()
                if key not in per_frame}
    return pa.table(columns, metadata=metadata)


def _fixed_rows(pa, values: np.ndarray):
    """(T, n) -> a fixed_size_list<float64, n> column."""
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _to_json(key: str, value: np.ndarray) -> bytes:
    value = np.asarray(value)
    if key == "config":
        return str(value).encode()  # the schema's config is JSON already
    # Strict JSON: a NaN (tau unknown, say) is written as null, and read back as NaN.
    return json.dumps(_finite_or_none(value.tolist()), allow_nan=False).encode()


def _finite_or_none(x):
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_parquet(path: str | Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write the arrays as a Parquet table (the caller makes it atomic: :func:`dytact_core.paths.atomic_output`)."""
    require_pyarrow()
    import pyarrow.parquet as pq

    path = Path(path)
    pq.write_table(contacts_table(arrays), path, compression="zstd")
    return path


def read_table_contacts(table, where: str = "parquet") -> dict[str, np.ndarray]:
    """A table of :func:`contacts_table` back as the contacts schema's arrays, exactly as written."""
    from dytact_core.export import SIDE_FIELDS, TOP_FIELDS

    meta = {k.decode(): v for k, v in (table.schema.metadata or {}).items() if k.startswith(META_PREFIX.encode())}
    if f"{META_PREFIX}version" not in meta:
        raise ConfigError(f"{where}: not a DyTact contacts table (no '{META_PREFIX}version' in its metadata)")
    out: dict[str, np.ndarray] = {}
    for key, raw in meta.items():
        name = key[len(META_PREFIX):]
        if name == "config":
            out[name] = np.array(raw.decode())
            continue
        dtype = (TOP_FIELDS.get(name) or SIDE_FIELDS.get(name.split("/", 1)[-1]) or ("float64",))[0]
        out[name] = np.array(json.loads(raw), dtype=str if dtype == "str" else dtype)
    T = table.num_rows
    out["stamps_ns"] = table.column("stamp_ns").to_numpy().astype(np.int64)
    names = set(table.column_names)
    for side in map(str, out["sides"]):
        offsets = None
        for name in POINT_COLUMNS:
            col = table.column(f"{side}_contact_{name}").combine_chunks()
            flat = col.flatten()
            values = (flat.flatten() if name in ("positions", "normals") else flat).to_numpy(zero_copy_only=False)
            dtype = np.int64 if name == "face_id" else np.float64
            out[f"{side}/contact_{name}"] = values.astype(dtype).reshape((-1, 3) if name in ("positions", "normals")
                                                                         else (-1,))
            offsets = np.asarray(col.offsets, dtype=np.int64) - int(col.offsets[0].as_py())
        out[f"{side}/contact_offsets"] = offsets
        out[f"{side}/contact_frame"] = np.repeat(np.arange(T, dtype=np.int64), np.diff(offsets))
        for name in FRAME_SIDE:
            if f"{side}_{name}" in names:
                col = table.column(f"{side}_{name}").combine_chunks()
                out[f"{side}/{name}"] = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64).reshape(T, -1)
    if "object_poses" in names:
        col = table.column("object_poses").combine_chunks()
        out["object_poses"] = col.flatten().flatten().to_numpy(zero_copy_only=False).reshape(T, -1, 4, 4)
    check_contacts(out, where)
    return out


def read_parquet(path: str | Path) -> dict[str, np.ndarray]:
    """A Parquet export back as the contacts schema's arrays; errors name the file."""
    require_pyarrow()
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: Parquet file does not exist")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a file that is not Parquet
        raise ConfigError(f"{path}: not a readable Parquet file ({type(exc).__name__}: {exc})") from None
    return read_table_contacts(table, str(path))
