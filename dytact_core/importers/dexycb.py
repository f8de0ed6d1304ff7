"""DexYCB (NVlabs/dex-ycb-toolkit) sequence -> capture.

Layout, each key checked against the toolkit (files named next to the code
that reads them)::

    <root>/<subject>/<seq>/meta.yml
    <root>/<subject>/<seq>/pose.npz                  pose_m [F, hands, 51], pose_y [F, objects, 7]
    <root>/<subject>/<seq>/<serial>/color_%06d.jpg
    <root>/<subject>/<seq>/<serial>/labels_%06d.npz  seg: YCB id or 255 (hand), optional
    <root>/calibration/intrinsics/<serial>_<W>x<H>.yml   color: {fx, fy, ppx, ppy}
    <root>/calibration/extrinsics_<id>/extrinsics.yml    extrinsics: {<serial>: 3x4 camera-to-world}
    <root>/calibration/mano_<id>/mano.yml                betas
    <root>/models/<ycb class>/textured_simple.obj

The world is the master camera's frame (its extrinsics are the identity);
the capture keeps it. Hand poses are manopth's: 3 global axis-angle + 45
PCA coefficients with flat_hand_mean=False + 3 translation (metres).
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
    image_size,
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
    read_npy_arrays,
    read_yaml,
    require,
    select_cameras,
)

# dex_ycb_toolkit/dex_ycb.py, _YCB_CLASSES: meta.yml's ycb_ids -> model folder.
YCB_CLASSES = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
HAND_LABEL = 255  # dex_ycb_toolkit/coco_eval.py: seg == 255 is the hand
# dex_ycb_toolkit/sequence_loader.py: a pose_y row equal to this marks an object without a pose.
NO_OBJECT_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
DEFAULT_FPS = 30.0  # the DexYCB paper: 30 fps; the toolkit itself states no rate
META_KEYS = ("serials", "num_frames", "ycb_ids", "ycb_grasp_ind", "mano_sides", "mano_calib", "extrinsics")


def find_sequence(src: Path, sequence: str | None) -> tuple[Path, Path]:
    """(dataset root, sequence folder) from SRC = a sequence folder or the root plus --sequence."""
    src = Path(src)
    if not src.is_dir():
        raise CaptureError(f"{src}: DexYCB folder does not exist")
    if sequence is None:
        if (src / "meta.yml").is_file():
            return src.parent.parent, src
        raise CaptureError(f"{src}: no meta.yml here; pass a sequence folder <subject>/<seq>, or the "
                           "dataset root with --sequence <subject>/<seq>")
    seq = src / sequence
    if not (seq / "meta.yml").is_file():
        raise CaptureError(f"{seq}/meta.yml: file is missing (--sequence {sequence!r} under {src})")
    return src, seq


def read_dexycb(src: str | Path, options: ImportOptions) -> Imported:
    """Read one DexYCB sequence as a capture (see the module docstring)."""
    root, seq = find_sequence(Path(src), options.sequence)
    where = f"DexYCB {seq}"
    meta_path = seq / "meta.yml"
    meta = read_yaml(meta_path)
    # dex_ycb_toolkit/sequence_loader.py (SequenceLoader.__init__) and dex_ycb.py read these keys.
    require(meta, META_KEYS, meta_path, "DexYCB meta.yml layout")
    serials = [str(s) for s in listed(meta["serials"], meta_path, "serials")]
    sides = [str(s) for s in listed(meta["mano_sides"], meta_path, "mano_sides")]
    if any(s not in ("left", "right") for s in sides) or len(set(sides)) != len(sides):
        raise CaptureError(f"{meta_path}: field 'mano_sides' is {sides!r}, expected distinct 'left' / 'right'")
    if len(listed(meta["mano_calib"], meta_path, "mano_calib")) != len(sides):
        raise CaptureError(f"{meta_path}: field 'mano_calib' has {len(meta['mano_calib'])} entries, "
                           f"'mano_sides' {len(sides)}")
    num_frames = integer(meta["num_frames"], meta_path, "num_frames", minimum=1)
    ycb_ids = listed(meta["ycb_ids"], meta_path, "ycb_ids")
    gi = integer(meta["ycb_grasp_ind"], meta_path, "ycb_grasp_ind")
    if gi >= len(ycb_ids):
        raise CaptureError(f"{meta_path}: field 'ycb_grasp_ind' is {gi}, but field 'ycb_ids' has {len(ycb_ids)} "
                           "entries")

    # pose.npz: sequence_loader.py loads pose_y [F, objects, 7] and pose_m [F, hands, 51].
    pose_path = seq / "pose.npz"
    poses = read_npy_arrays(pose_path, ("pose_m", "pose_y"))
    pose_m, pose_y = poses["pose_m"].astype(np.float64), poses["pose_y"].astype(np.float64)
    if pose_m.ndim != 3 or pose_m.shape[2] != 51 or pose_m.shape[:2] != (num_frames, len(sides)):
        raise CaptureError(f"{pose_path}: field 'pose_m' has shape {pose_m.shape}, expected "
                           f"({num_frames}, {len(sides)}, 51); unknown layout version")
    if pose_y.ndim != 3 or pose_y.shape[2] != 7 or pose_y.shape[:2] != (num_frames, len(ycb_ids)):
        raise CaptureError(f"{pose_path}: field 'pose_y' has shape {pose_y.shape}, expected "
                           f"({num_frames}, {len(ycb_ids)}, 7); unknown layout version")

    # sequence_loader.py: `np.any(mano_pose != 0.0, axis=2)` marks the annotated frames.
    annotated = np.all(np.any(pose_m != 0.0, axis=2), axis=1)
    if not annotated.any():
        raise CaptureError(f"{pose_path}: field 'pose_m' is all zero: no frame has a hand annotation")
    frames = parse_frames(options.frames, num_frames, where)
    if frames is None:
        frames = longest_run(annotated)
    missing = [t for t in frames if not annotated[t]]
    if missing:
        raise CaptureError(f"{pose_path}: field 'pose_m' is all zero (no hand annotation) at frame(s) "
                           f"{missing[:8]}{'...' if len(missing) > 8 else ''}; choose --frames within the "
                           f"annotated frames {_runs(annotated)}")

    chosen = select_cameras(serials, options.cameras, meta_path)
    first = seq / chosen[0] / f"color_{frames[0]:06d}.jpg"
    for s in chosen:
        if not (seq / s).is_dir():
            raise CaptureError(f"{seq / s}: camera folder is missing (serial {s} of {meta_path})")
    width, height = image_size(first)  # from the header: nothing is decoded before the size is known

    # Extrinsics: sequence_loader.py reads extrinsics_<meta.extrinsics>/extrinsics.yml, key
    # 'extrinsics' holding a 12-vector per serial, viewed as 3x4 [R | t] camera-to-world.
    extr_path = root / "calibration" / f"extrinsics_{meta['extrinsics']}" / "extrinsics.yml"
    extr = read_yaml(extr_path)
    require(extr, ("extrinsics",), extr_path, "DexYCB extrinsics layout")
    if not isinstance(extr["extrinsics"], dict):
        raise CaptureError(f"{extr_path}: field 'extrinsics' is not a mapping of serials")
    by_serial = {str(k): v for k, v in extr["extrinsics"].items()}
    cameras = []
    for s in chosen:
        if s not in by_serial:
            raise CaptureError(f"{extr_path}: serial {s!r} is missing from field 'extrinsics' "
                               f"(have {sorted(by_serial)})")
        T = numbers(by_serial[s], (3, 4), extr_path, f"extrinsics.{s}")
        R, t = invert_rigid(T[:, :3], T[:, 3])
        # Intrinsics: sequence_loader.py reads intrinsics/<serial>_640x480.yml, key 'color' with
        # fx, fy, ppx, ppy (librealsense: pixel centres at integers). The size is the images'.
        intr_path = root / "calibration" / "intrinsics" / f"{s}_{width}x{height}.yml"
        intr = read_yaml(intr_path)
        require(intr, ("color",), intr_path, "DexYCB intrinsics layout")
        require(intr["color"], ("fx", "fy", "ppx", "ppy"), intr_path, "DexYCB intrinsics layout")
        c = intr["color"]
        vals = numbers([c["fx"], c["fy"], c["ppx"], c["ppy"]], (4,), intr_path, "color")
        cameras.append(Camera(name=camera_name(s), K=intrinsics_matrix(*vals), R=R, t=t, width=width,
                              height=height, where=str(intr_path)))

    # Hands: betas from calibration/mano_<id>/mano.yml (sequence_loader.py, key 'betas'); poses
    # through manopth's ManoLayer(flat_hand_mean=False, ncomps=45, use_pca=True)
    # (dex_ycb_toolkit/layers/mano_layer.py), translation added after posing, in metres.
    hands = {}
    T = len(frames)
    for h, side in enumerate(sides):
        beta_path = root / "calibration" / f"mano_{meta['mano_calib'][h]}" / "mano.yml"
        calib = read_yaml(beta_path)
        require(calib, ("betas",), beta_path, "DexYCB MANO calibration layout")
        betas = numbers(calib["betas"], (10,), beta_path, "betas")
        comps, mean, _ = mano_components(side, options.mano_dir, where)
        p = pose_m[frames, h]
        hands[side] = ManoSequence(side=side, global_orient=p[:, :3].copy(),
                                   hand_pose=pca_to_axis_angle(p[:, 3:48], comps, mean),
                                   betas=np.tile(betas, (T, 1)), transl=p[:, 48:51].copy())

    # Object: the grasped one, ycb_ids[ycb_grasp_ind]; its mesh models/<class>/textured_simple.obj
    # (dex_ycb.py); pose_y rows are quaternion (x, y, z, w) + translation, object-to-world
    # (sequence_loader.py transform_ycb: Rot.from_quat(q), v = R v + t).
    ycb_id = integer(ycb_ids[gi], meta_path, f"ycb_ids[{gi}]")
    if ycb_id not in YCB_CLASSES:
        raise CaptureError(f"{meta_path}: field 'ycb_ids' has {ycb_id}, not a DexYCB object id (1..21)")
    mesh_path = root / "models" / YCB_CLASSES[ycb_id] / "textured_simple.obj"
    mesh = load_mesh(mesh_path)
    rows = pose_y[frames, gi]
    valid = ~np.all(np.isclose(rows, NO_OBJECT_POSE, atol=0.0), axis=1)
    if not valid[0]:
        raise CaptureError(f"{pose_path}: field 'pose_y' has no pose of object {YCB_CLASSES[ycb_id]} at "
                           f"frame {frames[0]}, the first imported frame (the object is initialised there)")
    track_poses = np.tile(np.eye(4), (T, 1, 1))
    track_poses[valid, :3, :3] = quat_xyzw_to_matrix(rows[valid, :4])
    track_poses[valid, :3, 3] = rows[valid, 4:]
    track = ObjectTrack(vertices=np.asarray(mesh.vertices, dtype=np.float64),
                        faces=np.asarray(mesh.faces, dtype=np.int64), poses=track_poses, valid=valid,
                        mesh_file=str(mesh_path))

    grasp_label = ycb_id

    def load_view(t: int, c: int) -> tuple[np.ndarray, np.ndarray | None]:
        folder = seq / chosen[c]
        img = read_color(folder / f"color_{frames[t]:06d}.jpg", (width, height))
        if img.shape[:2] != (height, width):
            raise CaptureError(f"{folder}/color_{frames[t]:06d}.jpg: image is {img.shape[1]}x{img.shape[0]}, "
                               f"expected {width}x{height}")
        mask = None
        label = folder / f"labels_{frames[t]:06d}.npz"
        if options.masks and label.is_file():
            # dex_ycb_toolkit/coco_eval.py: labels_*.npz 'seg' holds the YCB id or 255 (hand) per pixel.
            seg = read_npy_arrays(label, ("seg",))["seg"]
            if seg.shape != (height, width):
                raise CaptureError(f"{label}: field 'seg' has shape {seg.shape}, expected {(height, width)}")
            mask = np.where((seg == HAND_LABEL) | (seg == grasp_label), 255, 0).astype(np.uint8)
        return img, mask

    info = {
        "source": {"dataset": "dexycb", "sequence": str(seq), "frames": [int(f) for f in frames],
                   "serials": {camera_name(s): s for s in chosen}, "object": YCB_CLASSES[ycb_id],
                   "world": "master camera frame"},
        "hand_model": "mano",
        "mano_pose": "axis-angle relative to the flat hand: hand_pose = pca @ hands_components[:45] + hands_mean "
                     "(DexYCB fits with flat_hand_mean=False)",
    }
    return assemble(cameras, [None] * len(cameras), T, load_view, hands, mesh, track, info, options,
                    options.fps or DEFAULT_FPS)


def _runs(valid: np.ndarray) -> str:
    """'a:b, c:d' of the runs of True."""
    out, start = [], None
    for i, v in enumerate(list(valid) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            out.append(f"{start}:{i}")
            start = None
    return ", ".join(out[:6]) + (", ..." if len(out) > 6 else "")
