"""A PyTorch ``Dataset`` over any contacts export (npz, HDF5, Parquet), one item per frame.

    from torch.utils.data import DataLoader
    from dytact_core.learn.dataset import ContactFrames, collate_contacts
    frames = ContactFrames("contacts.parquet")          # or contacts.npz / .h5
    loader = DataLoader(frames, batch_size=4, collate_fn=collate_contacts)

An item (``frames[t]``) is a dict of tensors; S the sides, V the template
vertices, P_t frame t's contact points, K the objects:

==============================  ================  ==========================================================
key                             shape, dtype      value
==============================  ================  ==========================================================
``frame``                       () int64          t
``stamp_ns``                    () int64          capture stamp, nanoseconds
``{s}/contact_positions``       (P_t, 3) float    frame t's contact points (world, metres)
``{s}/contact_normals``         (P_t, 3) float    their unit normals
``{s}/contact_distance``        (P_t,) float      their distance to the object, metres
``{s}/contact_value``           (P_t,) float      their contact value c
``{s}/contact_face_id``         (P_t,) int64      the template face each lies on
``{s}/vertex_contact``          (V,) float        each vertex's contact at t (where the export has it)
``object_poses``                (K, 4, 4) float   object -> world (where the export has it)
``{s}/mano_*``                  (n,) float        the tracked MANO parameters (where the export has them)
==============================  ================  ==========================================================

"float" is the `dtype` given (default float32). The rest of the file (faces,
canonical vertices, the accumulated maps, tau, config) is the same for every
frame: the Dataset's attributes :attr:`ContactFrames.faces`,
:attr:`~ContactFrames.canonical_vertices`, :attr:`~ContactFrames.tau`,
:attr:`~ContactFrames.config`.

:func:`collate_contacts` batches B items: every key with the same shape in
each item is stacked to (B, ...); the contact points, whose number differs
from frame to frame, are concatenated to (sum P_t, ...), with
``{s}/contact_batch`` (sum P_t,) int64 the item each point belongs to and
``{s}/contact_counts`` (B,) int64 the points per item (the layout of graph
libraries' batches: ``positions[batch == i]`` are item i's points).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from dytact_core.errors import ConfigError
from dytact_core.export import OPTIONAL_SIDE, POINT_FIELDS, check_contacts

POINT_KEYS = tuple(f"contact_{name}" for name in POINT_FIELDS)  # {s}/contact_*, P_t rows per frame


def load_export(path: str | Path) -> dict[str, np.ndarray]:
    """The contacts schema's arrays from an export, by suffix: .npz, .h5 / .hdf5, or .parquet."""
    from dytact_core.export import load_contacts, read_hdf5

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return load_contacts(path)
    if suffix in (".h5", ".hdf5"):
        if not path.is_file():
            raise ConfigError(f"{path}: HDF5 file does not exist")
        arrays = read_hdf5(path)
        check_contacts(arrays, str(path))
        return arrays
    if suffix == ".parquet":
        from dytact_core.learn.parquet import read_parquet

        return read_parquet(path)
    raise ConfigError(f"{path}: unknown export format {suffix!r}; expected .npz, .h5, .hdf5 or .parquet")


class ContactFrames(Dataset):
    """Frames of a contacts export as dicts of tensors, one per frame.

    `source` is an export's path or the schema's arrays themselves; `dtype` the
    float type of the tensors.
    """

    def __init__(self, source: str | Path | Mapping[str, np.ndarray], dtype: Any = None) -> None:
        arrays = load_export(source) if isinstance(source, (str, Path)) else dict(source)
        if not isinstance(source, (str, Path)):
            check_contacts(arrays, "ContactFrames")
        self.arrays = arrays
        self.dtype = dtype or torch.float32
        self.sides = [str(s) for s in arrays["sides"]]
        self.stamps_ns = np.asarray(arrays["stamps_ns"], dtype=np.int64)
        self.tau = float(arrays["tau"])
        self.config = json.loads(str(arrays["config"]))
        self.faces = {s: torch.from_numpy(arrays[f"{s}/faces"]) for s in self.sides}
        self.canonical_vertices = {s: torch.from_numpy(arrays[f"{s}/canonical_vertices"]).to(self.dtype)
                                   for s in self.sides}
        self.accumulated_vertex = {s: torch.from_numpy(arrays[f"{s}/accumulated_vertex"]).to(self.dtype)
                                   for s in self.sides}
        self.per_frame_keys = [f"{s}/{k}" for s in self.sides for k in OPTIONAL_SIDE
                               if k != "accumulated_face" and f"{s}/{k}" in arrays]
        if "object_poses" in arrays:
            self.per_frame_keys.append("object_poses")

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def __getitem__(self, t: int) -> dict[str, Any]:
        if not -len(self) <= t < len(self):
            raise IndexError(f"ContactFrames: frame {t} outside [0, {len(self)})")
        t = int(t) % len(self)
        item: dict[str, Any] = {"frame": torch.tensor(t, dtype=torch.int64),
                                "stamp_ns": torch.tensor(int(self.stamps_ns[t]), dtype=torch.int64)}
        for side in self.sides:
            a, b = (int(x) for x in self.arrays[f"{side}/contact_offsets"][t:t + 2])
            for key in POINT_KEYS:
                rows = torch.from_numpy(np.ascontiguousarray(self.arrays[f"{side}/{key}"][a:b]))
                item[f"{side}/{key}"] = rows if key == "contact_face_id" else rows.to(self.dtype)
        for key in self.per_frame_keys:
            item[key] = torch.from_numpy(np.ascontiguousarray(self.arrays[key][t])).to(self.dtype)
        return item


def collate_contacts(batch: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """B items of :class:`ContactFrames` as one batch (see the module docstring)."""
    if not batch:
        raise ConfigError("collate_contacts: empty batch")
    out: dict[str, Any] = {}
    for key in batch[0]:
        parts = [item[key] for item in batch]
        if key.split("/", 1)[-1] in POINT_KEYS:
            out[key] = torch.cat(parts)
        else:
            out[key] = torch.stack(parts)
    sides = sorted({key.split("/", 1)[0] for key in batch[0] if key.endswith("/contact_value")})
    for side in sides:
        counts = torch.tensor([len(item[f"{side}/contact_value"]) for item in batch], dtype=torch.int64)
        out[f"{side}/contact_counts"] = counts
        out[f"{side}/contact_batch"] = torch.repeat_interleave(torch.arange(len(batch)), counts)
    return out
