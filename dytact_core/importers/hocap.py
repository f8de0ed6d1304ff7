"""HO-Cap (IRVLUTD/HO-Cap) sequence -> capture.

Layout, as hocap/loaders/sequence_loader.py reads it (the other toolkit
files are named next to the code that relies on them)::

    <root>/subject_N/<date>/meta.json
    <root>/subject_N/<date>/poses_m.npy         [2 (right, left), F, 51]
    <root>/subject_N/<date>/poses_o.npy         [objects, F, 7]
    <root>/subject_N/<date>/<serial>/color_%06d.jpg
    <root>/subject_N/<date>/<serial>/mask_%06d.png    optional labels, 0 = background
    <root>/calibration/intrinsics/<serial>_<W>x<H>.json   color: {fx, fy, ppx, ppy}
    <root>/calibration/extrinsics/<name>/extrinsics.json  rs_master, extrinsics: {<serial>, tag_0, tag_1}
    <root>/calibration/mano/<subject>/mano.json           betas
    <root>/models/<object id>/textured_mesh.obj

The world is the table tag's frame: camera-to-world = inv(tag_1) @
camera-to-master. Hand poses: manopth with flat_hand_mean=True, 45 PCA.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dytact_core.cameras import Camera
from dytact_core.capture import ManoSequence
from dytact_core.errors import CaptureError
from dytact_core.importers.base import Imported, ImportOptions, assemble
from dytact_core.importers.common import (
    ObjectTrack,
    camera_name,
    integer,
    intrinsics_matrix,
    invert_rigid,
    listed,
    load_mesh,
    longest_run,
    mano_components,
    numbers,
    parse_frames,
    pca_to_axis_angle,
    quat_xyzw_to_matrix,
    read_color,
    read_grey,
    read_json,
    read_npy_arrays,
    require,
    select_cameras,
)

HAND_INDEX = {"right": 0, "left": 1}  # hocap/renderers/sequence_renderer.py: poses[0 if right else 1]
DEFAULT_FPS = 30.0  # not stated by the toolkit code
META_KEYS = ("num_frames", "object_ids", "mano_sides", "realsense", "calibration")


def _rows(vals: object, path: Path, field: str) -> np.ndarray:
    """A 12-vector as a 4x4 matrix (sequence_loader.py: rows [:4], [4:8], [8:12], then 0 0 0 1)."""
    m = np.eye(4)
    m[:3] = numbers(vals, (3, 4), path, field)
    return m


def find_sequence(src: Path, sequence: str | None) -> Path:
    src = Path(src)
    if not src.is_dir():
        raise CaptureError(f"{src}: HO-Cap folder does not exist")
    seq = src if sequence is None else src / sequence
    if not (seq / "meta.json").is_file():
        hint = "" if sequence else "; pass a sequence folder subject_N/<date>, or the root with --sequence"
        raise CaptureError(f"{seq}/meta.json: file is missing{hint}")
    return seq


def read_hocap(src: str | Path, options: ImportOptions) -> Imported:
    """Read one HO-Cap sequence as a capture (see the module docstring)."""
    seq = find_sequence(Path(src), options.sequence)
    root = seq.parent.parent  # sequence_loader.py: calibration and models lie two levels up
    where = f"HO-Cap {seq}"
    meta_path = seq / "meta.json"
    meta = read_json(meta_path)
    # sequence_loader.py _load_metadata: these keys and realsense.{serials,width,height},
    # calibration.{mano,extrinsics}.
    require(meta, META_KEYS, meta_path, "HO-Cap meta.json layout")
    require(meta["realsense"], ("serials", "width", "height"), meta_path, "HO-Cap meta.json layout")
    require(meta["calibration"], ("mano", "extrinsics"), meta_path, "HO-Cap meta.json layout")
    serials = [str(s) for s in listed(meta["realsense"]["serials"], meta_path, "realsense.serials")]
    width = integer(meta["realsense"]["width"], meta_path, "realsense.width", minimum=1)
    height = integer(meta["realsense"]["height"], meta_path, "realsense.height", minimum=1)
    sides = [str(s) for s in listed(meta["mano_sides"], meta_path, "mano_sides")]
    if not sides or any(s not in HAND_INDEX for s in sides) or len(set(sides)) != len(sides):
        raise CaptureError(f"{meta_path}: field 'mano_sides' is {sides!r}, expected distinct 'left' / 'right'")
    object_ids = [str(o) for o in listed(meta["object_ids"], meta_path, "object_ids")]
    num_frames = integer(meta["num_frames"], meta_path, "num_frames", minimum=1)

    # sequence_loader.py load_mano_poses / load_object_poses: plain .npy arrays.
    pm_path, po_path = seq / "poses_m.npy", seq / "poses_o.npy"
    poses_m = read_npy_arrays(pm_path)[""].astype(np.float64)
    poses_o = read_npy_arrays(po_path)[""].astype(np.float64)
    if poses_m.shape != (2, num_frames, 51):
        raise CaptureError(f"{pm_path}: array has shape {poses_m.shape}, expected (2, {num_frames}, 51); "
                           "unknown layout version")
    if poses_o.shape != (len(object_ids), num_frames, 7):
        raise CaptureError(f"{po_path}: array has shape {poses_o.shape}, expected ({len(object_ids)}, "
                           f"{num_frames}, 7); unknown layout version")
    # A frame without a hand: rows of zeros or of -1 (not stated by the toolkit code).
    def annotated_rows(p: np.ndarray) -> np.ndarray:
        return np.isfinite(p).all(axis=1) & ~np.all(p == 0.0, axis=1) & ~np.all(p == -1.0, axis=1)

    annotated = np.all([annotated_rows(poses_m[HAND_INDEX[s]]) for s in sides], axis=0)
    if not annotated.any():
        raise CaptureError(f"{pm_path}: no frame has a pose for every hand of 'mano_sides' {sides}")
    frames = parse_frames(options.frames, num_frames, where)
    if frames is None:
        frames = longest_run(annotated)
    missing = [t for t in frames if not annotated[t]]
    if missing:
        raise CaptureError(f"{pm_path}: no hand pose at frame(s) {missing[:8]}; choose --frames within the "
                           "annotated frames")
    chosen = select_cameras(serials, options.cameras, meta_path)
    for s in chosen:
        if not (seq / s).is_dir():
            raise CaptureError(f"{seq / s}: camera folder is missing (serial {s} of {meta_path})")

    # Extrinsics: sequence_loader.py _load_extrinsics: 'extrinsics' holds 12-vectors per serial
    # (camera-to-master) and 'tag_1' (tag-to-master); camera-to-world = inv(tag_1) @ camera-to-master.
    extr_path = root / "calibration" / "extrinsics" / str(meta["calibration"]["extrinsics"]) / "extrinsics.json"
    extr = read_json(extr_path)
    require(extr, ("extrinsics",), extr_path, "HO-Cap extrinsics layout")
    require(extr["extrinsics"], ("tag_1",), extr_path, "HO-Cap extrinsics layout")
    tag_1_inv = np.linalg.inv(_rows(extr["extrinsics"]["tag_1"], extr_path, "extrinsics.tag_1"))
    cameras = []
    for s in chosen:
        if s not in extr["extrinsics"]:
            raise CaptureError(f"{extr_path}: serial {s!r} is missing from field 'extrinsics' "
                               f"(have {sorted(extr['extrinsics'])})")
        c2w = tag_1_inv @ _rows(extr["extrinsics"][s], extr_path, f"extrinsics.{s}")
        R, t = invert_rigid(c2w[:3, :3], c2w[:3, 3])
        # Intrinsics: sequence_loader.py _load_intrinsics: intrinsics/<serial>_<W>x<H>.json, 'color'
        # with fx, fy, ppx, ppy (librealsense: pixel centres at integers).
        intr_path = root / "calibration" / "intrinsics" / f"{s}_{width}x{height}.json"
        intr = read_json(intr_path)
        require(intr, ("color",), intr_path, "HO-Cap intrinsics layout")
        require(intr["color"], ("fx", "fy", "ppx", "ppy"), intr_path, "HO-Cap intrinsics layout")
        c = intr["color"]
        vals = numbers([c["fx"], c["fy"], c["ppx"], c["ppy"]], (4,), intr_path, "color")
        cameras.append(Camera(name=camera_name(s), K=intrinsics_matrix(*vals), R=R, t=t, width=width,
                              height=height, where=str(intr_path)))

    # Hands: one subject's betas for every hand (sequence_loader.py _load_mano_beta, mano.json 'betas');
    # hocap/layers/mano_layer.py: ManoLayer(flat_hand_mean=True, ncomps=45, use_pca=True), metres.
    beta_path = root / "calibration" / "mano" / str(meta["calibration"]["mano"]) / "mano.json"
    calib = read_json(beta_path)
    require(calib, ("betas",), beta_path, "HO-Cap MANO calibration layout")
    betas = numbers(calib["betas"], (10,), beta_path, "betas")
    T = len(frames)
    hands = {}
    for side in sides:
        comps, _, _ = mano_components(side, options.mano_dir, where)
        p = poses_m[HAND_INDEX[side], frames]
        hands[side] = ManoSequence(side=side, global_orient=p[:, :3].copy(),
                                   hand_pose=pca_to_axis_angle(p[:, 3:48], comps, None),
                                   betas=np.tile(betas, (T, 1)), transl=p[:, 48:51].copy())

    # Object: poses_o rows are quaternion (x, y, z, w) + translation, object-to-world
    # (hocap/utils/common.py quat_to_mat: scipy from_quat). No grasp index: --object, or the object
    # nearest the hands (mean distance of its origin to the hands' translations) over the frames.
    rows = poses_o[:, frames]
    valid_all = np.isfinite(rows).all(axis=2) & (np.linalg.norm(rows[..., :4], axis=2) > 0.5)
    if options.object is not None:
        if options.object not in object_ids:
            raise CaptureError(f"{meta_path}: object {options.object!r} is not in field 'object_ids' {object_ids}")
        oi = object_ids.index(options.object)
    else:
        wrist = np.mean([h.transl for h in hands.values()], axis=0)  # [T, 3]
        near = [np.linalg.norm(rows[o, valid_all[o], 4:] - wrist[valid_all[o]], axis=1).mean()
                if valid_all[o].any() else np.inf for o in range(len(object_ids))]
        oi = int(np.argmin(near))
    valid = valid_all[oi]
    if not valid[0]:
        raise CaptureError(f"{po_path}: object {object_ids[oi]} has no pose at frame {frames[0]}, the first "
                           "imported frame (the object is initialised there)")
    track_poses = np.tile(np.eye(4), (T, 1, 1))
    track_poses[valid, :3, :3] = quat_xyzw_to_matrix(rows[oi, valid, :4])
    track_poses[valid, :3, 3] = rows[oi, valid, 4:]
    # sequence_loader.py object_textured_mesh_files: models/<object id>/textured_mesh.obj
    mesh_path = root / "models" / object_ids[oi] / "textured_mesh.obj"
    mesh = load_mesh(mesh_path)
    track = ObjectTrack(vertices=np.asarray(mesh.vertices, dtype=np.float64),
                        faces=np.asarray(mesh.faces, dtype=np.int64), poses=track_poses, valid=valid,
                        mesh_file=str(mesh_path))

    def load_view(t: int, c: int) -> tuple[np.ndarray, np.ndarray | None]:
        folder = seq / chosen[c]
        path = folder / f"color_{frames[t]:06d}.jpg"
        img = read_color(path, (width, height))
        if img.shape[:2] != (height, width):
            raise CaptureError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, meta.json says {width}x{height}")
        mask = None
        mpath = folder / f"mask_{frames[t]:06d}.png"  # sequence_loader.py get_mask_image
        if options.masks and mpath.is_file():
            labels = read_grey(mpath, (width, height))
            mask = np.where(labels > 0, 255, 0).astype(np.uint8)
        return img, mask

    info = {
        "source": {"dataset": "hocap", "sequence": str(seq), "frames": [int(f) for f in frames],
                   "serials": {camera_name(s): s for s in chosen}, "object": object_ids[oi],
                   "world": "tag_1 (table) frame"},
        "hand_model": "mano",
        "mano_pose": "axis-angle relative to the flat hand: hand_pose = pca @ hands_components[:45] "
                     "(HO-Cap fits with flat_hand_mean=True)",
    }
    return assemble(cameras, [None] * len(cameras), T, load_view, hands, mesh, track, info, options,
                    options.fps or DEFAULT_FPS)
