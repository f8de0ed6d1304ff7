"""Where a fit's contact error comes from: oracle readouts and surfel statistics.

A synthetic capture knows the true hand and object at every frame, so each
half of DyTact's contact readout can be swapped for the truth:

- ``MANO baseline``: the tracked mesh against the true object (the
  benchmark's baseline), a vertex's value the mean of its faces; and
  ``MANO baseline (per vertex)``, the value at the vertex itself, where the
  truth is defined;
- ``MANO vs fitted object``: the tracked mesh against the fitted object
  surfels (the comparison MANUS's own code makes);
- ``DyTact``: the fit's readout (FitConfig.hand_readout: the corrected hand
  mesh or the hand surfels) against the fitted object surfels, and both of
  them apart (``fitted surfels vs fitted object``, ``fitted mesh vs fitted
  object``);
- ``fitted hand vs true object``: what the hand surfels alone are worth;
- ``true hand vs fitted object``: what the object fit and the object side of
  the readout (distance to its surfels, FitConfig.readout) cost on their own;
- ``fitted mesh vs true object``: the same for the mesh the hand surfels are
  bound to (tracked pose plus the fit's pose and shape corrections), which
  tells the rigging's share of the hand error from the surfel offsets'.

Every readout gives per-frame per-vertex contact values c in [0, 1] by the
same rule (a face's value is the mean c of its points, a vertex's the mean
over the points of its faces), accumulated over frames and scored like the
benchmark: rendered MANUS F1 and per-vertex F1 of the accumulated map, plus
the per-frame ("instant") precision, recall and F1 of every (frame, vertex)
pair, each frame's map binarised at 0.5 like the accumulated one.

Surfel statistics: opacity distributions (all hand surfels, those visible in
some training view, object surfels), distances of hand surfels to the true
hand surface (visible and hidden apart), of object surfels to the true object
surface (and the share inside it), the mean vertex error of the tracked and
of the corrected hand mesh against the true hand, and the object's
per-frame pose error.
`bench/contact_oracles.py` prints all of it; `dytact_core.benchmark` reports
a subset.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import trimesh

from dytact_core.capture import Capture
from dytact_core.contact import contact_values, frame_maps, nearest_kdtree, surface_distance_kdtree
from dytact_core.errors import CaptureError, ConfigError
from dytact_core.evaluate import contact_metrics, heldout_target, mesh_contact_map
from dytact_core.fit.config import FitConfig
from dytact_core.fit.model import DyTactModel, posed_vertices
from dytact_core.fit.views import render_views
from dytact_core.geometry import MeshDistance
from dytact_core.hands import load_hand_model
from dytact_core.metrics import binary_iou_f1
from dytact_core.pipeline import ObjectSurface, scene_object_surface
from dytact_core.synth.mesh_render import rasterize_mesh

# A surfel counts as seen by a camera when it lies at most this far behind the
# nearest true surface along the camera ray (metres): hand surfels sit 1-2 mm
# off the true skin, and an occluder in front is centimetres thick.
VISIBLE_DEPTH_TOLERANCE = 0.003


@dataclass(frozen=True)
class FrameSurfels:
    """One frame of a fitted model, as numpy arrays (world coordinates, metres).

    hands : side -> (means (N, 3), face_ids (N,), opacities (N,))
    objects : (M, 3) every object surfel centre; object_opacities : (M,)
    surface : the object surfels as the fit's readout sees them
    meshes : side -> (V, 3) the hand mesh the surfels are bound to (the tracked
        pose with the fit's corrections)
    """

    hands: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    objects: np.ndarray
    object_opacities: np.ndarray
    surface: ObjectSurface
    meshes: dict[str, np.ndarray]

    def object_distance(self, points: np.ndarray) -> np.ndarray:  # (P, 3) -> (P,)
        """Distance of `points` to the fitted object, by the fit's readout."""
        s = self.surface
        if s.normals is None:
            d = nearest_kdtree(points, s.centres)[0]
        else:
            d = surface_distance_kdtree(points, s.centres, s.normals, s.radii)
        return np.maximum(d - s.offset, 0.0) if s.offset else d


@torch.no_grad()
def model_frames(model: DyTactModel, frames: range | list[int], config: FitConfig | None = None) -> list[FrameSurfels]:
    """The model's surfels at every frame in `frames` (`config`: the readout, default centres)."""
    config = config or FitConfig()
    out = []
    for j in frames:
        scene = model.scene(j)
        means = scene.means.double().cpu().numpy()
        opac = scene.opacities.double().cpu().numpy()
        hands = {}
        for side in model.sides:
            sl = scene.slice(f"hand_{side}")
            hands[side] = (means[sl], model.hands[side].params["face_ids"].cpu().numpy(), opac[sl])
        obj = [g for g in scene.groups if g.kind == "object"]
        out.append(FrameSurfels(
            hands=hands,
            objects=np.concatenate([means[g.start:g.stop] for g in obj]),
            object_opacities=np.concatenate([opac[g.start:g.stop] for g in obj]),
            surface=scene_object_surface(scene, config),
            meshes={s: scene.hand_vertices[f"hand_{s}"].double().cpu().numpy() for s in model.sides},
        ))
    return out


def _true_object(capture: Capture, frame: int) -> np.ndarray:  # (Vo, 3) world
    gt = capture.gt
    pose = gt.object_poses[frame]
    return gt.object_vertices @ pose[:3, :3].T + pose[:3, 3]


# Surface errors are measured exactly up to this distance and reported capped
# there (metres); the exact search cost grows with the square of it.
STAT_DISTANCE_CAP = 0.02


def _object_distance(capture: Capture, max_distance: float):
    """points (P, 3) world, frame -> (P,) unsigned distance to the true object, inf from `max_distance` on."""
    gt = capture.gt
    mesh = MeshDistance(gt.object_vertices, gt.object_faces, max_distance=max_distance)

    def distance(points: np.ndarray, frame: int) -> np.ndarray:
        pose = gt.object_poses[frame]
        return mesh((points - pose[:3, 3]) @ pose[:3, :3])

    return distance


def _surfel_vertex_map(face_ids: np.ndarray, c: np.ndarray, faces: np.ndarray, num_vertices: int) -> np.ndarray:
    return frame_maps(face_ids, c, faces, num_vertices)[1]


def oracle_maps(capture: Capture, model: DyTactModel, config: FitConfig,
                surfels: list[FrameSurfels] | None = None,
                hand_model: str = "procedural", mano_dir: str | None = None,
                readouts: tuple[str, ...] = ()) -> dict[str, dict[str, np.ndarray]]:
    """Per-frame per-vertex contact maps of the `readouts` (default: all of READOUTS).

    Returns
    -------
    readout name -> side -> (T, V) float64 contact values c per frame
    """
    gt = _require_gt(capture)
    tau = config.tau
    T = capture.num_frames
    surfels = surfels or model_frames(model, range(T), config)
    true_dist = _object_distance(capture, tau)
    wanted = readouts or READOUTS
    unknown = sorted(set(wanted) - set(READOUTS))
    if unknown:
        raise ConfigError(f"oracle_maps: unknown readout(s) {unknown}, expected some of {READOUTS}")
    out: dict[str, dict[str, np.ndarray]] = {k: {} for k in wanted}
    for side in model.sides:
        faces = model.hands[side].faces.cpu().numpy()
        V = model.hands[side].num_vertices
        hand = load_hand_model(side=side, kind=hand_model, mano_dir=mano_dir)
        tracked = (posed_vertices(hand, capture.hands[side], capture.source).double().numpy()
                   if "MANO vs fitted object" in wanted else None)
        maps = {k: np.zeros((T, V)) for k in wanted}
        for j, fs in enumerate(surfels):
            means, fid, _ = fs.hands[side]
            fitted_obj = fs.object_distance
            surfel_readout = lambda: _surfel_vertex_map(fid, contact_values(fitted_obj(means), tau), faces, V)
            mesh_readout = lambda: mesh_contact_map(fs.meshes[side], faces, fitted_obj, tau, config.reduce)
            readout = {
                "DyTact": mesh_readout if config.hand_readout == "mesh" else surfel_readout,
                "fitted surfels vs fitted object": surfel_readout,
                "fitted hand vs true object": lambda: _surfel_vertex_map(
                    fid, contact_values(true_dist(means, j), tau), faces, V),
                "true hand vs fitted object": lambda: mesh_contact_map(gt.hand_vertices[side][j], faces,
                                                                       fitted_obj, tau, config.reduce),
                "MANO vs fitted object": lambda: mesh_contact_map(tracked[j], faces, fitted_obj, tau, config.reduce),
                "fitted mesh vs fitted object": mesh_readout,
                "fitted mesh vs true object": lambda: mesh_contact_map(fs.meshes[side], faces,
                                                                       lambda p: true_dist(p, j), tau,
                                                                       config.reduce),
            }
            for k in wanted:
                if k not in BASELINES:
                    maps[k][j] = readout[k]()
        for k in wanted:
            out[k][side] = maps[k]
    for name, reduce in BASELINES.items():
        if name in wanted:
            out[name] = baseline_maps(capture, tau, hand_model, mano_dir, reduce)
    return out


def baseline_maps(capture: Capture, tau: float, hand_model: str = "procedural",
                  mano_dir: str | None = None, reduce: str = "mean") -> dict[str, np.ndarray]:
    """side -> (T, V) per-frame contact maps of the MANO baseline: the tracked mesh
    against the true object, by the rule of `evaluate.mano_baseline` (which sums them;
    `reduce` "corners": the per-vertex baseline)."""
    _require_gt(capture)
    true_dist = _object_distance(capture, tau)
    out = {}
    for side, mano in capture.hands.items():
        hand = load_hand_model(side=side, kind=hand_model, mano_dir=mano_dir)
        tracked = posed_vertices(hand, mano, capture.source).double().numpy()
        faces = hand.faces.numpy()
        out[side] = np.stack([mesh_contact_map(tracked[j], faces, lambda p, _j=j: true_dist(p, _j), tau, reduce)
                              for j in range(capture.num_frames)])
    return out


# The tracked mesh against the true object, read with a vertex's faces or at the vertex itself.
BASELINES = {"MANO baseline": "mean", "MANO baseline (per vertex)": "corners"}
READOUTS = ("MANO baseline", "MANO baseline (per vertex)", "MANO vs fitted object", "DyTact",
            "fitted surfels vs fitted object",
            "fitted mesh vs fitted object", "fitted hand vs true object", "fitted mesh vs true object",
            "true hand vs fitted object")


def _prf(pred: np.ndarray, true: np.ndarray) -> tuple[float, float, float]:
    tp = float(np.sum(pred & true))
    p = tp / max(float(pred.sum()), 1.0) if pred.any() else (1.0 if not true.any() else 0.0)
    r = tp / max(float(true.sum()), 1.0) if true.any() else 1.0
    f1 = binary_iou_f1(pred, true)[1]
    return p, r, f1


def score_maps(capture: Capture, maps: dict[str, np.ndarray], hand_model: str = "procedural",
               mano_dir: str | None = None, rendered: bool = True) -> dict[str, float]:
    """Scores of one readout's per-frame maps (side -> (T, V)), averaged over sides.

    Keys: "F1" (rendered MANUS, accumulated; NaN when `rendered` is False),
    "vertex F1", "vertex P", "vertex R" (accumulated, per vertex), "instant P",
    "instant R", "instant F1" (every frame and vertex pooled).
    """
    rows = score_maps_by_side(capture, maps, hand_model, mano_dir, rendered)
    first = next(iter(rows.values()))
    return {k: float(np.mean([r[k] for r in rows.values()])) for k in first}


def score_maps_by_side(capture: Capture, maps: dict[str, np.ndarray], hand_model: str = "procedural",
                       mano_dir: str | None = None, rendered: bool = True) -> dict[str, dict[str, float]]:
    """:func:`score_maps` of each hand on its own: side -> its scores."""
    gt = _require_gt(capture)
    acc = {s: m.sum(axis=0) for s, m in maps.items()}
    rows = {}
    manus = contact_metrics(acc, capture, hand_model=hand_model, mano_dir=mano_dir) if rendered else None
    for side, m in maps.items():
        pa, ra, fa = _prf(np.clip(acc[side], 0, 1) >= 0.5, np.clip(gt.accumulated[side], 0, 1) >= 0.5)
        pi, ri, fi = _prf(m >= 0.5, gt.contact_value[side] >= 0.5)
        rows[side] = {"F1": manus[side]["f1"] if manus else float("nan"), "vertex F1": fa, "vertex P": pa,
                      "vertex R": ra, "instant P": pi, "instant R": ri, "instant F1": fi}
    return rows


def instant_f1(capture: Capture, maps: dict[str, np.ndarray]) -> float:
    """Pooled per-frame per-vertex F1 of side -> (T, V) contact maps (binarised at 0.5)."""
    gt = _require_gt(capture)
    return float(np.mean([binary_iou_f1(m >= 0.5, gt.contact_value[s] >= 0.5)[1] for s, m in maps.items()]))


class TrueDepths:
    """Z-buffers of the true hands and object from every training camera, per
    frame, rendered once and kept: several fits of one capture share them."""

    def __init__(self, capture: Capture) -> None:
        self.capture = capture
        self._frames: dict[int, list[np.ndarray]] = {}

    def at(self, frame: int) -> list[np.ndarray]:
        """One (H, W) depth map per training camera (inf where nothing is)."""
        if frame not in self._frames:
            gt = _require_gt(self.capture)
            verts = [gt.hand_vertices[s][frame] for s in sorted(gt.hand_vertices)] + [_true_object(self.capture, frame)]
            faces = [gt.hand_faces[s] for s in sorted(gt.hand_vertices)] + [gt.object_faces]
            offsets = np.cumsum([0] + [len(v) for v in verts[:-1]])
            V = np.concatenate(verts)
            F = np.concatenate([f + o for f, o in zip(faces, offsets)])
            self._frames[frame] = [rasterize_mesh(V, F, cam).depth for cam in self.capture.cameras]
        return self._frames[frame]


def visible_mask(capture: Capture, points: np.ndarray, frame: int, depths: TrueDepths | None = None) -> np.ndarray:
    """(P,) bool: the point is seen by at least one training camera at `frame`,
    judged against a z-buffer of the true hands and object (`depths`: the
    capture's cached z-buffers, else rendered here)."""
    maps = (depths or TrueDepths(capture)).at(frame)
    seen = np.zeros(len(points), dtype=bool)
    for cam, depth in zip(capture.cameras, maps):
        uv, z = cam.project(points)
        ij = np.floor(np.nan_to_num(uv, nan=-1.0)).astype(np.int64)
        inside = (z > 0) & (ij[:, 0] >= 0) & (ij[:, 0] < cam.width) & (ij[:, 1] >= 0) & (ij[:, 1] < cam.height)
        front = np.zeros(len(points), dtype=bool)
        front[inside] = z[inside] <= depth[ij[inside, 1], ij[inside, 0]] + VISIBLE_DEPTH_TOLERANCE
        seen |= front
    return seen


def _quantiles(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median": float("nan"), "p90": float("nan")}
    return {"median": float(np.median(x)), "p90": float(np.quantile(x, 0.9))}


def surfel_statistics(capture: Capture, model: DyTactModel, surfels: list[FrameSurfels] | None = None,
                      frames: list[int] | None = None, depths: TrueDepths | None = None) -> dict[str, float]:
    """Opacity and surface-error statistics of a fitted model (distances in mm,
    capped at STAT_DISTANCE_CAP).

    `frames` (default: every frame) are the frames whose surfels are measured;
    the visibility test renders the true scene from every training camera at
    each of them, the slowest part (`depths` keeps those renders for the next
    fit of the same capture).
    """
    gt = _require_gt(capture)
    frames = list(range(capture.num_frames)) if frames is None else list(frames)
    depths = depths or TrueDepths(capture)
    surfels = surfels or model_frames(model, range(capture.num_frames))
    obj_mesh = trimesh.Trimesh(gt.object_vertices, gt.object_faces, process=False)
    obj_dist = _object_distance(capture, STAT_DISTANCE_CAP)
    vis_op, hid_op, d_vis, d_hid, d_obj, inside = [], [], [], [], [], []
    # The mesh the hand surfels are bound to, against the true hand vertex by
    # vertex (same topology): what the pose and shape corrections took out of
    # the tracker's error, over all vertices and over those a training camera sees.
    mesh_all, mesh_seen = {"tracked": [], "fitted": []}, {"tracked": [], "fitted": []}
    for j in frames:
        fs = surfels[j]
        for side, (means, _, opac) in fs.hands.items():
            seen = visible_mask(capture, means, j, depths)
            hand = MeshDistance(gt.hand_vertices[side][j], gt.hand_faces[side], max_distance=STAT_DISTANCE_CAP)
            d = np.minimum(hand(means), STAT_DISTANCE_CAP) * 1e3
            vis_op.append(opac[seen])
            hid_op.append(opac[~seen])
            d_vis.append(d[seen])
            d_hid.append(d[~seen])
            true = gt.hand_vertices[side][j]
            vertex_seen = visible_mask(capture, true, j, depths)
            with torch.no_grad():
                meshes = {"tracked": getattr(model, f"vertices_{side}")[j], "fitted": model.hand_vertices(side, j)}
            for k, mesh in meshes.items():
                err = np.linalg.norm(mesh.double().numpy() - true, axis=-1) * 1e3
                mesh_all[k].append(err)
                mesh_seen[k].append(err[vertex_seen])
        d_obj.append(np.minimum(obj_dist(fs.objects, j), STAT_DISTANCE_CAP) * 1e3)
        pose = gt.object_poses[j]
        local = (fs.objects - pose[:3, 3]) @ pose[:3, :3]
        inside.append(obj_mesh.contains(local))
    pose_err = object_pose_errors(capture, model)
    hand_op = np.concatenate([np.concatenate(vis_op), np.concatenate(hid_op)])
    vis_op, d_vis, d_hid, d_obj = (np.concatenate(x) for x in (vis_op, d_vis, d_hid, d_obj))
    obj_op = np.concatenate([surfels[j].object_opacities for j in frames])
    return {
        "hand opacity median": float(np.median(hand_op)),
        "hand opacity > 0.5": float(np.mean(hand_op > 0.5)),
        "visible hand opacity median": float(np.median(vis_op)) if vis_op.size else float("nan"),
        "visible hand share": float(vis_op.size / max(hand_op.size, 1)),
        "object opacity median": float(np.median(obj_op)),
        "object opacity > 0.5": float(np.mean(obj_op > 0.5)),
        "visible hand surfel to true hand mm median": _quantiles(d_vis)["median"],
        "visible hand surfel to true hand mm p90": _quantiles(d_vis)["p90"],
        "hidden hand surfel to true hand mm median": _quantiles(d_hid)["median"],
        "hidden hand surfel to true hand mm p90": _quantiles(d_hid)["p90"],
        "tracked mesh to true hand mm mean": float(np.mean(np.concatenate(mesh_all["tracked"]))),
        "tracked mesh to true hand mm mean, visible": float(np.mean(np.concatenate(mesh_seen["tracked"]))),
        "fitted mesh to true hand mm mean": float(np.mean(np.concatenate(mesh_all["fitted"]))),
        "fitted mesh to true hand mm mean, visible": float(np.mean(np.concatenate(mesh_seen["fitted"]))),
        "object surfel to true object mm median": _quantiles(d_obj)["median"],
        "object surfel to true object mm p90": _quantiles(d_obj)["p90"],
        "object surfels inside true object": float(np.mean(np.concatenate(inside))),
        "object pose error mm median": float(np.median(pose_err)),
        "object pose error mm max": float(np.max(pose_err)),
        "object pose error mm per frame": pose_err,
    }


def object_pose_errors(capture: Capture, model: DyTactModel) -> list[float]:
    """Per frame, how far (mm) the fitted pose puts the true object's centroid from where
    the true pose puts it."""
    gt = _require_gt(capture)
    centroid = gt.object_vertices.mean(axis=0)
    # The fitted object's canonical frame is the world at frame 0, so its pose
    # moves the object's frame-0 centroid where the true pose moves it.
    at0 = gt.object_poses[0][:3, :3] @ centroid + gt.object_poses[0][:3, 3]
    out = []
    for j in range(capture.num_frames):
        fitted = model.objects[0].pose_matrix(j).detach().double().numpy()
        pose = gt.object_poses[j]
        moved = fitted[:3, :3] @ at0 + fitted[:3, 3]
        out.append(float(np.linalg.norm(moved - (pose[:3, :3] @ centroid + pose[:3, 3]))) * 1e3)
    return out


def _require_gt(capture: Capture):
    if capture.gt is None:
        raise CaptureError(f"{capture.source}: the diagnosis needs ground truth (gt.npz), the capture has none")
    return capture.gt


def decomposition(capture: Capture, model: DyTactModel, config: FitConfig, rendered: bool = True,
                  stats_frames: list[int] | None = None) -> dict[str, dict]:
    """Every readout's scores and the surfel statistics: {"readouts": {name: scores},
    "per_frame": {name: [instant F1 per frame]}, "surfels": stats}. `config` is the
    fit's: its readout, tau and hand model."""
    hand_model, mano_dir = config.hand_model, config.mano_dir
    surfels = model_frames(model, range(capture.num_frames), config)
    maps = oracle_maps(capture, model, config, surfels, hand_model, mano_dir)
    gt = _require_gt(capture)
    readouts = {name: score_maps(capture, m, hand_model, mano_dir, rendered) for name, m in maps.items()}
    per_frame = {}
    for name, m in maps.items():
        per_frame[name] = [
            float(np.mean([binary_iou_f1(m[s][j] >= 0.5, gt.contact_value[s][j] >= 0.5)[1] for s in m]))
            for j in range(capture.num_frames)
        ]
    stats = surfel_statistics(capture, model, surfels, stats_frames)
    per_frame["object pose error mm"] = stats.pop("object pose error mm per frame")
    return {"readouts": readouts, "per_frame": per_frame,
            "surfels": stats}


# Where the held-out images' error lies. The regions are taken in this order, each
# pixel in the first it belongs to; an outline is `band` pixels either side of the
# boundary of the true hand or object in the image.
ERROR_REGIONS = ("hand-object border", "hand outline", "object outline", "hand interior", "object interior",
                 "background")


@torch.no_grad()
def heldout_error_regions(capture: Capture, model: DyTactModel, frames: list[int] | None = None, band: int = 2,
                          backend: str = "auto", convention: str | None = None) -> dict:
    """Where the held-out views' squared error lies, by the true scene's layout.

    Each held-out pixel is labelled from z-buffers of the true hands and object:
    "hand-object border" where the outlines of both meet, "hand outline" and
    "object outline" on the rest of their outlines (both sides, `band` pixels
    each way), their interiors, and the background. The targets are the
    held-out images with the background masked black
    (:func:`dytact_core.evaluate.heldout_target`).

    Returns {"psnr": PSNR of all the views' pixels pooled, "regions": {name:
    {"pixels": share of the pixels, "error": share of the squared error,
    "psnr_without": the pooled PSNR with that region's error removed}}}. The
    pooled PSNR is not the benchmark's (a mean of per-view PSNRs), but close.
    """
    gt = _require_gt(capture)
    if not gt.heldout_cameras:
        raise CaptureError(f"{capture.source}: ground truth has no held-out cameras")
    if band < 1:
        raise ConfigError(f"heldout_error_regions: band must be >= 1 pixel, got {band}")
    frames = list(range(capture.num_frames)) if frames is None else list(frames)
    cams = gt.heldout_cameras
    w, h = cams[0].width, cams[0].height
    viewmats = torch.from_numpy(np.stack([c.viewmat for c in cams])).float()
    Ks = torch.from_numpy(np.stack([c.K for c in cams])).float()
    kernel = np.ones((2 * band + 1, 2 * band + 1), np.uint8)

    def outline(region: np.ndarray) -> np.ndarray:
        r = region.astype(np.uint8)
        return (cv2.dilate(r, kernel) > 0) & ~(cv2.erode(r, kernel) > 0)

    sse = dict.fromkeys(ERROR_REGIONS, 0.0)
    pixels = dict.fromkeys(ERROR_REGIONS, 0)
    total = 0
    for j in frames:
        renders = render_views(model, j, viewmats, Ks, w, h, backend=backend, convention=convention).cpu().numpy()
        obj = _true_object(capture, j)
        for c, cam in enumerate(cams):
            err = ((renders[c].astype(np.float64) - heldout_target(gt, j, c)) ** 2).mean(axis=-1)
            d_obj = rasterize_mesh(obj, gt.object_faces, cam).depth
            d_hand = np.full((h, w), np.inf)
            for side in sorted(gt.hand_vertices):
                d_hand = np.minimum(d_hand, rasterize_mesh(gt.hand_vertices[side][j], gt.hand_faces[side], cam).depth)
            hand = np.isfinite(d_hand) & (d_hand < d_obj)
            objm = np.isfinite(d_obj) & ~hand
            hand_edge, obj_edge = outline(hand), outline(objm)
            taken = np.zeros((h, w), dtype=bool)
            masks = {"hand-object border": hand_edge & obj_edge, "hand outline": hand_edge, "object outline": obj_edge,
                     "hand interior": hand, "object interior": objm, "background": np.ones((h, w), dtype=bool)}
            for name in ERROR_REGIONS:
                sel = masks[name] & ~taken
                taken |= sel
                sse[name] += float(err[sel].sum())
                pixels[name] += int(sel.sum())
            total += err.size
    whole = sum(sse.values())

    def pooled(error: float) -> float:
        mse = error / total
        return float("inf") if mse <= 0 else float(-10.0 * np.log10(mse))

    regions = {name: {"pixels": pixels[name] / total, "error": sse[name] / whole if whole > 0 else 0.0,
                      "psnr_without": pooled(whole - sse[name])} for name in ERROR_REGIONS}
    return {"psnr": pooled(whole), "regions": regions}


def format_error_regions(result: dict) -> str:
    """A markdown table of :func:`heldout_error_regions`'s result."""
    lines = [f"held-out error by region (pooled PSNR {result['psnr']:.2f} dB)", "",
             "| region | pixels | share of the error | PSNR without it |", "|---|---|---|---|"]
    for name, r in result["regions"].items():
        lines.append(f"| {name} | {r['pixels']:.3f} | {r['error']:.3f} | {r['psnr_without']:.2f} |")
    return "\n".join(lines)


def format_decomposition(result: dict) -> str:
    """Markdown tables of :func:`decomposition`'s result."""
    cols = ("F1", "vertex F1", "vertex P", "vertex R", "instant F1", "instant P", "instant R")
    lines = ["| readout | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, s in result["readouts"].items():
        lines.append(f"| {name} | " + " | ".join(f"{s[c]:.3f}" for c in cols) + " |")
    lines += ["", "| per-frame instant F1 | " + " | ".join(str(j) for j in range(len(result["per_frame"]["DyTact"])))
              + " |", "|---|" + "---|" * len(result["per_frame"]["DyTact"])]
    for name in ("MANO baseline", "DyTact", "object pose error mm"):
        lines.append(f"| {name} | " + " | ".join(f"{v:.2f}" for v in result["per_frame"][name]) + " |")
    lines += ["", "| surfel statistic | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in result["surfels"].items()]
    return "\n".join(lines)


__all__ = ["ERROR_REGIONS", "READOUTS", "baseline_maps", "decomposition", "format_decomposition", "format_error_regions",
           "heldout_error_regions", "instant_f1", "model_frames", "object_pose_errors", "oracle_maps", "score_maps", "score_maps_by_side", "surfel_statistics",
           "TrueDepths", "visible_mask"]
