"""MANUS-Grasps (brown-ivl/manus) grasp sequence -> capture.

Layout, as scripts/dataset_helpers/load_videos.py and src/utils/params.py
read it::

    <root>/<subject>/grasps/<seq>/mano/mano_params/<frame>.npz   angle, shape, trans, scale
    <root>/<subject>/calib.object/optim_params.txt               BRICS calibration rows
    <videos>/<camera>/*.avi                                       raw synced videos (separate download)

Cameras are world-to-camera with a (w, x, y, z) quaternion and OpenCV
distortion (k1, k2, p1, p2); the images are undistorted here. Hands:
manopth with flat_hand_mean=True and 30 PCA components, right hand only,
``v = v_mm / 1000 * scale + trans``. The dataset has no object mesh or
object pose per frame: the object (static in a grasp) comes from
--object-mesh, in world coordinates.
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
    load_mesh,
    mano_components,
    numbers,
    parse_frames,
    pca_to_axis_angle,
    quat_wxyz_to_matrix,
    read_npy_arrays,
    select_cameras,
)

NUM_PCA = 30  # load_videos.py: ManoLayer(use_pca=True, flat_hand_mean=True, ncomps=30)
DEFAULT_FPS = 30.0  # not stated by the toolkit code
# src/utils/params.py read_params: the columns of optim_params.txt, in order.
PARAM_COLUMNS = ("cam_id", "width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "cam_name",
                 "qvecw", "qvecx", "qvecy", "qvecz", "tvecx", "tvecy", "tvecz")


def read_optim_params(path: Path) -> dict[str, dict]:
    """Camera name -> row of a BRICS optim_params.txt (whitespace separated, '#' comments)."""
    if not path.is_file():
        raise CaptureError(f"{path}: calibration file is missing")
    rows = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != len(PARAM_COLUMNS):
            raise CaptureError(f"{path}: line {n} has {len(parts)} fields, expected {len(PARAM_COLUMNS)} "
                               f"({' '.join(PARAM_COLUMNS)}); unknown layout version")
        row = dict(zip(PARAM_COLUMNS, parts))
        try:
            vals = {k: (row[k] if k == "cam_name" else float(row[k])) for k in PARAM_COLUMNS}
        except ValueError as exc:
            raise CaptureError(f"{path}: line {n} has a field that is not a number ({exc})") from None
        if not all(np.isfinite(v) for k, v in vals.items() if k != "cam_name"):
            raise CaptureError(f"{path}: line {n} has a non-finite number")
        rows[vals["cam_name"]] = vals
    if not rows:
        raise CaptureError(f"{path}: no camera rows")
    return dict(sorted(rows.items()))  # read_params sorts by cam_name


def _camera(row: dict, path: Path) -> tuple[Camera, np.ndarray]:
    """(pinhole camera, distortion) of one calibration row."""
    # src/utils/params.py get_extr: [R | t] from qvec (w, x, y, z) by COLMAP's qvec2rotmat; used as
    # P = K [R | t] (load_videos.py), so world-to-camera.
    q = np.array([row["qvecw"], row["qvecx"], row["qvecy"], row["qvecz"]])
    if not np.linalg.norm(q) > 0.5:
        raise CaptureError(f"{path}: camera {row['cam_name']!r} has quaternion {q.tolist()}, not a rotation")
    R = quat_wxyz_to_matrix(q / np.linalg.norm(q))
    t = np.array([row["tvecx"], row["tvecy"], row["tvecz"]])
    # get_intr: fx, fy, cx, cy and dist (k1, k2, p1, p2), used with cv2.undistort (pixel centres at integers).
    K = intrinsics_matrix(row["fx"], row["fy"], row["cx"], row["cy"])
    cam = Camera(name=camera_name(row["cam_name"]), K=K, R=R, t=t, width=integer(row["width"], path, "width", 1),
                 height=integer(row["height"], path, "height", 1), where=str(path))
    return cam, np.array([row["k1"], row["k2"], row["p1"], row["p2"]])


def _video(folder: Path) -> Path:
    """The first video of a camera folder (src/utils/reader.py: natsorted *.avi, the 0th)."""
    vids = sorted(list(folder.glob("*.avi")) + list(folder.glob("*.mp4")))
    if not vids:
        raise CaptureError(f"{folder}: no .avi / .mp4 video in the camera folder")
    return vids[0]


def read_manus(src: str | Path, options: ImportOptions) -> Imported:
    """Read one MANUS-Grasps grasp sequence as a capture (see the module docstring)."""
    import cv2

    src = Path(src)
    seq = src if options.sequence is None else src / options.sequence
    params_dir = seq / "mano" / "mano_params"
    if not params_dir.is_dir():
        raise CaptureError(f"{params_dir}: folder is missing; pass a grasp folder <subject>/grasps/<seq> "
                           "(or the root with --sequence)")
    where = f"MANUS {seq}"
    # load_videos.py: the frame number is the file name; files are every second frame.
    files = {}
    for f in params_dir.glob("*.npz"):
        if not (f.stem.isascii() and f.stem.isdigit()):
            raise CaptureError(f"{f}: MANO file name is not a frame number")
        files[int(f.stem)] = f
    if not files:
        raise CaptureError(f"{params_dir}: no <frame>.npz MANO files")
    numbers_all = sorted(files)
    if options.frames is not None:
        wanted = set(parse_frames(options.frames, numbers_all[-1] + 1, where))
        numbers_all = [n for n in numbers_all if n in wanted]
        if not numbers_all:
            raise CaptureError(f"{params_dir}: no MANO file in --frames {options.frames}")
    frames = numbers_all

    calib = Path(options.calib) if options.calib else seq.parent.parent / "calib.object" / "optim_params.txt"
    rows = read_optim_params(calib)
    chosen = select_cameras(list(rows), options.cameras, calib)
    if options.videos is None:
        raise CaptureError(f"{where}: the images are in the raw videos, a separate download: pass --videos DIR "
                           "(one folder per camera)")
    videos = Path(options.videos)
    cams, dists, caps = [], [], []
    for name in chosen:
        cam, dist = _camera(rows[name], calib)
        folder = videos / name
        if not folder.is_dir():
            raise CaptureError(f"{folder}: camera folder is missing (camera {name} of {calib})")
        cap = cv2.VideoCapture(str(_video(folder)))
        if not cap.isOpened():
            raise CaptureError(f"{_video(folder)}: not a readable video")
        cams.append(cam)
        dists.append(dist)
        caps.append(cap)

    # Hands: angle = 3 global + 30 PCA (flat hand mean), shape = betas, v = v / 1000 * scale + trans.
    comps, _, _ = mano_components("right", options.mano_dir, where)
    go, pose, betas, transl, scales = [], [], [], [], []
    for n in frames:
        a = read_npy_arrays(files[n], ("angle", "shape", "trans", "scale"))
        angle = numbers(a["angle"], (3 + NUM_PCA,), files[n], "angle")
        go.append(angle[:3])
        pose.append(pca_to_axis_angle(angle[None, 3:], comps, None)[0])
        betas.append(numbers(a["shape"], (10,), files[n], "shape"))
        transl.append(numbers(a["trans"], (3,), files[n], "trans"))
        scales.append(float(numbers(a["scale"], (1,), files[n], "scale")[0]))
    betas_a, transl_a, scale_a = np.array(betas), np.array(transl), np.array(scales)
    if not np.all(scale_a > 0):
        raise CaptureError(f"{params_dir}: field 'scale' has a value <= 0: {scale_a.min()}")
    # The capture's MANO has no scale: keep the root joint where the scaled hand has it,
    # s J0 + trans = J0 + transl (the hand's size is then off by the factor s).
    if np.any(scale_a != 1.0):
        import torch

        from dytact_core.hands import load_hand_model

        model = load_hand_model("right", "mano", mano_dir=options.mano_dir, dtype=torch.float64)
        root = model.rest_joints(torch.as_tensor(betas_a))[:, 0].numpy()
        transl_a = transl_a + (scale_a[:, None] - 1.0) * root
    hands = {"right": ManoSequence("right", np.array(go), np.array(pose), betas_a, transl_a)}

    if options.object_mesh is None:
        raise CaptureError(f"{where}: MANUS-Grasps has no object mesh: pass --object-mesh FILE "
                           "(the object in world coordinates, e.g. from its object-module fit)")
    mesh_path = Path(options.object_mesh)
    mesh = load_mesh(mesh_path)
    T = len(frames)
    track = ObjectTrack(vertices=np.asarray(mesh.vertices, dtype=np.float64),
                        faces=np.asarray(mesh.faces, dtype=np.int64), poses=np.tile(np.eye(4), (T, 1, 1)),
                        valid=np.ones(T, bool), mesh_file=str(mesh_path))

    def load_view(t: int, c: int) -> tuple[np.ndarray, None]:
        cap = caps[c]
        cap.set(cv2.CAP_PROP_POS_FRAMES, frames[t])  # reader.py: seek, then read
        ok, img = cap.read()
        if not ok:
            raise CaptureError(f"{videos / chosen[c]}: cannot read frame {frames[t]} of the video")
        cam = cams[c]
        if img.shape[:2] != (cam.height, cam.width):
            raise CaptureError(f"{videos / chosen[c]}: video is {img.shape[1]}x{img.shape[0]}, {calib} says "
                               f"{cam.width}x{cam.height}")
        return np.ascontiguousarray(img[..., ::-1]), None

    info = {
        "source": {"dataset": "manus", "sequence": str(seq), "frames": [int(f) for f in frames],
                   "serials": {camera_name(n): n for n in chosen}, "object": str(mesh_path),
                   "world": "BRICS calibration frame", "calibration": str(calib),
                   "mano_scale": [float(s) for s in scale_a]},
        "hand_model": "mano",
        "mano_pose": "axis-angle relative to the flat hand: hand_pose = pca @ hands_components[:30] "
                     "(MANUS fits with flat_hand_mean=True); its scale is not kept (transl keeps the root joint)",
    }
    try:
        return assemble(cams, dists, T, load_view, hands, mesh, track, info, options, options.fps or DEFAULT_FPS,
                        source_frames=frames)
    finally:
        for cap in caps:
            cap.release()
