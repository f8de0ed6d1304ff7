"""Grasp planning and motion of the synthetic scenarios.

A hand's world placement is a rigid map x -> R x + b applied to its posed
rest geometry; in MANO parameters that is global_orient = log(R) and
transl = b - J0 + R J0, because MANO's global rotation pivots about the
wrist joint J0(beta).

Grasps are found on the true geometry (template plus detail): the open hand
slides along the approach direction until its skin first presses
`palm_squeeze` into the object, then every finger closes (flexion about its
anatomical axes, within the joint limits) until its own skin first presses
`finger_squeeze` into the object, found by a scan and a bisection. The soft
tissue model then flattens the pressed skin onto the surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dytact_core.errors import ConfigError
from dytact_core.synth.true_hand import CHAINS, HandEvaluator, apply_detail, hand_frame

# Flexion (radians) at closure 1 per chain position (proximal, middle, distal),
# inside the joint limits of dytact_core.hands.limits.
_FINGER_CLOSE = np.array([1.35, 1.6, 1.1])
_THUMB_CLOSE = np.array([0.35, 0.9, 1.3])
# Thumb CMC abduction towards the palm at closure 1 (opposition).
_THUMB_OPPOSE = 0.5
OPEN_CLOSURE = 0.12


def rigid_to_mano(R: np.ndarray, b: np.ndarray, J0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World map x -> R x + b to (global_orient (3,), transl (3,))."""
    return Rotation.from_matrix(R).as_rotvec(), b - J0 + R @ J0


def hand_pose_from_closure(frames: np.ndarray, closure: np.ndarray) -> np.ndarray:
    """(45,) axis-angle hand pose from per-chain closure (5,) in [0, 1].

    frames : (16, 3, 3) anatomical joint frames (columns flexion, palm normal, bone).
    """
    local = np.zeros((15, 3))
    for c, chain in enumerate(CHAINS):
        close = _THUMB_CLOSE if c == 4 else _FINGER_CLOSE
        for pos, joint in enumerate(chain):
            local[joint - 1, 0] = closure[c] * close[pos]
        if c == 4:
            local[chain[0] - 1, 1] = closure[c] * _THUMB_OPPOSE
    return np.einsum("jab,jb->ja", frames[1:], local).reshape(45)


@dataclass(frozen=True)
class Grasp:
    """A planned grasp of one hand on the object at `object_pose`.

    Attributes
    ----------
    R, b : world placement of the hand (x -> R x + b)
    open_closure, closure : (5,) per-chain closure before and at the grasp
    object_pose : (4, 4) object-to-world the grasp was planned at
    """

    R: np.ndarray
    b: np.ndarray
    open_closure: np.ndarray
    closure: np.ndarray
    object_pose: np.ndarray


