"""Robot-learning export: a DyTact output bag as per-frame arrays (npz, HDF5, Parquet), and a streaming iterator.

``dytact export OUT.mcap --format npz|hdf5|parquet`` reads the output of ``dytact
replay`` / ``dytact process`` (or of a recorder on a live graph) and writes
the contacts schema of :mod:`dytact_core.export` (version 2, the same file
``dytact fit`` writes): tau from the bag's contact config, ``config`` the
bag's fit and contact settings, the template faces and vertices of the hand
model the bag was made with, and the optional ``{s}/vertex_contact``,
``object_poses`` and ``{s}/mano_*`` where the bag has them. It has no
``{s}/accumulated_face``: the bag's map is per vertex.

The HDF5 file holds the same arrays as datasets (``{s}/...`` as groups),
with ``version`` and ``tau`` as root attributes too. The Parquet table has
one row per frame (:mod:`dytact_core.learn.parquet`). ``dytact export`` also
takes a ``dytact fit`` contacts.npz, to write it in another format.

For pipelines that stream, :func:`iter_contacts` yields one
:class:`ContactFrame` per frame from a bag, without holding the bag in memory.
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np

from dytact_core.errors import BagError
from dytact_core.export import (  # noqa: F401  (read_hdf5: read back what write_hdf5 writes)
    CONTACTS_VERSION,
    check_contacts,
    read_hdf5,
    save_contacts,
    schema_arrays,
    template_faces,
)
from dytact_core.paths import atomic_output, refuse_existing

from ..msg.outputs import (
    CONTACT_ACCUMULATED,
    CONTACT_INSTANT,
    OBJECT_POSES,
    SIDE_CODES,
    SIDE_NAMES,
    accumulated_from_msg,
    bag_configs,
    instant_from_msg,
    poses_from_msg,
)
from .mcap import BagReader

_MANO = {"left": "/hand/left/mano", "right": "/hand/right/mano"}


class ContactFrame(NamedTuple):
    """One frame of a contact bag.

    stamp_ns : capture stamp, nanoseconds
    instant : (P,) structured array: x y z, normal_x/y/z, distance, value, side, face_id
    accumulated : side -> {vertices (V, 3), value (V,), frames_in_contact (V,), rgb (V, 3)}, the map after
        this frame (None if the bag has no map for it)
    object_poses : (K, 4, 4) object -> world, or None
    mano : side -> {global_orient, hand_pose, betas, transl}, or {} when not recorded
    """

    stamp_ns: int
    instant: np.ndarray
    accumulated: dict | None
    object_poses: np.ndarray | None
    mano: dict


def iter_contacts(bag: str | Path) -> Iterator[ContactFrame]:
    """Frames of a contact bag in stamp order, as each frame's last message is read.

    The messages of one frame share its stamp; a frame is complete when a
    message with a later stamp arrives (or the bag ends).
    """
    from ..msg.convert import joint_state_to_mano

    topics = [CONTACT_INSTANT, CONTACT_ACCUMULATED, OBJECT_POSES, *_MANO.values()]
    with BagReader(bag) as reader:
        if CONTACT_INSTANT not in reader.topics:
            raise BagError(f"{bag}: no {CONTACT_INSTANT!r} topic (has {sorted(reader.topics)}); "
                           "is it an output of `dytact replay` or `dytact process`?")
        current: dict[str, Any] = {}
        stamp = None
        for m in reader.decoded([t for t in topics if t in reader.topics]):
            if stamp is not None and m.log_time_ns != stamp:
                if CONTACT_INSTANT in current:
                    yield _frame(stamp, current)
                current = {}
            stamp = m.log_time_ns
            if m.topic in _MANO.values():
                current.setdefault("mano", {})[m.topic.split("/")[2]] = joint_state_to_mano(m.msg, where=m.topic)
            else:
                current[m.topic] = m.msg
        if stamp is not None and CONTACT_INSTANT in current:
            yield _frame(stamp, current)


def _frame(stamp: int, msgs: dict[str, Any]) -> ContactFrame:
    acc = msgs.get(CONTACT_ACCUMULATED)
    poses = msgs.get(OBJECT_POSES)
    return ContactFrame(
        stamp_ns=int(stamp),
        instant=instant_from_msg(msgs[CONTACT_INSTANT]),
        accumulated=accumulated_from_msg(acc) if acc is not None else None,
        object_poses=poses_from_msg(poses) if poses is not None else None,
        mano=msgs.get("mano", {}),
    )


def bag_settings(bag: str | Path, tau: float = float("nan")) -> tuple[float, dict[str, Any]]:
    """The contact threshold and the settings a contact bag was made with.

    The bag's ``/dytact/contact/config`` record gives tau; a `tau` given
    here must agree with it, and is the only source for bags without one
    (NaN when neither says).
    """
    with BagReader(bag) as reader:
        configs = bag_configs(reader)
    settings = {name: configs[topic] for topic, name in (("/dytact/fit/config", "fit"),
                                                          ("/dytact/contact/config", "contact")) if topic in configs}
    recorded = settings.get("contact", {}).get("tau")
    if recorded is not None:
        if not isinstance(recorded, (int, float)) or not recorded > 0:
            raise BagError(f"{bag}: metadata 'dytact_contact_config' field 'tau' is {recorded!r}, expected metres > 0")
        if np.isfinite(tau) and not np.isclose(tau, recorded, rtol=0, atol=1e-12):
            raise BagError(f"{bag}: --tau {tau:g} disagrees with the tau the bag was made with ({recorded:g})")
        tau = float(recorded)
    return float(tau), settings


def bag_arrays(bag: str | Path, tau: float = float("nan")) -> dict[str, np.ndarray]:
    """The contacts schema's arrays (:mod:`dytact_core.export`) from a contact bag (tau from the bag when it
    records one)."""
    tau, settings = bag_settings(bag, tau)
    frames = list(iter_contacts(bag))
    if not frames:
        raise BagError(f"{bag}: no contact frames")
    sides = sorted({SIDE_NAMES[int(c)] for f in frames for c in np.unique(f.instant["side"])} |
                   {s for f in frames if f.accumulated for s in f.accumulated})
    hand_model = settings.get("contact", {}).get("hand_model", settings.get("fit", {}).get("hand_model", "procedural"))
    templates = template_faces(sides, hand_model, settings.get("fit", {}).get("mano_dir"))
    T = len(frames)
    optional: dict[str, np.ndarray] = {}
    if all(f.object_poses is not None for f in frames):
        optional["object_poses"] = np.stack([f.object_poses for f in frames]).astype(np.float64)
    points, maps = {}, {}
    for side in sides:
        code = SIDE_CODES[side]
        verts, faces = templates[side]
        rows = [f.instant[f.instant["side"] == code] for f in frames]
        pts = np.concatenate(rows)
        points[side] = {
            "frame": np.repeat(np.arange(T), [len(r) for r in rows]),
            "positions": np.stack([pts[a] for a in "xyz"], axis=1),
            "normals": np.stack([pts[f"normal_{a}"] for a in "xyz"], axis=1),
            "distance": pts["distance"], "value": pts["value"], "face_id": pts["face_id"],
        }
        maps_of_side = [f.accumulated[side] if f.accumulated and side in f.accumulated else None for f in frames]
        known = [m for m in maps_of_side if m is not None]
        if not known:
            raise BagError(f"{bag}: no {CONTACT_ACCUMULATED!r} map for side {side!r}")
        if known[-1]["value"].shape[0] != verts.shape[0]:
            raise BagError(f"{bag}: the {side} map has {known[-1]['value'].shape[0]} vertices, the {hand_model} "
                           f"template {verts.shape[0]}")
        totals = np.zeros((T, verts.shape[0]))
        running = np.zeros(verts.shape[0])
        for t, m in enumerate(maps_of_side):
            running = m["value"] if m is not None else running
            totals[t] = running
        # Each map is the running sum, so a frame's own contact is the step from the previous map.
        optional[f"{side}/vertex_contact"] = np.diff(totals, axis=0, prepend=0.0)
        maps[side] = (known[-1]["value"], known[-1]["frames_in_contact"])
        if all(side in f.mano for f in frames):
            for key in ("global_orient", "hand_pose", "betas", "transl"):
                optional[f"{side}/mano_{key}"] = np.stack([f.mano[side][key] for f in frames]).astype(np.float64)
    stamps = np.array([f.stamp_ns for f in frames], dtype=np.int64)
    return schema_arrays(stamps, tau, settings, templates, points, maps, optional)


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Atomically write the arrays as a compressed ``.npz`` (the core's contacts writer)."""
    return save_contacts(path, arrays)


