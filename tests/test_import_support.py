"""Fixture writers for the importer tests: a synthetic capture in each dataset's own layout.

The writers follow the layouts as the toolkits read them (see the importer
modules for the toolkit files); the hand is the procedural hand exported as
a MANO-format pickle with PCA components.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from dytact_core.cameras import Camera
from dytact_core.capture import Capture
from dytact_core.hands import build_procedural_hand, export_mano_pickle, load_hand_model
from dytact_core.importers.common import axis_angle_to_pca, opencv_matrix, shift_mano_frame

SERIALS = ["836212060125", "839512060362", "840412060917"]  # dex_ycb_toolkit/dex_ycb.py _SERIALS[:3]
UPSAMPLE = 4
TEXTURE_RGB = (200, 120, 40)


@lru_cache(maxsize=1)
def synthetic_capture() -> Capture:
    """A small grasp: 3 views, 5 frames, 160x120, right hand."""
    from dytact_core.synth import SynthConfig, generate_capture

    return generate_capture(SynthConfig(views=3, heldout_views=0, frames=5, width=160, height=120,
                                        object_points=300, seed=3))


def write_mano_dir(folder: Path) -> Path:
    """The procedural hands as MANO_RIGHT.pkl / MANO_LEFT.pkl (official keys, PCA included)."""
    folder.mkdir(parents=True, exist_ok=True)
    for side in ("right", "left"):
        export_mano_pickle(build_procedural_hand(side), folder / f"MANO_{side.upper()}.pkl")
    return folder


def write_textured_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, rgb=TEXTURE_RGB) -> None:
    """An OBJ with a one-colour 4x4 texture (mtl + PNG beside it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:] = rgb
    cv2.imwrite(str(path.parent / "texture_map.png"), tex[..., ::-1])
    (path.with_suffix(".mtl")).write_text("newmtl material_0\nKd 1 1 1\nmap_Kd texture_map.png\n")
    lines = [f"mtllib {path.with_suffix('.mtl').name}", "usemtl material_0"]
    lines += [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in vertices]
    lines += ["vt 0.5 0.5"]
    lines += [f"f {a + 1}/1 {b + 1}/1 {c + 1}/1" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


@dataclass
class Expected:
    """What importing the fixture must give back (master / world frame of the dataset)."""

    cameras: list[Camera]
    global_orient: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray
    object_poses: np.ndarray
    images: list[list[np.ndarray]]  # at the synthetic size
    masks: list[list[np.ndarray]]


def _world_change(cap: Capture, R0: np.ndarray, t0: np.ndarray, mano_dir: Path):
    """Cameras, MANO and object poses after moving the world by X -> R0 X + t0."""
    cams = [Camera(name=c.name, K=c.K, R=c.R @ R0.T, t=c.t - c.R @ R0.T @ t0, width=c.width, height=c.height)
            for c in cap.cameras]
    seq = cap.hands["right"]
    import torch

    model = load_hand_model("right", "mano", mano_dir=mano_dir, dtype=torch.float64)
    root = model.rest_joints(torch.as_tensor(seq.betas))[:, 0].numpy()
    go, tr = shift_mano_frame(R0, t0, seq.global_orient, seq.transl, root)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R0, t0
    poses = np.einsum("ij,tjk->tik", T, cap.gt.object_poses)
    return cams, go, tr, poses


def upsample(img: np.ndarray) -> np.ndarray:
    return cv2.resize(img, (img.shape[1] * UPSAMPLE, img.shape[0] * UPSAMPLE), interpolation=cv2.INTER_NEAREST)


def write_dexycb(root: Path, mano_dir: Path, cap: Capture | None = None) -> tuple[Path, Expected]:
    """The synthetic capture as DexYCB: <root>/<subject>/<seq>, calibration/, models/.

    The world becomes camera 0's frame (DexYCB's master camera); images are
    upsampled 4x to 640x480 and written as JPEG.
    """
    cap = cap or synthetic_capture()
    c0 = cap.cameras[0]
    cams, go, tr, obj_poses = _world_change(cap, c0.R, c0.t, mano_dir)
    seq = root / "20200709-subject-01" / "20200709_141754"
    calib = root / "calibration"
    (calib / "intrinsics").mkdir(parents=True, exist_ok=True)
    W, H = c0.width * UPSAMPLE, c0.height * UPSAMPLE
    extr = {}
    big = []
    for serial, cam in zip(SERIALS, cams):
        K = cam.K.copy()
        K[:2] *= UPSAMPLE
        big.append(Camera(name=f"cam_{serial}", K=K, R=cam.R, t=cam.t, width=W, height=H))
        Kcv = opencv_matrix(K)
        intr = {"color": {"fx": float(Kcv[0, 0]), "fy": float(Kcv[1, 1]), "ppx": float(Kcv[0, 2]),
                          "ppy": float(Kcv[1, 2])}}
        (calib / "intrinsics" / f"{serial}_{W}x{H}.yml").write_text(yaml.safe_dump(intr))
        Rc2w, tc2w = cam.R.T, -cam.R.T @ cam.t
        extr[serial] = [float(v) for v in np.hstack([Rc2w, tc2w[:, None]]).reshape(12)]
    extr["apriltag"] = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0]
    (calib / "extrinsics_20200702_151821").mkdir(parents=True, exist_ok=True)
    (calib / "extrinsics_20200702_151821" / "extrinsics.yml").write_text(
        yaml.safe_dump({"extrinsics": extr, "master": SERIALS[0]}))
    seqm = cap.hands["right"]
    (calib / "mano_20200709-subject-01").mkdir(parents=True, exist_ok=True)
    (calib / "mano_20200709-subject-01" / "mano.yml").write_text(
        yaml.safe_dump({"betas": [float(b) for b in seqm.betas[0]]}))
    T = cap.num_frames
    meta = {"serials": SERIALS, "num_frames": T, "ycb_ids": [2, 4], "ycb_grasp_ind": 1, "mano_sides": ["right"],
            "mano_calib": ["20200709-subject-01"], "extrinsics": "20200702_151821", "pcd_downsample": True}
    seq.mkdir(parents=True, exist_ok=True)
    (seq / "meta.yml").write_text(yaml.safe_dump(meta))
    from dytact_core.hands.mano import load_mano_data

    data = load_mano_data(mano_dir / "MANO_RIGHT.pkl", "right")
    comps, mean = data.hands_components, data.hands_mean
    pca = axis_angle_to_pca(seqm.hand_pose, comps, mean)
    pose_m = np.concatenate([go, pca, tr], axis=1)[:, None].astype(np.float32)
    quat = Rotation.from_matrix(obj_poses[:, :3, :3]).as_quat()  # x, y, z, w
    pose_y = np.zeros((T, 2, 7), np.float32)
    pose_y[:, 0] = [0, 0, 0, 1, 0, 0, 0]  # the other object: no pose
    pose_y[:, 1, :4], pose_y[:, 1, 4:] = quat, obj_poses[:, :3, 3]
    np.savez(seq / "pose.npz", pose_m=pose_m, pose_y=pose_y)
    for c, serial in enumerate(SERIALS):
        folder = seq / serial
        folder.mkdir(exist_ok=True)
        for t in range(T):
            img = upsample(cap.frames[t].images[c])
            cv2.imwrite(str(folder / f"color_{t:06d}.jpg"), img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
            seg = np.where(upsample(cap.frames[t].masks[c]) > 0, 255, 0).astype(np.uint8)
            np.savez_compressed(folder / f"labels_{t:06d}.npz", seg=seg)
    write_textured_obj(root / "models" / "005_tomato_soup_can" / "textured_simple.obj", cap.gt.object_vertices,
                       cap.gt.object_faces)
    expected = Expected(cameras=big, global_orient=go, hand_pose=seqm.hand_pose, betas=seqm.betas, transl=tr,
                        object_poses=obj_poses, images=[f.images for f in cap.frames],
                        masks=[f.masks for f in cap.frames])
    return seq, expected


def hand_vertices(mano_dir: Path, side: str, go, pose, betas, transl) -> np.ndarray:
    """(T, V, 3) vertices of the exported model at these parameters, float64."""
    import torch

    model = load_hand_model(side, "mano", mano_dir=mano_dir, dtype=torch.float64)
    a = [torch.as_tensor(np.asarray(x, dtype=np.float64)) for x in (go, pose, betas, transl)]
    return model(*a).vertices.numpy()


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1))


