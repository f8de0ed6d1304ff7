"""Synthesize a capture with exact ground truth.

    from dytact_core.synth import SynthConfig, generate_capture
    capture = generate_capture(SynthConfig(object="mug", scenario="handover"))

Pipeline: draw a subject (true betas and per-vertex detail), plan the grasp
and the motion on the true geometry, pose the true hands (template + detail,
then soft tissue against the object), frame a camera dome on everything
that moves, render training and held-out views with the mesh renderer,
take exact distances for the ground truth, and make the tracked input by
adding tracker noise to the true MANO parameters.

The realism options (background, masks, ... see :class:`SynthConfig` and
dytact_core.synth.realism) change only what a fit sees; they are all off
by default, and a capture with them off is the same, byte for byte, as
one made before they existed.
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
from dytact_core.synth import realism
from dytact_core.synth.mesh_render import SceneMesh, render_background, render_scene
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
BACKGROUNDS = ("black", "texture")
TRACKER_MODELS = ("bias_jitter", "drift")
OBJECT_TEXTURES = ("checker", "plain")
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

    Realism options (the inputs only; the ground truth stays exact; all off by default):

    background : "black" (a flat black scene) or "texture": a static, cluttered,
        textured scene behind the workspace in the training views, drawn from the
        seed, different per camera and the same in every frame (held-out views stay black)
    background_plate : also store each training camera's empty scene in
        Capture.backgrounds (with the same camera processing, its own noise draw)
    masks : False: no masks (Frame.masks is None)
    mask_error_px : N > 0: each training mask of each frame and camera is eroded or
        dilated (equal chance) by a whole number of pixels drawn from 1..N
    mask_holes, mask_blobs : per training mask, discs of background punched inside the
        foreground and discs of spurious foreground added near it (radius 1 to
        min(H, W) / 32 px, at least 2)
    read_noise : std of Gaussian read noise, in 1/255 units
    jpeg_quality : 0 (off) or 1..100: training images JPEG-compressed at that quality
    exposure_jitter, white_balance_jitter : x: a per-camera gain in [1 - x, 1 + x], and
        per-camera per-channel gains in [1 - x, 1 + x] (training images and plates)
    calib_rot_deg, calib_transl_mm : calibration error: the images are rendered with the
        true cameras, but each of the capture's cameras turns about its centre by a random
        rotation (angle std calib_rot_deg) and moves by a random shift (length std
        calib_transl_mm); held-out cameras stay exact
    tracker_model : "bias_jitter" (half constant bias, half white jitter per frame) or
        "drift": the same std per parameter, as smooth noise over `tracker_drift_frames`
        (the std of its Gaussian correlation, frames)
    tracker_drop_frames : fraction of frames (never the first) where the tracker lost the
        hand and repeats the previous frame's parameters
    tracker_swap_frames : fraction of adjacent frame pairs whose tracked parameters come
        out swapped (disjoint pairs)
    object_texture : "checker" or "plain" (one matte colour, +-2% variation); this changes
        the scene, so the held-out images show the plain object too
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
    background: str = "black"
    background_plate: bool = False
    masks: bool = True
    mask_error_px: int = 0
    mask_holes: int = 0
    mask_blobs: int = 0
    read_noise: float = 0.0
    jpeg_quality: int = 0
    exposure_jitter: float = 0.0
    white_balance_jitter: float = 0.0
    calib_rot_deg: float = 0.0
    calib_transl_mm: float = 0.0
    tracker_model: str = "bias_jitter"
    tracker_drift_frames: float = 6.0
    tracker_drop_frames: float = 0.0
    tracker_swap_frames: float = 0.0
    object_texture: str = "checker"

    @classmethod
    def preset(cls, name: str, **fields) -> "SynthConfig":
        """A config with the realism options of REALISM[name], then `fields` on top."""
        if name not in REALISM:
            raise ConfigError(f"synth: field 'realism' is {name!r}, expected one of {tuple(REALISM)}")
        return cls(**{**REALISM[name], **fields})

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
        from dytact_core.synth.scenario import PHASES, split_frames

        names, weights = PHASES[self.scenario]
        split_frames(self.frames, weights, names)  # refuses fewer frames than phases, before any work
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"synth: field 'seed' must be a non-negative integer, got {self.seed!r}")
        self._validate_realism()

    def _validate_realism(self) -> None:
        """The realism options: ConfigError naming the first bad field and its value."""
        if self.background not in BACKGROUNDS:
            raise ConfigError(f"synth: field 'background' is {self.background!r}, expected one of {BACKGROUNDS}")
        for name in ("background_plate", "masks"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigError(f"synth: field {name!r} must be true or false, got {getattr(self, name)!r}")
        for name in ("mask_error_px", "mask_holes", "mask_blobs"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 0:
                raise ConfigError(f"synth: field {name!r} must be an integer >= 0, got {val!r}")
        q = self.jpeg_quality
        if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not 0 <= q <= 100:
            raise ConfigError(f"synth: field 'jpeg_quality' must be an integer in 0..100 (0 = off), got {q!r}")
        checks = [(("read_noise", "calib_rot_deg", "calib_transl_mm"), lambda v: v >= 0, ">= 0"),
                  (("exposure_jitter", "white_balance_jitter"), lambda v: 0 <= v < 1, "in [0, 1)"),
                  (("tracker_drop_frames", "tracker_swap_frames"), lambda v: 0 <= v <= 1, "in [0, 1]"),
                  (("tracker_drift_frames",), lambda v: v > 0, "> 0")]
        for names, ok, expected in checks:
            for name in names:
                val = getattr(self, name)
                if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) \
                        or not ok(val):
                    raise ConfigError(f"synth: field {name!r} must be a finite number {expected}, got {val!r}")
        if self.tracker_model not in TRACKER_MODELS:
            raise ConfigError(f"synth: field 'tracker_model' is {self.tracker_model!r}, expected one of "
                              f"{TRACKER_MODELS}")
        if self.object_texture not in OBJECT_TEXTURES:
            raise ConfigError(f"synth: field 'object_texture' is {self.object_texture!r}, expected one of "
                              f"{OBJECT_TEXTURES}")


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


def _drifting(true: ManoSequence, cfg: SynthConfig, rng: np.random.Generator) -> ManoSequence:
    """The tracker as smooth drift: per parameter the same std as :func:`_tracked`, slowly varying.

    Each joint's rotation error is a rotation vector whose three components are
    smooth noise of std sigma / sqrt(3) (an RMS angle of sigma, as in bias_jitter),
    the translation error is smooth noise of std sigma_t per axis, and the shape
    error is constant.
    """
    T = true.num_frames
    rot = np.concatenate([true.global_orient[:, None], true.hand_pose.reshape(T, 15, 3)], axis=1)
    corr = cfg.tracker_drift_frames
    err = realism.smooth_noise(T, (16, 3), corr, rng) * math.radians(cfg.noise_rot_deg) / math.sqrt(3.0)
    R = Rotation.from_rotvec(err.reshape(-1, 3)) * Rotation.from_rotvec(rot.reshape(-1, 3))
    noisy = R.as_rotvec().reshape(T, 16, 3)
    transl = true.transl + realism.smooth_noise(T, (3,), corr, rng) * cfg.noise_transl_mm * 1e-3
    betas = true.betas + rng.normal(0, cfg.noise_betas, (1, 10))
    return ManoSequence(true.side, noisy[:, 0].copy(), noisy[:, 1:].reshape(T, 45), betas, transl)


def _lost_and_swapped(seq: ManoSequence, cfg: SynthConfig, rng: np.random.Generator) -> ManoSequence:
    """Tracker failures on top of its noise: dropped frames repeat the previous frame, then
    adjacent pairs swap."""
    if not (cfg.tracker_drop_frames or cfg.tracker_swap_frames):
        return seq
    T = seq.num_frames
    order = np.arange(T)
    for t in realism.lost_frames(T, cfg.tracker_drop_frames, rng):
        order[t] = order[t - 1]
    for t in realism.swapped_pairs(T, cfg.tracker_swap_frames, rng):
        order[[t, t + 1]] = order[[t + 1, t]]
    return seq.subset(order)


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
                  shape: ObjectShape, pose: np.ndarray, supersample: int,
                  backgrounds: list[np.ndarray | None] | None = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Images and 0 / 255 masks of every camera; `backgrounds` (one per camera, None = black) are
    (s H, s W, 3) float images at the supersampled size."""
    R, t = pose[:3, :3], pose[:3, 3]
    meshes = [SceneMesh(np.einsum("vi,ji->vj", shape.vertices, R) + t, shape.faces, shape.vertices, albedo=shape.albedo,
                        normal=lambda a: np.einsum("pj,ij->pi", shape.normal(a), R), label=LABELS["object"])]
    for side, verts in hands.items():
        ev = subjects[side].evaluator
        meshes.append(SceneMesh(verts, ev.faces, subjects[side].attributes, albedo=skin_albedo,
                                vertex_normals=vertex_normals(verts, ev.faces), label=LABELS[side]))
    images, masks = [], []
    for i, cam in enumerate(cameras):
        bg = backgrounds[i] if backgrounds is not None else None
        img, lab = render_scene(meshes, cam, supersample=supersample) if bg is None else \
            render_scene(meshes, cam, supersample=supersample, background=bg)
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
    # spawn(4)[:3] are spawn(3): the subject, tracker and object streams are those of captures made
    # before the realism options; the 4th child feeds the options, one stream each.
    seeds = np.random.SeedSequence(cfg.seed).spawn(4)
    rng_subject, rng_tracker, rng_points = (np.random.default_rng(s) for s in seeds[:3])
    streams = realism.streams(seeds[3])
    scene = plan_scene(cfg, rng_subject)
    shape, subjects, motion, poses = scene.shape, scene.subjects, scene.motion, scene.motion.object_poses
    true_mano, true_verts, distance = scene.true_mano, scene.true_vertices, scene.distance
    cameras, heldout, rig, footprint = scene.cameras, scene.heldout, scene.rig, scene.footprint
    sides, T = tuple(true_mano), cfg.frames
    if cfg.object_texture == "plain":
        shape = dataclasses.replace(shape, _albedo=realism.plain_albedo(shape.name))

    # -- rendering ------------------------------------------------------------
    scenery = _backgrounds(cfg, cameras, shape, streams["background"])
    frames, held_images, held_masks = [], [], []
    for t in range(T):
        hands_t = {s: true_verts[s][t] for s in sides}
        images, masks = _render_views(cameras + heldout, hands_t, subjects, shape, poses[t], cfg.supersample,
                                      None if scenery is None else scenery + [None] * len(heldout))
        C = len(cameras)
        stamp = _STAMP0_NS + int(round(t * 1e9 / cfg.fps))
        frames.append(Frame(stamp_ns=stamp, images=images[:C], masks=_training_masks(cfg, masks[:C], streams)))
        held_images.append(images[C:])
        held_masks.append(masks[C:])
    plates = None
    if cfg.background_plate:
        plates = [render_background(bg, cfg.supersample) for bg in scenery] if scenery is not None else \
            [np.zeros((c.height, c.width, 3), np.uint8) for c in cameras]
    _camera_response(cfg, frames, plates, streams)
    seen_cameras = cameras
    if cfg.calib_rot_deg or cfg.calib_transl_mm:
        seen_cameras = realism.miscalibrated(cameras, cfg.calib_rot_deg, cfg.calib_transl_mm, streams["calibration"])

    # -- tracked input and object initialization -----------------------------
    track = _tracked if cfg.tracker_model == "bias_jitter" else _drifting
    tracked = {s: _lost_and_swapped(track(true_mano[s], cfg, rng_tracker), cfg, streams["tracker_events"])
               for s in sides}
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
        "config": _config_record(cfg),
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
    capture = Capture(cameras=seen_cameras, frames=frames, hands=tracked, object_points=obj_pts, object_colors=colors,
                      gt=gt, backgrounds=plates, meta=meta)
    capture.validate()
    return capture


