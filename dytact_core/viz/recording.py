"""A Rerun recording (.rrd) of a fit or a processed bag: ``dytact view``.

A contact sequence is 3D and changes over time; the recording shows it on
the timeline ``stamp`` (the capture stamps, as timestamps) and ``frame``
(the frame index). Entity paths (S the sides, C the camera names, K the
objects):

=======================================  ==========================================================
entity                                   what
=======================================  ==========================================================
``world/cameras/{C}``                    the camera as a pinhole (static; C escaped as Rerun's entity
                                         path parts are), its image per frame at
                                         ``world/cameras/{C}/image``
``world/hand/{s}/corrected``             the fitted (corrected) hand mesh per frame, its vertices
                                         coloured by the frame's contact (``{s}/vertex_contact``)
                                         in the map of :func:`dytact_core.viz.heatmap.heat`; the raw
                                         values ride along as the component ``contact`` (grey and
                                         no values for a contacts.npz of an older fit, without
                                         ``{s}/vertex_contact``)
``world/hand/{s}/tracked``               the tracked MANO mesh, for comparison (hidden by default)
``world/object/surfels``                 the object surfel centres per frame, in their fitted colour
``world/object/pose{K}``                 object K's pose (object -> world) per frame, as axes
``world/contact/{s}``                    the instant contact points, coloured by c; components
                                         ``value`` and ``distance`` hold c and d
``world/contact/{s}/normals``            their normals (arrows of :data:`NORMAL_LENGTH` metres)
``world/truth/{s}``                      ground truth only: the true hand vertices in contact
                                         (d < tau), coloured by the true c; ``value`` holds it
``canonical/{s}/accumulated``            the accumulated map on the canonical hand: per frame the
                                         running sum of ``{s}/vertex_contact`` (the last one is
                                         ``{s}/accumulated_vertex``; without per-frame maps the
                                         final map, static), coloured by min(sum, 1) like the
                                         heatmap PNGs; the component ``contact`` holds the sum
``canonical/{s}/truth``                  ground truth only: the true accumulated map, alike, beside
                                         it (:data:`TRUTH_SHIFT` hand widths across)
=======================================  ==========================================================

The colour map is not invertible below 0.05 (all grey), which is why the raw
values are logged next to every coloured mesh and point cloud. The saved
blueprint lays out the world, the canonical hand and the camera images, with
the tracked mesh hidden.

Needs rerun-sdk (the ``viz`` extra); it is imported here only.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dytact_core.cameras import Camera
from dytact_core.errors import ConfigError
from dytact_core.viz.heatmap import contact_colors

NORMAL_LENGTH = 0.01  # metres, the arrows of the contact normals
AXIS_LENGTH = 0.05  # metres, the axes of an object pose
TRACKED_GREY = (150, 150, 150)
TRUTH_SHIFT = 1.5  # hand widths between the accumulated map and the true one on the canonical hand
VIZ_INSTALL = "pip install 'dytact[viz]' (rerun-sdk)"


def require_rerun():
    """The rerun module, or a ConfigError saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise ConfigError(f"view: needs rerun-sdk, which is not installed: {VIZ_INSTALL}") from None
    return rerun


@dataclass
class ViewData:
    """What a recording shows, whatever it came from (a fit folder, a processed bag).

    contacts : the contacts schema's arrays (:mod:`dytact_core.export`): stamps, points, maps
    cameras, images : the capture's cameras and T x C images (RGB uint8), or none
    hand_mesh : side -> (T, V, 3) the corrected hand mesh per frame (world)
    tracked_mesh : side -> (T, V, 3) the tracked MANO mesh per frame (world)
    object_surfels : T x (centres (M, 3), colours (M, 3) uint8), or None
    truth : side -> ((T, V, 3) true hand vertices, (T, V) true contact value c), synthetic captures only
    tau : the ground truth's contact threshold (for `truth`)
    source : what it was read from, for messages
    """

    contacts: dict[str, np.ndarray]
    cameras: list[Camera] = field(default_factory=list)
    images: list[list[np.ndarray]] | None = None
    hand_mesh: dict[str, np.ndarray] = field(default_factory=dict)
    tracked_mesh: dict[str, np.ndarray] = field(default_factory=dict)
    object_surfels: list[tuple[np.ndarray, np.ndarray]] | None = None
    truth: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    tau: float = float("nan")
    source: str = "view"

    @property
    def sides(self) -> list[str]:
        return [str(s) for s in self.contacts["sides"]]

    @property
    def stamps_ns(self) -> np.ndarray:
        return np.asarray(self.contacts["stamps_ns"], dtype=np.int64)

    def running_maps(self, side: str) -> np.ndarray | None:
        """(T, V) the accumulated map after each frame (running sum of ``{s}/vertex_contact``), or None."""
        per_frame = self.contacts.get(f"{side}/vertex_contact")
        return None if per_frame is None else np.cumsum(per_frame, axis=0)