HOCAP_SERIALS = ["037522251142", "043422252387", "046122250168"]


def write_hocap(root: Path, mano_dir: Path, cap: Capture | None = None) -> tuple[Path, Expected]:
    """The synthetic capture as HO-Cap: <root>/subject_1/<date>, calibration/, models/.

    The synthetic world is the tag_1 frame; the master is camera 0, so the
    extrinsics are camera-to-master and tag_1 is world-to-master.
    """
    from dytact_core.hands.mano import load_mano_data

    cap = cap or synthetic_capture()
    c0 = cap.cameras[0]
    w2m = c0.viewmat
    seq = root / "subject_1" / "20231025_165502"
    seq.mkdir(parents=True)
    calib = root / "calibration"
    W, H = c0.width, c0.height
    extr = {}
    for serial, cam in zip(HOCAP_SERIALS, cap.cameras):
        Kcv = opencv_matrix(cam.K)
        write_json(calib / "intrinsics" / f"{serial}_{W}x{H}.json",
                   {"serial": serial, "color": {"width": W, "height": H, "fx": float(Kcv[0, 0]),
                                                "fy": float(Kcv[1, 1]), "ppx": float(Kcv[0, 2]),
                                                "ppy": float(Kcv[1, 2]), "coeffs": [0.0] * 5}})
        c2m = w2m @ np.linalg.inv(cam.viewmat)
        extr[serial] = [float(v) for v in c2m[:3].reshape(12)]
    extr["tag_0"] = [float(v) for v in w2m[:3].reshape(12)]
    extr["tag_1"] = [float(v) for v in w2m[:3].reshape(12)]
    write_json(calib / "extrinsics" / "extrinsics_20231014" / "extrinsics.json",
               {"rs_master": HOCAP_SERIALS[0], "extrinsics": extr})
    seqm = cap.hands["right"]
    write_json(calib / "mano" / "subject_1" / "mano.json", {"betas": [float(b) for b in seqm.betas[0]]})
    T = cap.num_frames
    write_json(seq / "meta.json", {
        "num_frames": T, "object_ids": ["G01_1", "G01_2"], "mano_sides": ["right"], "task_id": 1,
        "realsense": {"serials": HOCAP_SERIALS, "width": W, "height": H},
        "hololens": {"serials": ["hl00"], "depth_mode": "AHAT", "pv_width": 640, "pv_height": 360,
                     "depth_width": 512, "depth_height": 512},
        "calibration": {"mano": "subject_1", "extrinsics": "extrinsics_20231014"}})
    comps = load_mano_data(mano_dir / "MANO_RIGHT.pkl", "right").hands_components
    poses_m = -np.ones((2, T, 51), np.float32)  # the left hand: not in the sequence
    poses_m[0] = np.concatenate([seqm.global_orient, axis_angle_to_pca(seqm.hand_pose, comps, None),
                                 seqm.transl], axis=1)
    np.save(seq / "poses_m.npy", poses_m)
    obj = cap.gt.object_poses
    poses_o = np.zeros((2, T, 7), np.float32)
    poses_o[0, :, 3:] = [1.0, 1.0, 1.0, 0.0]  # a second object that stays put, far from the hand
    poses_o[1, :, :4] = Rotation.from_matrix(obj[:, :3, :3]).as_quat()
    poses_o[1, :, 4:] = obj[:, :3, 3]
    np.save(seq / "poses_o.npy", poses_o)
    for c, serial in enumerate(HOCAP_SERIALS):
        (seq / serial).mkdir()
        for t in range(T):
            cv2.imwrite(str(seq / serial / f"color_{t:06d}.jpg"), cap.frames[t].images[c][..., ::-1],
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
            cv2.imwrite(str(seq / serial / f"mask_{t:06d}.png"), np.where(cap.frames[t].masks[c] > 0, 2, 0)
                        .astype(np.uint8))
    write_textured_obj(root / "models" / "G01_2" / "textured_mesh.obj", cap.gt.object_vertices,
                       cap.gt.object_faces)
    return seq, Expected(cameras=cap.cameras, global_orient=seqm.global_orient, hand_pose=seqm.hand_pose,
                         betas=seqm.betas, transl=seqm.transl, object_poses=obj,
                         images=[f.images for f in cap.frames], masks=[f.masks for f in cap.frames])


MANUS_CAMERAS = ["brics-odroid-001_cam0", "brics-odroid-002_cam1", "brics-odroid-003_cam0"]
MANUS_DIST = np.array([-0.12, 0.03, 0.001, -0.0008])


def distort(image: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """What a lens with `dist` shows of the pinhole view `image` (K in the capture's convention)."""
    h, w = image.shape[:2]
    Kcv = opencv_matrix(K)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([xx.ravel(), yy.ravel()], axis=1)[:, None]
    und = cv2.undistortPoints(pts, Kcv, dist, P=Kcv).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def write_manus(root: Path, mano_dir: Path, cap: Capture | None = None) -> tuple[Path, Path, Path, Expected]:
    """The synthetic capture as MANUS-Grasps: (grasp folder, videos folder, object mesh, expected).

    MANO files every second frame (0, 2, ...), videos with every frame, the
    lens distorted by MANUS_DIST, the PCA-30 projection of the pose.
    """
    from dytact_core.hands.mano import load_mano_data

    cap = cap or synthetic_capture()
    subject = root / "chandradeep"
    seq = subject / "grasps" / "bags1_grasp1"
    params = seq / "mano" / "mano_params"
    params.mkdir(parents=True)
    (subject / "calib.object").mkdir(parents=True)
    lines = ["# cam_id width height fx fy cx cy k1 k2 p1 p2 cam_name qvec(w x y z) tvec"]
    for i, (name, cam) in enumerate(zip(MANUS_CAMERAS, cap.cameras)):
        Kcv = opencv_matrix(cam.K)
        x, y, z, w = Rotation.from_matrix(cam.R).as_quat()
        vals = [i, cam.width, cam.height, Kcv[0, 0], Kcv[1, 1], Kcv[0, 2], Kcv[1, 2], *MANUS_DIST, name,
                w, x, y, z, *cam.t]
        lines.append(" ".join(v if isinstance(v, str) else repr(float(v)) if isinstance(v, float) or
                              isinstance(v, np.floating) else str(v) for v in vals))
    (subject / "calib.object" / "optim_params.txt").write_text("\n".join(lines) + "\n")
    seqm = cap.hands["right"]
    comps = load_mano_data(mano_dir / "MANO_RIGHT.pkl", "right").hands_components
    pca = axis_angle_to_pca(seqm.hand_pose, comps, None, n=30)
    T = cap.num_frames
    for t in range(T):
        np.savez(params / f"{2 * t}.npz", angle=np.concatenate([seqm.global_orient[t], pca[t]]),
                 shape=seqm.betas[t], trans=seqm.transl[t], scale=np.array([1.0]))
    videos = root / "raw_videos" / "synced"
    for c, name in enumerate(MANUS_CAMERAS):
        cam = cap.cameras[c]
        (videos / name).mkdir(parents=True)
        vw = cv2.VideoWriter(str(videos / name / f"{name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30,
                             (cam.width, cam.height))
        for t in range(T):
            img = distort(cap.frames[t].images[c], cam.K, MANUS_DIST)
            for _ in range(2):  # every frame; MANO only every second
                vw.write(np.ascontiguousarray(img[..., ::-1]))
        vw.release()
    pose0 = cap.gt.object_poses[0]
    world = cap.gt.object_vertices @ pose0[:3, :3].T + pose0[:3, 3]
    mesh = root / "object" / "object.obj"
    write_textured_obj(mesh, world, cap.gt.object_faces)
    from dytact_core.importers.common import pca_to_axis_angle

    return seq, videos, mesh, Expected(
        cameras=cap.cameras, global_orient=seqm.global_orient, hand_pose=pca_to_axis_angle(pca, comps, None),
        betas=seqm.betas, transl=seqm.transl, object_poses=np.tile(np.eye(4), (T, 1, 1)),
        images=[f.images for f in cap.frames], masks=[])