# The realism options, all off at their defaults.
REALISM_FIELDS = ("background", "background_plate", "masks", "mask_error_px", "mask_holes", "mask_blobs",
                  "read_noise", "jpeg_quality", "exposure_jitter", "white_balance_jitter", "calib_rot_deg",
                  "calib_transl_mm", "tracker_model", "tracker_drift_frames", "tracker_drop_frames",
                  "tracker_swap_frames", "object_texture")

# Named rungs: SynthConfig.preset(name) and `dytact synth --realism NAME`. "rig" combines the ways a
# real rig differs (masks up to 3 px off, a cluttered background, camera noise and JPEG, per-camera
# exposure and white balance, calibration error, a drifting tracker).
REALISM: dict[str, dict] = {
    "clean": {},
    "rig": dict(background="texture", mask_error_px=3, read_noise=3.0, jpeg_quality=85, exposure_jitter=0.15,
                white_balance_jitter=0.15, calib_rot_deg=0.1, calib_transl_mm=0.5, tracker_model="drift"),
}


def _config_record(cfg: SynthConfig) -> dict:
    """The configuration for `meta`: realism options only where they are on, so that a clean
    capture records what it recorded before they existed (and SynthConfig(**record) == cfg)."""
    record = dataclasses.asdict(cfg)
    defaults = SynthConfig()
    for name in REALISM_FIELDS:
        if record[name] == getattr(defaults, name):
            del record[name]
    return record