class GraspPlanner:
    """Plans grasps of one true hand (model + betas + detail offsets) on one shape."""

    def __init__(self, hand: HandEvaluator, betas: np.ndarray, offsets: np.ndarray, shape,
                 palm_squeeze: float = 0.0015, finger_squeeze: float = 0.0025,
                 thenar_squeeze: float = 0.0035) -> None:
        from dytact_core.hands import joint_frames

        self.hand, self.betas, self.offsets, self.shape = hand, betas, offsets, shape
        self.palm_squeeze, self.finger_squeeze = palm_squeeze, finger_squeeze
        _, self.rest_joints = hand.rest(betas)
        self.frames = joint_frames(self.rest_joints, hand.side)
        self.canon = hand_frame(self.rest_joints, hand.side)
        dominant = np.argmax(hand.weights, axis=1)
        # A finger stops when its own skin presses the object by finger_squeeze.
        # The thumb's CMC region is the thenar eminence, part of the palm and
        # already pressed by the palm placement: it only stops the thumb when it
        # would sink deeper than thenar_squeeze; otherwise the two distal
        # segments decide.
        self.thenar_squeeze = thenar_squeeze
        self.chain_vertices = [np.isin(dominant, chain) for chain in CHAINS[:4]]
        self.chain_vertices.append(np.isin(dominant, CHAINS[4][1:]))
        self.thenar_vertices = dominant == CHAINS[4][0]

    def true_vertices(self, R: np.ndarray, b: np.ndarray, closures: np.ndarray) -> np.ndarray:
        """(B, V, 3) true hand (template + detail, no soft tissue) for closures (B, 5)."""
        closures = np.atleast_2d(closures)
        go, tr = rigid_to_mano(R, b, self.rest_joints[0])
        poses = np.stack([hand_pose_from_closure(self.frames, c) for c in closures])
        B = len(closures)
        verts, _ = self.hand(np.tile(go, (B, 1)), poses, np.tile(self.betas, (B, 1)), np.tile(tr, (B, 1)))
        return apply_detail(verts, self.hand.faces, self.offsets)

    def _sdf(self, verts: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
        R, t = object_pose[:3, :3], object_pose[:3, 3]
        local = np.einsum("vi,ij->vj", verts.reshape(-1, 3) - t, R)
        return self.shape.signed_distance(local)[0].reshape(verts.shape[:-1])

    def orientation(self, approach: np.ndarray, forward: np.ndarray) -> np.ndarray:
        """R mapping the canonical palm normal to `approach` and fingers as close to `forward` as possible."""
        a = approach / np.linalg.norm(approach)
        f = forward - a * (forward @ a)
        if np.linalg.norm(f) < 1e-6:
            raise ConfigError(f"grasp: finger direction {forward.tolist()} is parallel to approach {a.tolist()}")
        f /= np.linalg.norm(f)
        canon = np.stack([self.canon.forward, self.canon.palmar, np.cross(self.canon.forward, self.canon.palmar)], 1)
        world = np.stack([f, a, np.cross(f, a)], 1)
        return world @ canon.T

    def plan(self, object_pose: np.ndarray, approach: np.ndarray, forward: np.ndarray) -> Grasp:
        """Grasp the object at `object_pose` (4, 4) coming along `approach` (3,) (world, hand -> object).

        The palm centre heads for the object centre; `forward` (3,) orients the fingers.
        """
        approach = np.asarray(approach, dtype=np.float64)
        approach = approach / np.linalg.norm(approach)
        R = self.orientation(approach, np.asarray(forward, dtype=np.float64))
        # Palm centre: the middle of the four MCP joints, on the palm surface.
        mcp = self.rest_joints[[1, 4, 7, 10]].mean(axis=0)
        palm_centre = 0.5 * (mcp + self.rest_joints[0])
        b0 = object_pose[:3, 3] - R @ palm_centre
        open_c = np.full(5, OPEN_CLOSURE)

        # Moving the hand rigidly translates its true surface, so one evaluation serves the whole search.
        verts0 = self.true_vertices(R, b0, open_c)[0]

        def palm_gap(lam: np.ndarray) -> np.ndarray:
            verts = verts0[None] - lam[:, None, None] * approach
            return self._sdf(verts, object_pose).min(axis=1) + self.palm_squeeze

        # Scan inwards from far away for the first press, then bisect the bracket.
        lams = np.linspace(0.25, -0.05, 151)
        gaps = palm_gap(lams)
        if gaps[0] <= 0:
            raise ConfigError("grasp: the hand starts inside the object; object too large for the scene")
        hit = np.nonzero(gaps <= 0)[0]
        if not len(hit):
            raise ConfigError("grasp: the open hand never touches the object along the approach")
        hi, lo = lams[hit[0] - 1], lams[hit[0]]  # gap(hi) > 0 >= gap(lo)
        for _ in range(40):
            mid = 0.5 * (hi + lo)
            if palm_gap(np.array([mid]))[0] > 0:
                hi = mid
            else:
                lo = mid
        b = b0 - lo * approach
        closure = self._close_fingers(R, b, open_c, object_pose)
        return Grasp(R=R, b=b, open_closure=open_c, closure=closure, object_pose=object_pose.copy())

    def _close_fingers(self, R: np.ndarray, b: np.ndarray, open_c: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
        def gaps(closures: np.ndarray) -> np.ndarray:  # (B, 5) -> (B, 5) per-chain min sdf + squeeze
            sdf = self._sdf(self.true_vertices(R, b, closures), object_pose)
            gap = np.stack([sdf[:, m].min(axis=1) for m in self.chain_vertices], 1) + self.finger_squeeze
            gap[:, 4] = np.minimum(gap[:, 4], sdf[:, self.thenar_vertices].min(axis=1) + self.thenar_squeeze)
            return gap

        grid = np.linspace(open_c[0], 1.0, 45)
        g = gaps(np.repeat(grid[:, None], 5, axis=1))  # [45, 5]
        closure = np.empty(5)
        lo_s, hi_s = np.empty(5), np.empty(5)
        bisect = np.zeros(5, dtype=bool)
        for c in range(5):
            hit = np.nonzero(g[:, c] <= 0)[0]
            if not len(hit):
                # This finger misses the object: curl it loosely, it stays clear.
                closure[c] = 0.6
            elif hit[0] == 0:
                closure[c] = grid[0]
            else:
                lo_s[c], hi_s[c] = grid[hit[0] - 1], grid[hit[0]]
                bisect[c] = True
        if bisect.any():
            for _ in range(30):
                mid = np.where(bisect, 0.5 * (lo_s + hi_s), closure)
                gm = gaps(mid[None])[0]
                lo_s = np.where(bisect & (gm > 0), mid, lo_s)
                hi_s = np.where(bisect & (gm <= 0), mid, hi_s)
            closure[bisect] = hi_s[bisect]
        return closure


# ---------------------------------------------------------------------------
# Motion
# ---------------------------------------------------------------------------
@dataclass
class HandTrack:
    """Per-frame placement and closure of one hand (T frames)."""

    R: np.ndarray  # [T, 3, 3]
    b: np.ndarray  # [T, 3]
    closure: np.ndarray  # [T, 5]
    in_contact: np.ndarray  # [T] bool: the scenario means this hand to touch the object


@dataclass
class Motion:
    """A scenario over T frames: hand tracks by side, object-to-world poses and phase names."""

    hands: dict[str, HandTrack]
    object_poses: np.ndarray  # [T, 4, 4]
    phases: list[str]


# Each scenario's phases and their shares of the frames; a capture needs a frame per phase.
PHASES = {
    "grasp": (("approach", "close", "hold", "release", "retreat"), (4, 3, 5, 2, 2)),
    "handover": (("right approach", "right close", "carry", "left approach", "left close", "right release",
                  "finish"), (3, 2, 3, 2, 2, 2, 2)),
}


def split_frames(total: int, weights: list[float], names: list[str]) -> list[int]:
    """Distribute `total` frames over phases in proportion to `weights`, at least one each."""
    if total < len(weights):
        raise ConfigError(f"synth: field 'frames' is {total}; the scenario needs at least {len(weights)} "
                          f"({', '.join(names)})")
    w = np.asarray(weights, dtype=np.float64)
    raw = 1 + (total - len(w)) * w / w.sum()
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: total - counts.sum()]:
        counts[i] += 1
    return [int(c) for c in counts]


def smoothstep(x: np.ndarray | float) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def rigid_about(centre: np.ndarray, rotation: np.ndarray, lift: np.ndarray) -> np.ndarray:
    """(4, 4) rotation about `centre` followed by translation `lift`."""
    M = np.eye(4)
    M[:3, :3] = rotation
    M[:3, 3] = centre - rotation @ centre + lift
    return M


def apply_rigid(M: np.ndarray, R: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Compose a world rigid motion M (4, 4) after a hand placement (R, b)."""
    return M[:3, :3] @ R, M[:3, :3] @ b + M[:3, 3]


APPROACH_DIST = 0.09
RETREAT_DIST = 0.09
# The closest an approaching or retreating hand comes before or after touching: well
# beyond tau, so frames meant to be apart have exactly zero contact at any frame rate.
CLEARANCE = 0.02


def _yaw_tilt(yaw: float, tilt: float, tilt_axis: np.ndarray) -> np.ndarray:
    return (Rotation.from_rotvec([0.0, 0.0, yaw]) * Rotation.from_rotvec(tilt * tilt_axis)).as_matrix()


def table_pose(shape) -> np.ndarray:
    """(4, 4) the object standing on the table z = 0, centred above the origin."""
    pose = np.eye(4)
    pose[2, 3] = shape.half_height
    return pose


# Top grasp: the palm comes down from above and slightly behind (-y), fingers
# point forward (+y) and curl over the front of the object.
_TOP_APPROACH = np.array([0.0, 0.35, -1.0])
_TOP_FORWARD = np.array([0.0, 1.0, 0.0])
# Receiving hand of the handover: palm up from below, fingers along +x.
_CUP_APPROACH = np.array([0.0, 0.15, 1.0])
_CUP_FORWARD = np.array([1.0, 0.0, 0.0])
_WAIT_OFFSET = np.array([0.0, 0.12, 0.0])


def _open_to(g: Grasp, f: float) -> np.ndarray:
    return g.open_closure + (g.closure - g.open_closure) * f


def grasp_motion(planner: GraspPlanner, shape, T: int) -> Motion:
    """Single right hand: approach, close, lift and rotate, put down, release, retreat."""
    names, weights = PHASES["grasp"]
    n_app, n_close, n_hold, n_rel, n_ret = split_frames(T, list(weights), list(names))
    rest = table_pose(shape)
    g = planner.plan(rest, _TOP_APPROACH, _TOP_FORWARD)
    a = _TOP_APPROACH / np.linalg.norm(_TOP_APPROACH)
    centre = rest[:3, 3]
    tilt_axis = np.cross(a, [0.0, 0.0, 1.0])
    tilt_axis /= np.linalg.norm(tilt_axis)
    frames: list[tuple] = []

    def add(R, b, c, obj, touching, phase):
        frames.append((R, b, c, obj, touching, phase))

    for lam in np.linspace(APPROACH_DIST, CLEARANCE, n_app):
        add(g.R, g.b - lam * a, g.open_closure, rest, False, "approach")
    for j in range(n_close):
        add(g.R, g.b, _open_to(g, (j + 1) / n_close), rest, True, "close")
    M = np.eye(4)
    for k in range(n_hold):
        tau = (k + 1) / n_hold
        rot = _yaw_tilt(np.deg2rad(60.0) * smoothstep(tau), np.deg2rad(25.0) * np.sin(np.pi * tau), tilt_axis)
        M = rigid_about(centre, rot, np.array([0.0, 0.0, 0.06 * np.sin(np.pi * tau)]))
        R, b = apply_rigid(M, g.R, g.b)
        add(R, b, g.closure, M @ rest, True, "hold")
    R_end, b_end = apply_rigid(M, g.R, g.b)
    for r in range(n_rel):
        add(R_end, b_end, _open_to(g, 1 - (r + 1) / n_rel), M @ rest, True, "release")
    a_end = M[:3, :3] @ a
    for lam in np.linspace(CLEARANCE, RETREAT_DIST, n_ret):
        add(R_end, b_end - lam * a_end, g.open_closure, M @ rest, False, "retreat")
    R, b, c, obj, touching, phase = zip(*frames)
    track = HandTrack(np.array(R), np.array(b), np.array(c), np.array(touching))
    return Motion(hands={"right": track}, object_poses=np.array(obj), phases=list(phase))


def handover_motion(planners: dict[str, GraspPlanner], shape, T: int) -> Motion:
    """Right hand picks the object up and lifts it; the left hand takes it from below and lowers it."""
    names, weights = PHASES["handover"]
    counts = split_frames(T, list(weights), list(names))
    rest = table_pose(shape)
    gR = planners["right"].plan(rest, _TOP_APPROACH, _TOP_FORWARD)
    aR = _TOP_APPROACH / np.linalg.norm(_TOP_APPROACH)
    aL = _CUP_APPROACH / np.linalg.norm(_CUP_APPROACH)
    centre = rest[:3, 3]
    lift = np.array([0.0, 0.0, 0.11])
    M_carry = rigid_about(centre, _yaw_tilt(np.deg2rad(30.0), 0.0, aR), lift)
    held = M_carry @ rest
    gL = planners["left"].plan(held, _CUP_APPROACH, _CUP_FORWARD)
    R_R, b_R = apply_rigid(M_carry, gR.R, gR.b)
    aR_held = M_carry[:3, :3] @ aR
    frames: list[dict] = []

    def add(phase, right, left, obj, touch_r, touch_l):
        frames.append(dict(phase=phase, right=right, left=left, obj=obj, touch=(touch_r, touch_l)))

    # The receiving hand waits below and beside the handover point, clear of the object on the table.
    wait = APPROACH_DIST * aL - _WAIT_OFFSET
    left_far = (gL.R, gL.b - wait, gL.open_closure)
    n = dict(zip(names, counts))
    for lam in np.linspace(APPROACH_DIST, CLEARANCE, n["right approach"]):
        add("right approach", (gR.R, gR.b - lam * aR, gR.open_closure), left_far, rest, False, False)
    for j in range(n["right close"]):
        add("right close", (gR.R, gR.b, _open_to(gR, (j + 1) / n["right close"])), left_far, rest, True, False)
    for k in range(n["carry"]):
        tau = smoothstep((k + 1) / n["carry"])
        rot = _yaw_tilt(np.deg2rad(30.0) * tau, 0.0, aR)
        M = rigid_about(centre, rot, lift * tau)
        R, b = apply_rigid(M, gR.R, gR.b)
        add("carry", (R, b, gR.closure), left_far, M @ rest, True, False)
    for f in np.linspace(0.75, CLEARANCE / np.linalg.norm(wait), n["left approach"]):
        add("left approach", (R_R, b_R, gR.closure), (gL.R, gL.b - f * wait, gL.open_closure), held, True, False)
    for j in range(n["left close"]):
        add("left close", (R_R, b_R, gR.closure), (gL.R, gL.b, _open_to(gL, (j + 1) / n["left close"])),
            held, True, True)
    for r in range(n["right release"]):
        add("right release", (R_R, b_R, _open_to(gR, 1 - (r + 1) / n["right release"])),
            (gL.R, gL.b, gL.closure), held, True, True)
    centre_h = held[:3, 3]
    for q in range(n["finish"]):
        tau = smoothstep((q + 1) / n["finish"])
        M = rigid_about(centre_h, _yaw_tilt(np.deg2rad(-40.0) * tau, 0.0, aL), np.array([0.0, 0.0, -0.05]) * tau)
        lam = CLEARANCE + (RETREAT_DIST - CLEARANCE) * q / max(n["finish"] - 1, 1)
        RL, bL = apply_rigid(M, gL.R, gL.b)
        add("finish", (R_R, b_R - lam * aR_held, gR.open_closure), (RL, bL, gL.closure), M @ held, False, True)

    hands = {}
    for s, side in enumerate(("right", "left")):
        hands[side] = HandTrack(
            R=np.array([f[side][0] for f in frames]),
            b=np.array([f[side][1] for f in frames]),
            closure=np.array([f[side][2] for f in frames]),
            in_contact=np.array([f["touch"][s] for f in frames]),
        )
    return Motion(hands=hands, object_poses=np.array([f["obj"] for f in frames]), phases=[f["phase"] for f in frames])