def write_hdf5(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write the arrays as HDF5 datasets (needs h5py: ``pip install dytact[hdf5]``)."""
    check_contacts(arrays, str(path))
    try:
        import h5py
    except ImportError:
        raise BagError("export --format hdf5 needs h5py: pip install h5py (or dytact[hdf5])") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    # Built in memory, written by Python: a full disk is an OSError naming the file, not HDF5's
    # RuntimeError at close (which also left the half-written file open).
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        for key, value in arrays.items():
            if value.dtype.kind == "U":
                f.create_dataset(key, data=value.astype("S"))
            else:
                f.create_dataset(key, data=value, compression="gzip" if value.size > 64 else None)
        f.attrs["version"] = CONTACTS_VERSION
        f.attrs["tau"] = float(arrays["tau"])
    tmp.write_bytes(buffer.getbuffer())
    tmp.replace(path)
    return path


FORMATS = ("npz", "hdf5", "parquet")
SUFFIXES = {"npz": ".npz", "hdf5": ".h5", "parquet": ".parquet"}
REPLACEABLE = dict(kind="file", what="an npz, HDF5 or Parquet export (contacts schema)")


def check_format(fmt: str) -> None:
    """Refuse an unknown format, and parquet without pyarrow (before any reading)."""
    if fmt not in FORMATS:
        raise BagError(f"export: format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "parquet":
        from dytact_core.learn.parquet import require_pyarrow

        require_pyarrow()


def export_bag(bag: str | Path, out: str | Path, fmt: str = "npz", input_bag: str | Path | None = None,
               tau: float = float("nan"), overwrite: bool = False) -> dict[str, np.ndarray]:
    """Export `bag` to `out` in `fmt` ("npz", "hdf5" or "parquet"); returns the arrays.

    `input_bag` supplies the MANO poses when the output bag did not record
    them. An existing `out` is refused unless `overwrite`, and then too
    unless it is an earlier export (:func:`is_export`; never a folder); the
    file is written beside it and renamed into place
    (:func:`dytact_core.paths.atomic_output`).
    """
    check_format(fmt)
    refuse_existing(out, overwrite, replaces=is_export, **REPLACEABLE)  # before reading the bag, which takes a while
    arrays = bag_arrays(bag, tau)
    if input_bag is not None:
        _add_input_mano(arrays, input_bag)
    write_export(arrays, out, fmt, overwrite, inputs=[bag] + ([input_bag] if input_bag is not None else []))
    return arrays


def write_export(arrays: dict[str, np.ndarray], out: str | Path, fmt: str, overwrite: bool = False,
                 inputs: list = ()) -> Path:
    """Write the schema's arrays to `out` in `fmt`, whole or not at all (an earlier export only is replaced)."""
    from dytact_core.learn.parquet import write_parquet

    check_format(fmt)
    writer = {"npz": write_npz, "hdf5": write_hdf5, "parquet": write_parquet}[fmt]
    with atomic_output(out, overwrite, inputs=list(inputs), replaces=is_export, **REPLACEABLE) as staged:
        writer(staged, arrays)
    return Path(out)


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_PARQUET_SIGNATURE = b"PAR1"


def is_export(path: Path) -> bool:
    """Whether `path` is a file ``export`` may replace: an npz holding the schema's ``version``, HDF5, or Parquet."""
    import zipfile

    try:
        with open(path, "rb") as f:
            head = f.read(len(_HDF5_SIGNATURE))
            if head == _HDF5_SIGNATURE or head.startswith(_PARQUET_SIGNATURE):
                return True
        with zipfile.ZipFile(path) as z:
            return "version.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def _add_input_mano(arrays: dict[str, np.ndarray], input_bag: str | Path) -> None:
    from ..msg.convert import joint_state_to_mano

    stamps = {int(s): t for t, s in enumerate(arrays["stamps_ns"])}
    with BagReader(input_bag) as reader:
        for side in arrays["sides"]:
            topic = _MANO[str(side)]
            if topic not in reader.topics or f"{side}/mano_transl" in arrays:
                continue
            rows: dict[int, dict] = {}
            for m in reader.decoded([topic]):
                if m.log_time_ns in stamps:
                    rows[stamps[m.log_time_ns]] = joint_state_to_mano(m.msg, where=topic)
            if len(rows) != len(stamps):
                raise BagError(f"{input_bag}: {topic!r} has {len(rows)} of the {len(stamps)} frame stamps")
            for key in ("global_orient", "hand_pose", "betas", "transl"):
                arrays[f"{side}/mano_{key}"] = np.stack([rows[t][key] for t in range(len(stamps))]).astype(np.float64)
