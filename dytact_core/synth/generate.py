"""Synthesize a capture with exact ground truth.

    from dytact_core.synth import SynthConfig, generate_capture
    capture = generate_capture(SynthConfig(object="mug", scenario="handover"))

Pipeline: draw a subject (true betas and per-vertex detail), plan the grasp
and the motion on the true geometry, pose the true hands (template + detail,
then soft tissue against the object), frame a camera dome on everything
that moves, render training and held-out views with the mesh renderer,
take exact distances for the ground truth, and make the tracked input by
adding tracker noise to the true MANO parameters.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dytact_core.cameras import Camera, dome_rig
from dytact_core.capture import Capture, Frame, GroundTruth, ManoSequence
from dytact_core.errors import ConfigError
from dytact_core.synth.mesh_render import SceneMesh, render_scene
from dytact_core.synth.shapes import OBJECT_NAMES, ObjectShape, make_object, sample_surface
from dytact_core.synth.true_hand import (
    HandEvaluator,
    apply_detail,
    detail_offsets,
    distance_to_object,
    nail_weights,
    press_against,
    skin_albedo,
    vertex_normals,
)

SCENARIOS = ("grasp", "handover")
LABELS = {"right": 1, "left": 2, "object": 3}
_STAMP0_NS = 1_765_584_000_000_000_000
_GOLDEN_DEG = 180.0 * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a synthetic capture (same config and seed -> same bytes).

    Attributes
    ----------
    views, heldout_views : training and held-out dome cameras
    frames : T
    width, height : image size in pixels; None (both) picks the smallest square size, a
        multiple of 16, at which one pixel covers at most `max_mm_per_pixel` at the hand
    object : one of OBJECT_NAMES; scenario : "grasp" (right hand) or "handover" (right to left)
    seed : drives the subject, the tracker noise and the object sample
    noise_rot_deg : tracker rotation noise per joint (and global orientation), degrees (std)
    noise_transl_mm : tracker translation noise, mm (std per axis)
    noise_betas : tracker shape error, std per beta (constant over the sequence)
    tau : contact threshold (metres)
    object_points, object_noise_mm : size and noise of the object initialization sample
    dome_radius : camera distance to the workspace centre (metres)
    fps : frame rate of the stamps
    supersample : renderer supersampling factor per axis
    """

    views: int = 8
    heldout_views: int = 2
    frames: int = 16
    width: int | None = None
    height: int | None = None
    max_mm_per_pixel: float = 1.4
    object: str = "sphere"
    scenario: str = "grasp"
    seed: int = 0
    noise_rot_deg: float = 3.0
    noise_transl_mm: float = 3.0
    noise_betas: float = 0.5
    tau: float = 0.004
    object_points: int = 2000
    object_noise_mm: float = 1.0
    dome_radius: float = 0.8
    fps: float = 30.0
    supersample: int = 2

    def validate(self) -> None:
        """Raise ConfigError naming the first bad field and its value."""
        ints = {"views": 1, "heldout_views": 0, "frames": 5, "object_points": 1, "supersample": 1}
        if (self.width is None) != (self.height is None):
            raise ConfigError(f"synth: fields 'width' and 'height' must both be set or both be None, got "
                              f"{self.width!r} x {self.height!r}")
        if self.width is not None:
            ints.update(width=16, height=16)
        for name, lo in ints.items():
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ConfigError(f"synth: field {name!r} must be an integer >= {lo}, got {val!r}")
        max_side = 8192  # pixels per image side: past it the frames alone need gigabytes
        for name in ("width", "height"):
            if getattr(self, name) is not None and getattr(self, name) > max_side:
                raise ConfigError(f"synth: field {name!r} must be at most {max_side} pixels, got {getattr(self, name)!r}")
        nonneg = ("noise_rot_deg", "noise_transl_mm", "noise_betas", "object_noise_mm")
        for name in nonneg:
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise ConfigError(f"synth: field {name!r} must be a finite number >= 0, got {val!r}")
        for name in ("tau", "dome_radius", "fps", "max_mm_per_pixel"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ConfigError(f"synth: field {name!r} must be a finite number > 0, got {val!r}")
        if self.object not in OBJECT_NAMES:
            raise ConfigError(f"synth: field 'object' is {self.object!r}, expected one of {OBJECT_NAMES}")
        if self.scenario not in SCENARIOS:
            raise ConfigError(f"synth: field 'scenario' is {self.scenario!r}, expected one of {SCENARIOS}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"synth: field 'seed' must be a non-negative integer, got {self.seed!r}")


@dataclass
class _TrueHand:
    side: str
    evaluator: HandEvaluator
    betas: np.ndarray  # [10]
    offsets: np.ndarray  # [V]
    attributes: np.ndarray  # [V, 4] canonical position + nail weight


def _subject(side: str, betas: np.ndarray) -> _TrueHand:
    import torch

    from dytact_core.hands import load_hand_model

    ev = HandEvaluator(load_hand_model(side, "procedural", dtype=torch.float64))
    rest_v, rest_j = ev.rest(betas)
    offsets = detail_offsets(rest_v, rest_j, ev.faces, ev.weights, side)
    nails = nail_weights(rest_v, rest_j, ev.faces, ev.weights, side)
    return _TrueHand(side, ev, betas, offsets, np.concatenate([ev.v_template, nails[:, None]], axis=1))


def _noisy_rotations(aa: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Compose each axis-angle (T, J, 3) with a random rotation; half of the error is a constant bias.

    Each noise rotation has a uniformly random axis and a normal angle whose
    overall std is `sigma` (radians): sqrt(1/2) (bias + jitter).
    """
    T, J, _ = aa.shape

    def draw(n):
        axis = rng.normal(size=(n, J, 3))
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        return axis * rng.normal(0.0, sigma, size=(n, J, 1))

    noise = math.sqrt(0.5) * (draw(1) + draw(T))  # [T, J, 3]
    R = Rotation.from_rotvec(noise.reshape(-1, 3)) * Rotation.from_rotvec(aa.reshape(-1, 3))
    return R.as_rotvec().reshape(T, J, 3)


def _tracked(true: ManoSequence, cfg: SynthConfig, rng: np.random.Generator) -> ManoSequence:
    T = true.num_frames
    rot = np.concatenate([true.global_orient[:, None], true.hand_pose.reshape(T, 15, 3)], axis=1)
    noisy = _noisy_rotations(rot, math.radians(cfg.noise_rot_deg), rng)
    sig_t = cfg.noise_transl_mm * 1e-3
    transl = true.transl + math.sqrt(0.5) * (rng.normal(0, sig_t, (1, 3)) + rng.normal(0, sig_t, (T, 3)))
    betas = true.betas + rng.normal(0, cfg.noise_betas, (1, 10))
    return ManoSequence(true.side, noisy[:, 0].copy(), noisy[:, 1:].reshape(T, 45), betas, transl)


def _frame_rig(
    points: np.ndarray,  # [N, 3]
    hand_points: np.ndarray,  # [M, 3]
    cfg: SynthConfig,
) -> tuple[list[Camera], list[Camera], dict]:
    """Dome cameras whose field of view just holds the bounding sphere of `points` (N, 3).

    Without a configured size the square image size is the smallest multiple
    of 16 that keeps the pixel footprint at every `hand_points` (M, 3) within
    `cfg.max_mm_per_pixel` in every training view.
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(points - centre, axis=1).max()) * 1.03
    D = cfg.dome_radius
    if radius >= 0.9 * D:
        raise ConfigError(f"synth: field 'dome_radius' is {D} m, too close to a workspace of radius {radius:.3f} m")
    # The sphere's silhouette cone has half angle asin(r / D); fit it in the narrower image side.
    half = math.asin(radius / D)

    def rigs(width: int, height: int) -> tuple[list[Camera], list[Camera], float]:
        half_x = math.atan(math.tan(half) * max(1.0, width / height))
        fov_x = math.degrees(2 * half_x)
        kw = dict(radius=D, target=centre, width=width, height=height, fov_x_deg=fov_x, elevation_deg=(12.0, 62.0))
        train = dome_rig(cfg.views, prefix="cam", **kw)
        held = dome_rig(cfg.heldout_views, prefix="heldout", phase_deg=_GOLDEN_DEG / 2, **kw) \
            if cfg.heldout_views else []
        return train, held, fov_x

    if cfg.width is None:
        probe = 256
        worst = float(mm_per_pixel(rigs(probe, probe)[0], hand_points).max())
        size = int(math.ceil(probe * worst / cfg.max_mm_per_pixel / 16.0)) * 16
        width = height = size
    else:
        width, height = cfg.width, cfg.height
    train, held, fov_x = rigs(width, height)
    return train, held, {"target": centre.tolist(), "workspace_radius_m": radius, "fov_x_deg": fov_x}


def mm_per_pixel(cameras: list[Camera], points: np.ndarray) -> np.ndarray:
    """(C, N) footprint in mm of one pixel at world points (N, 3): depth / fx."""
    return np.stack([c.world_to_camera(points)[:, 2] / c.K[0, 0] * 1e3 for c in cameras])


def _render_views(cameras: list[Camera], hands: dict[str, np.ndarray], subjects: dict[str, _TrueHand],
                  shape: ObjectShape, pose: np.ndarray, supersample: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    R, t = pose[:3, :3], pose[:3, 3]
    meshes = [SceneMesh(np.einsum("vi,ji->vj", shape.vertices, R) + t, shape.faces, shape.vertices, albedo=shape.albedo,
                        normal=lambda a: np.einsum("pj,ij->pi", shape.normal(a), R), label=LABELS["object"])]
    for side, verts in hands.items():
        ev = subjects[side].evaluator
        meshes.append(SceneMesh(verts, ev.faces, subjects[side].attributes, albedo=skin_albedo,
                                vertex_normals=vertex_normals(verts, ev.faces), label=LABELS[side]))
    images, masks = [], []
    for cam in cameras:
        img, lab = render_scene(meshes, cam, supersample=supersample)
        images.append(img)
        masks.append(np.where(lab > 0, 255, 0).astype(np.uint8))
    return images, masks


@dataclass
class Scene:
    """Everything of a synthetic capture except the images and the tracker noise.

    Attributes
    ----------
    shape : the object; betas : (10,) true subject shape
    subjects : side -> true hand (model, detail offsets, texture attributes)
    motion : scenario motion (per-hand placement, closure, phases, object poses)
    true_mano : side -> true ManoSequence
    true_vertices : side -> (T, V, 3) true hand surface
    distance : side -> (T, V) exact distance to the object
    cameras, heldout : training and held-out rigs; rig : framing summary
    footprint : (C, T * hands) mm per pixel at the per-frame hand centroids
    """

    shape: ObjectShape
    betas: np.ndarray
    subjects: dict
    motion: object
    true_mano: dict[str, ManoSequence]
    true_vertices: dict[str, np.ndarray]
    distance: dict[str, np.ndarray]
    cameras: list[Camera]
    heldout: list[Camera]
    rig: dict
    footprint: np.ndarray


def plan_scene(config: SynthConfig, rng_subject: np.random.Generator) -> Scene:
    """Subject, motion, true hands, exact distances and cameras (no rendering)."""
    from dytact_core.synth.scenario import GraspPlanner, grasp_motion, hand_pose_from_closure, handover_motion
    from dytact_core.synth.scenario import rigid_to_mano

    cfg = config
    cfg.validate()
    shape = make_object(cfg.object)
    T = cfg.frames

    # -- subject and motion --------------------------------------------------
    betas = np.clip(rng_subject.normal(0.0, 0.8, 10), -1.6, 1.6)
    sides = ("right",) if cfg.scenario == "grasp" else ("right", "left")
    subjects = {s: _subject(s, betas) for s in sides}
    planners = {s: GraspPlanner(h.evaluator, betas, h.offsets, shape) for s, h in subjects.items()}
    motion = grasp_motion(planners["right"], shape, T) if cfg.scenario == "grasp" else \
        handover_motion(planners, shape, T)
    poses = motion.object_poses

    # -- true hands: MANO parameters, template + detail + soft tissue --------
    true_mano, true_verts, distance = {}, {}, {}
    for side in sides:
        track, planner, h = motion.hands[side], planners[side], subjects[side]
        J0 = planner.rest_joints[0]
        go_tr = [rigid_to_mano(track.R[t], track.b[t], J0) for t in range(T)]
        seq = ManoSequence(
            side=side,
            global_orient=np.array([g for g, _ in go_tr]),
            hand_pose=np.stack([hand_pose_from_closure(planner.frames, c) for c in track.closure]),
            betas=np.tile(betas, (T, 1)),
            transl=np.array([tr for _, tr in go_tr]),
        )
        true_mano[side] = seq
        true_verts[side] = true_hand_vertices(h, seq, shape, poses)
        distance[side] = np.stack([distance_to_object(true_verts[side][t], shape, poses[t]) for t in range(T)])

    # -- cameras framed on everything that moves -----------------------------
    obj_world = np.concatenate([np.einsum("vi,ji->vj", shape.vertices, p[:3, :3]) + p[:3, 3] for p in poses])
    everything = np.concatenate([obj_world] + [v.reshape(-1, 3) for v in true_verts.values()])
    hand_points = np.concatenate([v.mean(axis=1) for v in true_verts.values()])  # per-frame hand centroids
    cameras, heldout, rig = _frame_rig(everything, hand_points, cfg)
    return Scene(shape, betas, subjects, motion, true_mano, true_verts, distance, cameras, heldout, rig,
                 mm_per_pixel(cameras, hand_points))


def true_hand_vertices(hand: "_TrueHand", mano: ManoSequence, shape: ObjectShape, poses: np.ndarray) -> np.ndarray:
    """(T, V, 3) true hand surface: the model at `mano`, plus detail, pressed against the object.

    poses : (T, 4, 4) object-to-world.
    """
    verts, _ = hand.evaluator(mano.global_orient, mano.hand_pose, mano.betas, mano.transl)
    verts = apply_detail(verts, hand.evaluator.faces, hand.offsets)
    return np.stack([press_against(verts[t], shape, poses[t]) for t in range(len(poses))])


def generate_capture(config: SynthConfig = SynthConfig()) -> Capture:
    """Synthesize a capture with ground truth (see the module docstring).

    Returns
    -------
    Capture with cameras, T frames of images and masks, tracked (noisy) MANO
    per hand, a noisy object sample, and GroundTruth; `meta` holds the
    configuration, the scenario phases, the per-frame contact fractions and
    the pixel footprint at the hand.
    """
    cfg = config
    cfg.validate()
    seeds = np.random.SeedSequence(cfg.seed).spawn(3)
    rng_subject, rng_tracker, rng_points = (np.random.default_rng(s) for s in seeds)
    scene = plan_scene(cfg, rng_subject)
    shape, subjects, motion, poses = scene.shape, scene.subjects, scene.motion, scene.motion.object_poses
    true_mano, true_verts, distance = scene.true_mano, scene.true_vertices, scene.distance
    cameras, heldout, rig, footprint = scene.cameras, scene.heldout, scene.rig, scene.footprint
    sides, T = tuple(true_mano), cfg.frames

    # -- rendering ------------------------------------------------------------
    frames, held_images, held_masks = [], [], []
    for t in range(T):
        hands_t = {s: true_verts[s][t] for s in sides}
        images, masks = _render_views(cameras + heldout, hands_t, subjects, shape, poses[t], cfg.supersample)
        C = len(cameras)
        stamp = _STAMP0_NS + int(round(t * 1e9 / cfg.fps))
        frames.append(Frame(stamp_ns=stamp, images=images[:C], masks=masks[:C]))
        held_images.append(images[C:])
        held_masks.append(masks[C:])

    # -- tracked input and object initialization -----------------------------
    tracked = {s: _tracked(true_mano[s], cfg, rng_tracker) for s in sides}
    pts, _ = sample_surface(shape, cfg.object_points, rng_points)
    colors = np.floor(shape.albedo(pts) * 255 + 0.5).astype(np.uint8)
    p0 = poses[0]
    noise = rng_points.normal(0, cfg.object_noise_mm * 1e-3, pts.shape)
    obj_pts = np.einsum("vi,ji->vj", pts, p0[:3, :3]) + p0[:3, 3] + noise

    gt = GroundTruth(
        hand_vertices=true_verts,
        hand_faces={s: subjects[s].evaluator.faces for s in sides},
        object_vertices=shape.vertices.copy(),
        object_faces=shape.faces.copy(),
        object_poses=poses.copy(),
        distance=distance,
        mano=true_mano,
        heldout_cameras=heldout,
        heldout_images=held_images if heldout else [],
        heldout_masks=held_masks if heldout else None,
        tau=cfg.tau,
    )
    contact_fraction = {s: (distance[s] < cfg.tau).mean(axis=1).round(6).tolist() for s in sides}
    meta = {
        "generator": "dytact_core.synth",
        "config": dataclasses.asdict(cfg),
        "units": "metres, nanoseconds",
        "phases": motion.phases,
        "in_contact": {s: motion.hands[s].in_contact.tolist() for s in sides},
        "contact_fraction": contact_fraction,
        "mm_per_pixel_at_hand": {"max": round(float(footprint.max()), 4),
                                 "median": round(float(np.median(footprint)), 4)},
        "rig": {k: (np.round(v, 6).tolist() if isinstance(v, list) else round(v, 6)) for k, v in rig.items()},
        # GT distances are to the exact surface; the mesh is within this of it.
        "object": {"name": shape.name, "mesh_tolerance_m": shape.mesh_tolerance},
    }
    capture = Capture(cameras=cameras, frames=frames, hands=tracked, object_points=obj_pts, object_colors=colors,
                      gt=gt, meta=meta)
    capture.validate()
    return capture