def _backgrounds(cfg: SynthConfig, cameras: list[Camera], shape: ObjectShape,
                 rng: np.random.Generator) -> list[np.ndarray] | None:
    """Per training camera, its static scene at the supersampled size (s H, s W, 3); None when black."""
    if cfg.background == "black":
        return None
    palette = realism.background_palette(shape.albedo(shape.vertices), rng)
    s = cfg.supersample
    return [realism.background_texture(c.height * s, c.width * s, palette, rng) for c in cameras]


def _training_masks(cfg: SynthConfig, masks: list[np.ndarray],
                    streams: dict[str, np.random.Generator]) -> list[np.ndarray] | None:
    """The training masks a fit gets: none, exact, or with segmentation errors (one draw per mask)."""
    if not cfg.masks:
        return None
    if not (cfg.mask_error_px or cfg.mask_holes or cfg.mask_blobs):
        return masks
    return [realism.segmentation_errors(m, cfg.mask_error_px, cfg.mask_holes, cfg.mask_blobs, streams["masks"])
            for m in masks]


def _camera_response(cfg: SynthConfig, frames: list[Frame], plates: list[np.ndarray] | None,
                     streams: dict[str, np.random.Generator]) -> None:
    """Apply each training camera's gains, read noise and JPEG to its images and plate, in place
    (frames in order, then the plates, each with its own noise draw)."""
    if not (cfg.read_noise or cfg.jpeg_quality or cfg.exposure_jitter or cfg.white_balance_jitter):
        return
    C = len(frames[0].images)
    gains = realism.camera_gains(C, cfg.exposure_jitter, cfg.white_balance_jitter, streams["exposure"],
                                 streams["white_balance"])
    rng = streams["read_noise"]
    for fr in frames:
        fr.images = [realism.camera_response(img, gains[c], cfg.read_noise, cfg.jpeg_quality, rng)
                     for c, img in enumerate(fr.images)]
    if plates is not None:
        plates[:] = [realism.camera_response(p, gains[c], cfg.read_noise, cfg.jpeg_quality, rng)
                     for c, p in enumerate(plates)]
