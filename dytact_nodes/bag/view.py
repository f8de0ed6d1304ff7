"""What ``dytact view`` shows of a processed bag (the output of ``dytact process`` / ``dytact replay``).

The contacts come from the bag as ``dytact export`` reads them
(:func:`dytact_nodes.bag.export.bag_arrays`), the corrected hand mesh from
``/dytact/hand/mesh`` and the object surfels from ``/dytact/surfels/object``.
An output bag holds no images: the input bag it was made from (``--input``)
gives the cameras, their images, the tracked hands (posed with the bag's hand
model) and, for a synthetic capture, the ground truth.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from dytact_core.errors import BagError
from dytact_core.viz.recording import ViewData, add_truth

from ..msg.convert import pointcloud_from_msg, rgb_from_float
from ..msg.outputs import HAND_MESH, SURFELS_OBJECT, hand_meshes_from_msg
from .export import bag_arrays, bag_settings
from .mcap import BagReader


def bag_view_data(bag: str | Path, input_bag: str | Path | None = None) -> ViewData:
    """The :class:`~dytact_core.viz.recording.ViewData` of an output bag (and of its input bag, when given)."""
    contacts = bag_arrays(bag)
    data = ViewData(contacts, source=str(bag))
    index = {int(s): t for t, s in enumerate(contacts["stamps_ns"])}
    meshes: dict[str, list] = {s: [None] * len(index) for s in data.sides}
    surfels: list = [None] * len(index)
    with BagReader(bag) as reader:
        topics = [t for t in (HAND_MESH, SURFELS_OBJECT) if t in reader.topics]
        for m in reader.decoded(topics):
            t = index.get(m.log_time_ns)
            if t is None:
                continue
            if m.topic == HAND_MESH:
                for side, verts in hand_meshes_from_msg(m.msg).items():
                    if side in meshes:
                        meshes[side][t] = verts
            else:
                cloud = pointcloud_from_msg(m.msg, SURFELS_OBJECT)
                surfels[t] = (np.stack([cloud[a].astype(np.float64) for a in "xyz"], axis=1),
                              rgb_from_float(cloud["rgb"]))
    for side, frames in meshes.items():
        if all(v is not None for v in frames):
            data.hand_mesh[side] = np.stack(frames)
    if all(s is not None for s in surfels):
        data.object_surfels = surfels
    if input_bag is not None:
        _add_input(data, bag, input_bag)
    return data


def _add_input(data: ViewData, bag: str | Path, input_bag: str | Path) -> None:
    """Cameras, images, tracked hands and ground truth from the input bag."""
    from dytact_core.fit.model import posed_vertices
    from dytact_core.hands import load_hand_model

    from .capture import bag_to_capture_dir

    with tempfile.TemporaryDirectory() as tmp:
        capture = bag_to_capture_dir(input_bag, Path(tmp) / "capture").capture
    frame_of = {int(s): t for t, s in enumerate(capture.stamps_ns)}
    missing = [int(s) for s in data.stamps_ns if int(s) not in frame_of]
    if missing:
        raise BagError(f"{input_bag}: has no frame at stamp {missing[0]} of {bag} ({len(missing)} stamps missing); "
                       "is it the input that bag was made from?")
    rows = [frame_of[int(s)] for s in data.stamps_ns]
    capture = capture.subset(frames=rows) if rows != list(range(capture.num_frames)) else capture
    data.cameras = list(capture.cameras)
    data.images = [f.images for f in capture.frames]
    _, settings = bag_settings(bag)
    fit = settings.get("fit", {})
    kind = settings.get("contact", {}).get("hand_model", fit.get("hand_model", "procedural"))
    for side in data.sides:
        if side in capture.hands:
            model = load_hand_model(side=side, kind=kind, mano_dir=fit.get("mano_dir"))
            data.tracked_mesh[side] = posed_vertices(model, capture.hands[side], str(input_bag)).double().numpy()
    add_truth(data, capture)