def fit_view_data(folder: str | Path, capture_dir: str | Path | None = None) -> ViewData:
    """The :class:`ViewData` of a ``dytact fit`` output folder (contacts.npz, checkpoint.pt, summary.json).

    The capture (cameras, images, tracked hands, ground truth) is the one
    summary.json names (a relative name: from here, else from beside the
    folder), or `capture_dir`; the meshes and surfels come from
    the checkpoint of the fit on it.
    """
    import torch

    from dytact_core.capture import load_capture
    from dytact_core.export import load_contacts
    from dytact_core.fit import load_checkpoint
    from dytact_core.paths import read_json_object

    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: not a folder; `dytact view` takes a `dytact fit` output folder or a bag")
    for name in ("contacts.npz", "summary.json", "checkpoint.pt"):
        if not (folder / name).is_file():
            raise ConfigError(f"{folder}: not a `dytact fit` output folder ({name} is missing)")
    contacts = load_contacts(folder / "contacts.npz")
    summary = read_json_object(folder / "summary.json", ConfigError)
    if capture_dir is None:
        named = summary.get("capture")
        # As given to `dytact fit`: relative to where it ran, often the folder beside the fit's.
        found = [p for p in ((Path(named), folder.parent / named) if isinstance(named, str) else ()) if p.is_dir()]
        if not found:
            raise ConfigError(f"{folder / 'summary.json'}: field 'capture' is {named!r}, not a capture folder "
                              "here; pass --capture CAPTURE_DIR")
        capture_dir = found[0]
    capture = load_capture(capture_dir)
    stamps = np.asarray(contacts["stamps_ns"])
    if not np.array_equal(capture.stamps_ns, stamps):
        raise ConfigError(f"{capture_dir}: its {capture.num_frames} frame stamps are not the {len(stamps)} of "
                          f"{folder / 'contacts.npz'}; is it the capture this fit was made from?")
    model = load_checkpoint(folder / "checkpoint.pt", capture).model
    T = min(len(stamps), model.num_frames)
    data = ViewData(contacts, list(capture.cameras), [f.images for f in capture.frames], source=str(folder))
    with torch.no_grad():
        for side in model.sides:
            data.hand_mesh[side] = np.stack([model.hand_vertices(side, j).double().numpy() for j in range(T)])
            data.tracked_mesh[side] = getattr(model, f"vertices_{side}")[:T].double().numpy()
        if model.objects:
            colours = np.concatenate([(o.colors().double().numpy() * 255).round().astype(np.uint8)
                                      for o in model.objects])
            data.object_surfels = [(np.concatenate([o.world(j)[0].double().numpy() for o in model.objects]),
                                    colours) for j in range(T)]
    if "object_poses" not in contacts and model.objects:
        with torch.no_grad():
            data.contacts = {**contacts, "object_poses": np.stack(
                [[o.pose_matrix(j).double().numpy() for o in model.objects] for j in range(T)])}
    add_truth(data, capture)
    return data


def add_truth(data: ViewData, capture) -> None:
    """Put the capture's ground truth (a synthetic capture's) into `data.truth`, where it has one."""
    gt = capture.gt
    if gt is None:
        return
    values = gt.contact_value
    for side in data.sides:
        if side in gt.hand_vertices:
            data.truth[side] = (np.asarray(gt.hand_vertices[side]), np.asarray(values[side]))
    data.tau = float(gt.tau)


