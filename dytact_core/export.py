"""Contact results on disk: one `.npz` of plain arrays, readable without DyTact.

Schema (version 1; P_s is the total number of contact points of side s over
all frames, T the frames, V and F the hand template's vertices and faces):

- ``version`` () int, ``tau`` () float (metres), ``stamps_ns`` (T,) int64
- ``sides`` (S,) str, the hands present
- for each side s:
  - ``{s}/accumulated_vertex`` (V,) float64: sum over frames of contact value c
  - ``{s}/accumulated_face`` (F,) float64
  - ``{s}/frames_in_contact`` (V,) int64
  - ``{s}/frame`` (P_s,) int64: frame index of each contact point
  - ``{s}/positions`` (P_s, 3), ``{s}/normals`` (P_s, 3) float64, world
  - ``{s}/distance`` (P_s,) float64 metres, ``{s}/value`` (P_s,) float64 in (0, 1]
  - ``{s}/face_id`` (P_s,) int64: template face of the readout point (the face
    its surfel is bound to, or the mesh face it samples)

    data = np.load("contacts.npz")
    in_frame_5 = data["right/frame"] == 5
    points = data["right/positions"][in_frame_5]
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dytact_core.contact import AccumulatedContact, InstantContact
from dytact_core.errors import CaptureError

CONTACTS_VERSION = 1
_FIELDS = ("positions", "normals", "distance", "value", "face_id")


def contacts_to_arrays(
    instant: list[dict[str, InstantContact]],
    accumulated: dict[str, AccumulatedContact],
    stamps_ns: np.ndarray,
    tau: float,
) -> dict[str, np.ndarray]:
    """The arrays of the schema above."""
    out: dict[str, np.ndarray] = {
        "version": np.array(CONTACTS_VERSION),
        "tau": np.array(float(tau)),
        "stamps_ns": np.asarray(stamps_ns, dtype=np.int64),
        "sides": np.array(sorted(accumulated), dtype=str),
    }
    for side, acc in accumulated.items():
        out[f"{side}/accumulated_vertex"] = acc.per_vertex
        out[f"{side}/accumulated_face"] = acc.per_face
        out[f"{side}/frames_in_contact"] = acc.frames_in_contact
        per_frame = [(j, frame[side]) for j, frame in enumerate(instant) if side in frame]
        out[f"{side}/frame"] = np.concatenate(
            [np.full(len(c), j, dtype=np.int64) for j, c in per_frame] or [np.zeros(0, np.int64)]
        )
        for name in _FIELDS:
            parts = [getattr(c, name) for _, c in per_frame]
            empty = np.zeros((0, 3) if name in ("positions", "normals") else 0)
            out[f"{side}/{name}"] = np.concatenate(parts) if parts else empty
    return out


def save_contacts(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write the arrays atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    tmp.replace(path)
    return path


def load_contacts(path: str | Path) -> dict[str, np.ndarray]:
    """Read a contacts file; errors name the file and the missing field."""
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: contacts file does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise CaptureError(f"{path}: not a readable .npz ({exc})") from None
    if "version" not in arrays or int(arrays["version"]) != CONTACTS_VERSION:
        raise CaptureError(f"{path}: field 'version' is {arrays.get('version')!r}, expected {CONTACTS_VERSION}")
    for side in arrays.get("sides", []):
        for name in ("accumulated_vertex", "frame") + _FIELDS:
            if f"{side}/{name}" not in arrays:
                raise CaptureError(f"{path}: field '{side}/{name}' is missing")
    return arrays