def write_recording(data: ViewData, path: str | Path, application_id: str = "dytact") -> Path:
    """Write `data` as a Rerun recording at `path` (the layout in the module docstring)."""
    rr = require_rerun()
    import rerun.blueprint as rrb

    path = Path(path)
    stamps = data.stamps_ns
    T = len(stamps)
    contacts = data.contacts
    rec = rr.RecordingStream(application_id, recording_id=f"dytact-view-{path.stem}")
    rec.save(path)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    cam_paths = [f"world/cameras/{rr.escape_entity_path_part(cam.name)}" for cam in data.cameras]
    for cam, entity in zip(data.cameras, cam_paths):
        rec.log(entity, rr.Transform3D(translation=cam.center, mat3x3=cam.R.T),
                rr.Pinhole(image_from_camera=cam.K, width=cam.width, height=cam.height,
                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1), static=True)
    finals = {}
    for side in data.sides:
        faces = contacts[f"{side}/faces"]
        running = data.running_maps(side)
        finals[side] = running
        if running is None:  # an old fit without per-frame maps: the final map only
            _log_map(rec, rr, f"canonical/{side}/accumulated", contacts[f"{side}/canonical_vertices"], faces,
                     contacts[f"{side}/accumulated_vertex"], static=True)
        if side in data.truth:
            canonical = contacts[f"{side}/canonical_vertices"]
            extent = np.ptp(canonical, axis=0)
            across = int(np.argsort(extent)[1])  # the hand's width: side by side, palms and backs alike
            shift = np.zeros(3)
            shift[across] = TRUTH_SHIFT * extent[across]
            rec.log(f"canonical/{side}/truth", rr.Transform3D(translation=shift), static=True)
            _log_map(rec, rr, f"canonical/{side}/truth", canonical, faces, data.truth[side][1].sum(axis=0),
                     static=True)
    poses = contacts.get("object_poses")
    for t in range(T):
        rec.set_time("stamp", timestamp=np.datetime64(int(stamps[t]), "ns"))
        rec.set_time("frame", sequence=t)
        if data.images is not None:
            for entity, img in zip(cam_paths, data.images[t]):
                rec.log(f"{entity}/image", rr.Image(img))
        for side in data.sides:
            faces = contacts[f"{side}/faces"]
            per_frame = contacts.get(f"{side}/vertex_contact")
            if side in data.hand_mesh and t < len(data.hand_mesh[side]):
                verts = data.hand_mesh[side][t]
                if per_frame is None:  # no per-frame maps (a contacts.npz of an older fit): grey, no values
                    rec.log(f"world/hand/{side}/corrected", rr.Mesh3D(
                        vertex_positions=verts, triangle_indices=faces, vertex_colors=contact_colors(
                            np.zeros(len(verts)))))
                else:
                    rec.log(f"world/hand/{side}/corrected",
                            rr.Mesh3D(vertex_positions=verts, triangle_indices=faces,
                                      vertex_colors=contact_colors(per_frame[t])),
                            _values(rr, contact=per_frame[t]))
            if side in data.tracked_mesh and t < len(data.tracked_mesh[side]):
                rec.log(f"world/hand/{side}/tracked",
                        rr.Mesh3D(vertex_positions=data.tracked_mesh[side][t], triangle_indices=faces,
                                  vertex_colors=np.tile(np.array(TRACKED_GREY, np.uint8),
                                                        (len(data.tracked_mesh[side][t]), 1))))
            a, b = (int(x) for x in contacts[f"{side}/contact_offsets"][t:t + 2])
            value = contacts[f"{side}/contact_value"][a:b]
            positions = contacts[f"{side}/contact_positions"][a:b]
            rec.log(f"world/contact/{side}", rr.Points3D(positions, colors=contact_colors(value), radii=0.0015),
                    _values(rr, value=value, distance=contacts[f"{side}/contact_distance"][a:b]))
            rec.log(f"world/contact/{side}/normals",
                    rr.Arrows3D(origins=positions, vectors=contacts[f"{side}/contact_normals"][a:b] * NORMAL_LENGTH,
                                colors=contact_colors(value)))
            if finals[side] is not None:
                _log_map(rec, rr, f"canonical/{side}/accumulated", contacts[f"{side}/canonical_vertices"], faces,
                         finals[side][t])
            if side in data.truth:
                verts, true_value = data.truth[side]
                touching = true_value[t] > 0
                rec.log(f"world/truth/{side}", rr.Points3D(verts[t][touching], colors=contact_colors(
                    true_value[t][touching]), radii=0.001), _values(rr, value=true_value[t][touching]))
        if data.object_surfels is not None and t < len(data.object_surfels):
            centres, colours = data.object_surfels[t]
            rec.log("world/object/surfels", rr.Points3D(centres, colors=colours, radii=0.001))
        if poses is not None and t < len(poses):
            for k, pose in enumerate(poses[t]):
                rec.log(f"world/object/pose{k}", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]),
                        rr.TransformAxes3D(AXIS_LENGTH))
    rec.send_blueprint(_blueprint(rrb, data, cam_paths))
    rec.flush()
    rec.disconnect()
    return path


def _values(rr, **columns: np.ndarray):
    """Raw float64 values as components named by the keywords; typed arrow arrays, so an empty
    frame is logged too (and clears the last frame's values) rather than dropped."""
    import pyarrow as pa

    return rr.AnyValues(**{k: pa.array(np.asarray(v, dtype=np.float64).reshape(-1)) for k, v in columns.items()})


def _log_map(rec, rr, entity: str, vertices: np.ndarray, faces: np.ndarray, values: np.ndarray,
             static: bool = False) -> None:
    """A map on the canonical hand: colours of min(value, 1) (as the heatmap PNGs), raw values as ``contact``."""
    rec.log(entity, rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces,
                              vertex_colors=contact_colors(np.minimum(values, 1.0))),
            _values(rr, contact=values), static=static)


def _blueprint(rrb, data: ViewData, cam_paths: list[str]):
    """The world (tracked meshes hidden), the canonical hand, and one image view per camera."""
    hidden = {f"world/hand/{s}/tracked": rrb.EntityBehavior(visible=False) for s in data.tracked_mesh}
    views = [rrb.Spatial3DView(name="world", origin="world", overrides=hidden),
             rrb.Spatial3DView(name="accumulated (canonical hand)", origin="canonical")]
    if data.cameras:
        views.append(rrb.Grid(*[rrb.Spatial2DView(name=c.name, origin=entity)
                                for c, entity in zip(data.cameras, cam_paths)]))
    return rrb.Blueprint(rrb.Horizontal(*views), collapse_panels=True)
