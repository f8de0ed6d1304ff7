"""The built-in procedural hand: a MANO-compatible model built from scratch.

Axes (right hand, rest pose, metres)
------------------------------------
* origin: the wrist joint (joint 0);
* +x: from the wrist towards the middle fingertip (fingers point along +x);
* +y: out of the back of the hand (the palm faces -y);
* +z: towards the little finger (the thumb is on the -z side).
The left hand is the exact mirror image through the plane x = 0, as in MANO:
x is negated, the face winding is flipped so normals stay outward, and
axis-angle poses mirror as (a_x, -a_y, -a_z).

Construction
------------
The surface is a single genus-0 triangle mesh built from rings of vertices:
a palm tube from the (closed) wrist to the knuckles, with the thumb tube
branching off its radial side and the four finger tubes branching off its
distal end; chords across the palm close each branch loop, and the tubes end
in hemispherical caps. Only the topology comes from the rings: the vertices
are then projected onto the zero level set of a smooth union of tapered
capsules (phalanges, thenar, knuckles) and a rounded palm box, with a few
rounds of tangential smoothing to even out the triangles. The result is
closed, manifold and deterministic (no randomness anywhere).

Model data
----------
* skinning weights: each vertex is parametrised along its finger's bone
  chain, weights switch joint with a smoothstep centred on each joint, and a
  few rounds of mesh smoothing blend them further. Rows sum to one.
* J_regressor: for each joint, non-negative weights on the surface vertices
  around it (rows sum to one), fitted so that the regressed rest joints land
  on the designed joint centres.
* shapedirs: ten analytic directions, each a per-bone affine displacement
  blended by the skinning weights (one unit of beta is one "standard
  deviation" of the listed change):
  0 overall size (+4 %), 1 finger length (+5 %), 2 finger thickness (+8 %),
  3 palm width (+6 %), 4 palm length (+5 %), 5 thumb length (+6 %),
  6 palm thickness (+10 %), 7 finger spread (about 2.3 degrees per 2 cm from
  the middle finger), 8 fingertip size (+10 %), 9 thumb thickness (+8 %).
* posedirs: MANO's layout [V, 3, 135]. One smooth corrective per joint
  against the volume loss of linear blend skinning: vertices in the joint's
  blend zone (weight product w_joint w_parent) move along their rest normal
  by 0.25 r (1 - cos angle), r the joint's radius. 1 - cos angle is
  -trace(R - I) / 2, which is linear in the pose feature, as MANO requires.
* hands_components / hands_mean: a PCA basis and mean of a fixed set of
  plausible poses (finger curl synergies within the joint limits), so the PCA
  pose option and the "mean hand" behave as with MANO.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy.optimize import nnls

from dytact_core.errors import HandModelError
from dytact_core.hands.limits import joint_frames, limit_boxes
from dytact_core.hands.skeleton import CHAINS, NUM_BETAS, NUM_JOINTS, PARENTS

# ---------------------------------------------------------------------------
# Design of the right hand (metres). Fingers in radial-to-ulnar order.
# ---------------------------------------------------------------------------
# name: (MCP centre, rest direction, segment lengths proximal/middle/distal to
#        the tip, radii at MCP/PIP/DIP/tip)
_FINGER_DESIGN = {
    "index": ((0.086, 0.000, -0.0285), (1.0, 0.0, -0.06), (0.040, 0.024, 0.022), (0.0096, 0.0086, 0.0077, 0.0069)),
    "middle": ((0.090, 0.001, -0.0090), (1.0, 0.0, 0.00), (0.044, 0.028, 0.024), (0.0098, 0.0088, 0.0079, 0.0071)),
    "ring": ((0.085, 0.000, 0.0100), (1.0, 0.0, 0.06), (0.041, 0.027, 0.023), (0.0093, 0.0084, 0.0076, 0.0068)),
    "pinky": ((0.076, -0.002, 0.0285), (1.0, 0.0, 0.14), (0.032, 0.020, 0.021), (0.0083, 0.0074, 0.0067, 0.0061)),
}
_Z_ORDER = ("index", "middle", "ring", "pinky")
# Thumb: CMC centre, directions of metacarpal/proximal/distal, lengths, radii
# at CMC/MCP/IP/tip. The rest thumb lies forward and out from the palm, a
# little towards the palm side, as in MANO's flat hand.
_THUMB_CMC = (0.024, -0.011, -0.022)
_THUMB_DIRS = ((0.74, -0.33, -0.58), (0.82, -0.22, -0.52), (0.88, -0.14, -0.45))
_THUMB_LENGTHS = (0.045, 0.032, 0.028)
_THUMB_RADII = (0.0135, 0.0110, 0.0098, 0.0084)

_RING = 12  # vertices around every finger and the thumb
_HALF = _RING // 2  # vertices on the dorsal (or palmar) arc of a finger loop
_SPLIT_X = 0.050  # palm ring where the thumb branches off
_SMOOTH_K = 0.007  # smooth-union radius of the SDF (palm-finger fillets)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass(frozen=True)
class _Skeleton:
    joints: np.ndarray  # [16, 3] designed joint centres
    tips: np.ndarray  # [5, 3] fingertips, chains in MANO order
    radii: np.ndarray  # [5, 4] radius at the chain's three joints and tip
    capsules: tuple = ()  # `_capsules(self)`, filled in by `_design_skeleton`


def _design_skeleton() -> _Skeleton:
    joints = np.zeros((NUM_JOINTS, 3))
    tips = np.zeros((5, 3))
    radii = np.zeros((5, 4))
    for c, (name, chain) in enumerate(CHAINS):
        if name == "thumb":
            start, dirs, lengths, rad = np.array(_THUMB_CMC), _THUMB_DIRS, _THUMB_LENGTHS, _THUMB_RADII
        else:
            mcp, d, lengths, rad = _FINGER_DESIGN[name]
            start = np.array(mcp)
            # Fingers droop slightly towards the palm distally, as in a relaxed flat hand.
            base = _unit(np.array(d))
            dirs = (base, _unit(base + np.array([0.0, -0.03, 0.0])), _unit(base + np.array([0.0, -0.06, 0.0])))
        points = [start]
        for direction, length in zip(dirs, lengths):
            points.append(points[-1] + length * _unit(np.asarray(direction, dtype=np.float64)))
        joints[list(chain)] = points[:3]
        tips[c] = points[3]
        radii[c] = rad
    skel = _Skeleton(joints=joints, tips=tips, radii=radii)
    return dataclasses.replace(skel, capsules=_capsules(skel))


# ---------------------------------------------------------------------------
# Signed distance field of the hand (approximate; only its zero set matters)
# ---------------------------------------------------------------------------
def _capsules(skel: _Skeleton) -> tuple[tuple[np.ndarray, ...], np.ndarray, np.ndarray]:
    """Tapered capsules of the hand, their smooth-union radii and owners.

    Returns ((starts [K, 3], ends [K, 3], start radii [K], end radii [K]),
    blend [K], group [K]): group -1 is the palm (ridges, hypothenar), c >= 0
    the digit chain c of `CHAINS`.
    """
    starts, ends, r0, r1, blend, group = [], [], [], [], [], []

    def add(a, b, ra, rb, k, owner):
        starts.append(np.asarray(a, dtype=np.float64))
        ends.append(np.asarray(b, dtype=np.float64))
        r0.append(ra)
        r1.append(rb)
        blend.append(k)
        group.append(owner)

    for c, (name, chain) in enumerate(CHAINS):
        pts = [skel.joints[chain[0]], skel.joints[chain[1]], skel.joints[chain[2]]]
        rad = skel.radii[c]
        # The distal capsule ends at the tip: its axis stops one tip radius short.
        pts.append(skel.tips[c] - rad[3] * _unit(skel.tips[c] - pts[2]))
        for k in range(3):
            # The thenar (thumb metacarpal) merges into the palm over a wide fillet.
            wide = name == "thumb" and k == 0
            add(pts[k], pts[k + 1], rad[k], rad[k + 1], 2.2 * _SMOOTH_K if wide else _SMOOTH_K, c)
        if name != "thumb":
            # Metacarpal ridge: gives the knuckles on the back of the hand.
            add((0.012, 0.002, 0.75 * pts[0][2]), pts[0], 0.008, rad[0] * 0.95, _SMOOTH_K, -1)
    # Hypothenar eminence on the ulnar palm side.
    add((0.008, -0.006, 0.024), (0.060, -0.005, 0.031), 0.0105, 0.0095, 1.5 * _SMOOTH_K, -1)
    return (np.array(starts), np.array(ends), np.array(r0), np.array(r1)), np.array(blend), np.array(group)


def _capsule_sdf(p: np.ndarray, caps: tuple[np.ndarray, ...]) -> np.ndarray:
    """[M, K] tapered-capsule distances: to the segment minus the interpolated radius.

    Written with matrix products (|p - a - t ab|^2 expanded) so that no
    [M, K, 3] temporary is needed.
    """
    a, b, ra, rb = caps
    ab = b - a  # [K, 3]
    ab_sq = (ab * ab).sum(axis=1)
    pa = p @ a.T  # [M, K]
    p_sq = (p * p).sum(axis=1)[:, None]
    rel_sq = p_sq - 2.0 * pa + (a * a).sum(axis=1)  # |p - a|^2
    rel_ab = p @ ab.T - (a * ab).sum(axis=1)  # (p - a) . ab
    t = np.clip(rel_ab / ab_sq, 0.0, 1.0)
    dist_sq = np.maximum(rel_sq - 2.0 * t * rel_ab + t * t * ab_sq, 0.0)
    return np.sqrt(dist_sq) - (ra + (rb - ra) * t)


def _palm_sdf(p: np.ndarray) -> np.ndarray:
    """Rounded box that narrows towards the wrist (z is rescaled with x)."""
    centre = np.array([0.036, -0.001, -0.0005])
    half = np.array([0.047, 0.0125, 0.0385])
    rounding = 0.011
    q = p - centre
    taper = 0.80 + 0.20 * np.clip((p[:, 0] + 0.01) / 0.085, 0.0, 1.0)
    q = np.stack([q[:, 0], q[:, 1], q[:, 2] / taper], axis=1)
    d = np.abs(q) - (half - rounding)
    outside = np.sqrt((np.maximum(d, 0.0) ** 2).sum(axis=1))
    inside = np.minimum(d.max(axis=1), 0.0)
    return outside + inside - rounding


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float | np.ndarray) -> np.ndarray:
    k = np.maximum(k, 1e-9)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def _hand_sdf(p: np.ndarray, skel: _Skeleton, with_thumb: bool = True, with_fingers: bool = True) -> np.ndarray:
    """Approximate signed distance to the right hand surface, [M] for p [M, 3].

    Each digit blends smoothly into the palm, but digits meet each other with
    a plain minimum: a smooth union between neighbouring fingers would web
    them together along their length, and the crease where two fingers meet
    is where the mesh puts the edge they share. with_thumb=False drops the
    thumb, which gives the palm's own outline; with_fingers=False drops the
    four fingers (cheaper where they are absent).
    """
    caps, blend, group = skel.capsules
    thumb = len(CHAINS) - 1
    keep = (group < 0) | np.where(group == thumb, with_thumb, with_fingers)
    caps = tuple(c[keep] for c in caps)
    blend, group = blend[keep], group[keep]
    dist = _capsule_sdf(p, caps)
    palm = _palm_sdf(p)
    for column in np.flatnonzero(group < 0):
        palm = _smooth_min(palm, dist[:, column], blend[column])
    out = palm
    for c in np.unique(group[group >= 0]):
        digit = palm
        for column in np.flatnonzero(group == c):
            digit = _smooth_min(digit, dist[:, column], blend[column])
        out = np.minimum(out, digit)
    return out


def _thumb_dominates(p: np.ndarray, skel: _Skeleton) -> np.ndarray:
    """[M] bool: the thumb is nearer than everything else (palm, fingers)."""
    caps, _, group = skel.capsules
    dist = _capsule_sdf(p, caps)
    is_thumb = group == len(CHAINS) - 1
    others = np.minimum(_palm_sdf(p), dist[:, ~is_thumb].min(axis=1))
    return dist[:, is_thumb].min(axis=1) < others


def _cross_section(x: float, skel: _Skeleton, with_thumb: bool, samples: int = 128) -> np.ndarray:
    """[samples, 3] outline of the hand in the plane at x, counter-clockwise about +x.

    Rays from a point inside the palm, at angles phi from +y towards +z;
    each stops at its first crossing of the surface (bisection). The four
    fingers are left out: the outline only seeds palm rings.
    """
    centre = np.array([x, -0.003, -0.006])
    phi = 2 * np.pi * np.arange(samples) / samples
    dirs = np.stack([np.zeros(samples), np.cos(phi), np.sin(phi)], axis=1)
    # The palm is at least 6 mm thick around the centre: start the search there.
    radii = np.arange(0.006, 0.075, 0.002)
    pts = centre + radii[None, :, None] * dirs[:, None, :]
    inside = _hand_sdf(pts.reshape(-1, 3), skel, with_thumb, False).reshape(samples, len(radii)) < 0
    first_out = np.argmax(~inside, axis=1)
    lo, hi = radii[first_out - 1], radii[first_out]
    for _ in range(8):
        mid = 0.5 * (lo + hi)
        out = _hand_sdf(centre + mid[:, None] * dirs, skel, with_thumb, False) >= 0
        hi = np.where(out, mid, hi)
        lo = np.where(out, lo, mid)
    return centre + (0.5 * (lo + hi))[:, None] * dirs


def _resample(outline: np.ndarray, start: float, stop: float, count: int) -> np.ndarray:
    """[count, 3] points evenly spaced by arc length from fraction start to stop (may wrap)."""
    closed = np.vstack([outline, outline[:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    frac = np.linspace(start, stop, count) % 1.0 * cum[-1]
    return np.stack([np.interp(frac, cum, closed[:, k]) for k in range(3)], axis=1)


def _arc_fraction(outline: np.ndarray) -> np.ndarray:
    closed = np.vstack([outline, outline[:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    return cum[:-1] / cum[-1]


def _sdf_with_gradient(p: np.ndarray, skel: _Skeleton, h: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """SDF [M] and its central-difference gradient [M, 3], in one batched evaluation."""
    offsets = np.concatenate([np.zeros((1, 3)), np.eye(3) * h, -np.eye(3) * h])  # [7, 3]
    values = _hand_sdf((p[None] + offsets[:, None]).reshape(-1, 3), skel).reshape(7, -1)
    return values[0], ((values[1:4] - values[4:7]) / (2 * h)).T


def _project(p: np.ndarray, skel: _Skeleton, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Newton steps onto the zero level set; returns points and unit normals."""
    for _ in range(steps):
        f, g = _sdf_with_gradient(p, skel)
        p = p - (f / np.maximum((g * g).sum(axis=1), 1e-12))[:, None] * g
    return p, _unit(g)


# ---------------------------------------------------------------------------
# Topology from rings of vertices
# ---------------------------------------------------------------------------
class _MeshBuilder:
    """Grows a vertex list and a triangle list with consistent outward winding.

    Every ring is a closed loop ordered counter-clockwise about the direction
    in which its tube grows (right-hand rule), which makes the triangles of
    `strip`, `zipper` and `cap` face outwards.
    """

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.parts: list[int] = []
        self.faces: list[tuple[int, int, int]] = []

    def add(self, pts: np.ndarray, part: int) -> np.ndarray:
        start = len(self.points)
        self.points.extend(np.asarray(pts, dtype=np.float64))
        self.parts.extend([part] * len(pts))
        return np.arange(start, start + len(pts))

    def strip(self, a: np.ndarray, b: np.ndarray) -> None:
        """Join two loops with the same vertex count, a behind b."""
        n = len(a)
        for j in range(n):
            k = (j + 1) % n
            self.faces.append((a[j], a[k], b[k]))
            self.faces.append((a[j], b[k], b[j]))

    def zipper(self, a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray) -> None:
        """Join loops of different sizes by their loop parameters in [0, 1)."""
        n, m = len(a), len(b)
        i = j = 0
        while i < n or j < m:
            next_a = pa[i + 1] if i + 1 < n else 1.0 + pa[0]
            next_b = pb[j + 1] if j + 1 < m else 1.0 + pb[0]
            if j == m or (i < n and next_a < next_b):
                self.faces.append((a[i % n], a[(i + 1) % n], b[j % m]))
                i += 1
            else:
                self.faces.append((a[i % n], b[(j + 1) % m], b[j % m]))
                j += 1

    def cap(self, ring: np.ndarray, pole: int, forward: bool) -> None:
        n = len(ring)
        for j in range(n):
            k = (j + 1) % n
            if forward:
                self.faces.append((ring[j], ring[k], pole))
            else:
                self.faces.append((pole, ring[k], ring[j]))


def _ring_frame(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, w) spanning the plane normal to t: u towards +y, w = t x u."""
    u = _unit(np.array([0.0, 1.0, 0.0]) - t[1] * t)
    return u, np.cross(t, u)


def _circle(centre: np.ndarray, t: np.ndarray, radius: float, phases: np.ndarray) -> np.ndarray:
    u, w = _ring_frame(t)
    return centre + radius * (np.cos(phases)[:, None] * w + np.sin(phases)[:, None] * u)


def _loop_phase(points: np.ndarray, centre: np.ndarray, t: np.ndarray) -> float:
    """Phase offset phi0 such that phi0 - 2 pi k / n best matches the loop."""
    u, w = _ring_frame(t)
    rel = points - centre
    angles = np.arctan2(rel @ u, rel @ w)
    steps = 2 * np.pi * np.arange(len(points)) / len(points)
    return float(np.angle(np.exp(1j * (angles + steps)).mean()))


def _polyline_point(points: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and direction at arc length s along a polyline (clamped ends)."""
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
    direction = seg[k] / lengths[k]
    point = points[k] + (s - cum[k]) * direction
    # Rings exactly on a joint face the mean of the two bones.
    for joint in range(1, len(seg)):
        if abs(s - cum[joint]) < 1e-9:
            direction = _unit(seg[joint - 1] / lengths[joint - 1] + seg[joint] / lengths[joint])
    return point, direction


def _digit_tube(
    mb: _MeshBuilder, root: np.ndarray, chain_idx: int, skel: _Skeleton, s_start: float
) -> None:
    """Extend a digit from its root loop (12 vertex ids) to a capped tip."""
    chain = CHAINS[chain_idx][1]
    part = chain_idx + 1
    poly = np.vstack([skel.joints[list(chain)], skel.tips[chain_idx]])
    lengths = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    rad = skel.radii[chain_idx]

    stations = [cum[0] + f * lengths[0] for f in (0.15, 0.5, 0.82)]
    stations += [cum[1]] + [cum[1] + f * lengths[1] for f in (0.35, 0.7)]
    stations += [cum[2]] + [cum[2] + f * lengths[2] for f in (0.3, 0.58)]
    stations = [s for s in stations if s > s_start + 0.5 * rad[0]]

    root_pts = np.array([mb.points[i] for i in root])
    _, first_dir = _polyline_point(poly, stations[0])
    phase0 = _loop_phase(root_pts, root_pts.mean(axis=0), first_dir)
    phases = phase0 - 2 * np.pi * np.arange(_RING) / _RING

    prev = root
    for s in stations:
        centre, direction = _polyline_point(poly, s)
        radius = float(np.interp(s, cum, rad))
        ring = mb.add(_circle(centre, direction, radius, phases), part)
        mb.strip(prev, ring)
        prev = ring
    # Hemispherical tip cap around the end of the distal capsule.
    tip_dir = _unit(poly[3] - poly[2])
    cap_centre = poly[3] - rad[3] * tip_dir
    u, w = _ring_frame(tip_dir)
    for elevation in (np.radians(35.0), np.radians(65.0)):
        radial = rad[3] * np.cos(elevation)
        centre = cap_centre + rad[3] * np.sin(elevation) * tip_dir
        ring = mb.add(centre + radial * (np.cos(phases)[:, None] * w + np.sin(phases)[:, None] * u), part)
        mb.strip(prev, ring)
        prev = ring
    pole = mb.add(poly[3][None], part)[0]
    mb.cap(prev, pole, forward=True)


def _angles(points: np.ndarray) -> np.ndarray:
    """Polar angle about the ray-cast centre, phi from +y towards +z, in [0, 2 pi)."""
    return np.arctan2(points[:, 2] + 0.006, points[:, 1] + 0.003) % (2 * np.pi)


def _at_angles(outline: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Points of a ray-cast outline (uniform in angle) at the given angles."""
    samples = len(outline)
    grid = 2 * np.pi * np.arange(samples + 1) / samples
    closed = np.vstack([outline, outline[:1]])
    phi = phi % (2 * np.pi)
    return np.stack([np.interp(phi, grid, closed[:, k]) for k in range(3)], axis=1)


def _thenar_ring(x: float, skel: _Skeleton, rows: int, arc: int) -> np.ndarray:
    """[2 rows + arc, 3] palm ring proximal to the thumb split.

    Order d_0..d_R, p_R..p_0 over the palm and t_1..t_arc over the part of
    the outline where the thumb (thenar) dominates, so that at the split the
    t's and the chord d_0 -> p_0 encircle the thumb.
    """
    outline = _cross_section(x, skel, with_thumb=True)
    frac = _arc_fraction(outline)
    dominant = _thumb_dominates(outline, skel)
    phi = 2 * np.pi * np.arange(len(outline)) / len(outline)
    lo, hi = np.radians(215.0), np.radians(265.0)  # default window: palmar-radial corner
    if dominant.sum() >= 0.08 * len(outline):
        window = phi[dominant]
        lo, hi = max(window.min(), np.radians(150.0)), min(window.max(), np.radians(285.0))
    f_lo, f_hi = np.interp([lo, hi], phi, frac)
    palm = _resample(outline, f_hi, f_lo + 1.0, 2 * rows)
    thumb = _resample(outline, f_lo, f_hi, arc + 2)[1:-1]
    return np.vstack([palm, thumb])


def _build_topology(skel: _Skeleton) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial vertices [V, 3], faces [F, 3] and part ids [V] (0 palm, c+1 chain c).

    Palm rings are ordered d_0..d_R (dorsal row, radial to ulnar), p_R..p_0
    (palmar row back), then, proximal to the thumb split, the thumb arc
    t_1..t_10 from the palm side round the radial side: counter-clockwise
    about +x. Their initial points lie on ray-cast cross-sections of the SDF.
    """
    mb = _MeshBuilder()
    chain_of = {name: c for c, (name, _) in enumerate(CHAINS)}
    rows = 4 * (_HALF - 1) + 1  # dorsal (or palmar) vertices across the knuckles
    arc = _RING - 2

    # Knuckle ring: the four finger root loops side by side. Neighbouring
    # loops share the edge between their last and first dorsal/palmar
    # vertices: it lies on the crease where the two fingers meet.
    dorsal = np.zeros((rows, 3))
    palmar = np.zeros((rows, 3))
    counts = np.zeros((rows, 1))
    loop_phases = np.radians(165.0 - 30.0 * np.arange(_RING))
    for f, name in enumerate(_Z_ORDER):
        c = chain_of[name]
        mcp = skel.joints[CHAINS[c][1][0]]
        direction = _unit(skel.joints[CHAINS[c][1][1]] - mcp)
        centre = mcp - 0.25 * skel.radii[c, 0] * direction
        pts = _circle(centre, direction, skel.radii[c, 0], loop_phases)
        span = slice(f * (_HALF - 1), f * (_HALF - 1) + _HALF)
        dorsal[span] += pts[:_HALF]
        palmar[span] += pts[_HALF:][::-1]
        counts[span] += 1
    knuckle_d = mb.add(dorsal / counts, 0)
    knuckle_p = mb.add(palmar / counts, 0)
    knuckle_loop = np.concatenate([knuckle_d, knuckle_p[::-1]])

    # The split ring: palm rows plus the thumb root arc.
    split_pts = _thenar_ring(_SPLIT_X, skel, rows, arc)
    split_ring = mb.add(split_pts, 0)
    split_rows = split_ring[: 2 * rows]
    thumb_root = np.concatenate([[split_ring[2 * rows - 1]], split_ring[2 * rows :], [split_ring[0]]])

    # Palm rings from the split to the knuckles: each vertex keeps a polar
    # angle between its split and knuckle angles, on that x's palm outline.
    phi_split = _angles(split_pts[: 2 * rows])
    knuckle_pts = np.array([mb.points[i] for i in knuckle_loop])
    phi_knuckle = _angles(knuckle_pts)
    # Unwrap both sequences the same way so that interpolation keeps the order.
    phi_split = np.unwrap(phi_split)
    phi_knuckle = np.unwrap(phi_knuckle)
    phi_knuckle += 2 * np.pi * np.round((phi_split[0] - phi_knuckle[0]) / (2 * np.pi))
    prev = split_rows
    x_knuckle = knuckle_pts[:, 0]
    for a in (0.35, 0.7):
        x = (1 - a) * _SPLIT_X + a * float(x_knuckle.mean())
        outline = _cross_section(x, skel, with_thumb=False)
        pts = _at_angles(outline, (1 - a) * phi_split + a * phi_knuckle)
        pts[:, 0] = (1 - a) * _SPLIT_X + a * x_knuckle
        ring = mb.add(pts, 0)
        mb.strip(prev, ring)
        prev = ring
    mb.strip(prev, knuckle_loop)

    for f, name in enumerate(_Z_ORDER):
        span = slice(f * (_HALF - 1), f * (_HALF - 1) + _HALF)
        root = np.concatenate([knuckle_d[span], knuckle_p[span][::-1]])
        c = chain_of[name]
        _digit_tube(mb, root, c, skel, s_start=-0.25 * float(skel.radii[c, 0]))

    # Palm rings from the split back to the wrist, around the thenar.
    prev = split_ring
    for x in (0.040, 0.030, 0.020, 0.010, 0.001, -0.006):
        ring = mb.add(_thenar_ring(x, skel, rows, arc), 0)
        # Rings are generated distal to proximal: the new ring is "behind".
        mb.strip(ring, prev)
        prev = ring
    wrist = prev

    # Wrist cap: two shrinking rings and a pole, joined by zippers.
    wrist_pts = np.array([mb.points[i] for i in wrist])
    closed = np.vstack([wrist_pts, wrist_pts[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    param = np.concatenate([[0.0], np.cumsum(seg)])[:-1] / seg.sum()
    centre = wrist_pts.mean(axis=0)
    outer, outer_param = wrist, param
    for count, shrink, dx in ((36, 0.72, -0.005), (14, 0.38, -0.009)):
        p_new = np.arange(count) / count
        resampled = np.stack([np.interp(p_new, np.append(param, 1.0), closed[:, k]) for k in range(3)], axis=1)
        pts = centre + shrink * (resampled - centre)
        pts[:, 0] = wrist_pts[:, 0].mean() + dx
        inner = mb.add(pts, 0)
        mb.zipper(inner, p_new, outer, outer_param)
        outer, outer_param = inner, p_new
    pole = mb.add((centre + np.array([-0.011, 0.0, 0.0]))[None], 0)[0]
    mb.cap(outer, pole, forward=False)

    thumb = CHAINS[chain_of["thumb"]][1]
    cmc = skel.joints[thumb[0]]
    s_split = float((np.array([mb.points[i] for i in thumb_root]).mean(axis=0) - cmc) @ _unit(skel.joints[thumb[1]] - cmc))
    _digit_tube(mb, thumb_root, chain_of["thumb"], skel, s_start=s_split)
    return np.array(mb.points), np.array(mb.faces, dtype=np.int64), np.array(mb.parts, dtype=np.int64)


def _neighbour_matrix(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """Row-normalised vertex adjacency (uniform Laplacian averaging)."""
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices, num_vertices)).tocsr()
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(axis=1)).ravel()
    return sp.diags(1.0 / deg) @ adj


def _relax(points: np.ndarray, faces: np.ndarray, skel: _Skeleton, rounds: int = 10) -> np.ndarray:
    """Project onto the SDF, then alternate tangential smoothing and projection."""
    avg = _neighbour_matrix(faces, len(points))
    p, normals = _project(points, skel, steps=5)
    for _ in range(rounds):
        delta = avg @ p - p
        delta -= (delta * normals).sum(axis=1, keepdims=True) * normals
        p, normals = _project(p + 0.6 * delta, skel, steps=1)
    return _project(p, skel, steps=2)[0]


# ---------------------------------------------------------------------------
# Skinning weights, joint regressor, shape directions
# ---------------------------------------------------------------------------
def _chain_param(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length of the closest polyline point (extended before its start) and distance."""
    seg = np.diff(poly, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    best_s = np.zeros(len(points))
    best_d = np.full(len(points), np.inf)
    for k in range(len(seg)):
        t = ((points - poly[k]) @ seg[k]) / lengths[k] ** 2
        lo = -np.inf if k == 0 else 0.0
        t = np.clip(t, lo, 1.0)
        d = np.linalg.norm(points - (poly[k] + t[:, None] * seg[k]), axis=1)
        better = d < best_d
        best_d = np.where(better, d, best_d)
        best_s = np.where(better, cum[k] + t * lengths[k], best_s)
    return best_s, best_d


def _chain_weights(s: np.ndarray, cum: np.ndarray, widths: tuple[float, float, float]) -> np.ndarray:
    """[M, 4] weights on (wrist, joint1, joint2, joint3) along a chain."""
    u = [_smoothstep((s - cum[k] + widths[k]) / (2 * widths[k])) for k in range(3)]
    return np.stack([1 - u[0], u[0] - u[1], u[1] - u[2], u[2]], axis=1)


def _skinning_weights(points: np.ndarray, parts: np.ndarray, faces: np.ndarray, skel: _Skeleton) -> np.ndarray:
    """[V, 16] weights: along-chain smoothsteps per part, then mesh smoothing."""
    num = len(points)
    weights = np.zeros((num, NUM_JOINTS))
    palm = parts == 0
    finger_terms = []
    thumb_c = len(CHAINS) - 1
    for c, (name, chain) in enumerate(CHAINS):
        poly = np.vstack([skel.joints[list(chain)], skel.tips[c]])
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
        r = skel.radii[c]
        widths = (0.9 * r[0], 0.6 * r[1], 0.6 * r[2]) if name != "thumb" else (0.9 * r[0], 0.8 * r[1], 0.6 * r[2])
        s, dist = _chain_param(points, poly)
        w_chain = _chain_weights(s, cum, widths)
        own = parts == c + 1
        weights[np.ix_(own, [0, *chain])] = w_chain[own]
        if name == "thumb":
            # The thenar follows the thumb metacarpal, fading with distance to it
            # and towards the CMC joint.
            near = 1.0 - _smoothstep((dist - 0.011) / 0.012)
            along = _smoothstep(s / (0.4 * cum[1]))
            thenar = near * along
        else:
            axial = (points - poly[0]) @ _unit(poly[1] - poly[0])
            finger_terms.append((chain[0], _smoothstep((axial + widths[0]) / (2 * widths[0])), dist))
    # Palm vertices blend towards the nearest finger's proximal joint near the knuckles.
    lateral = np.stack([d for _, _, d in finger_terms], axis=1)
    member = np.exp(-((lateral - lateral.min(axis=1, keepdims=True)) / 0.006) ** 2)
    member /= member.sum(axis=1, keepdims=True)
    palm_w = np.zeros((num, NUM_JOINTS))
    palm_w[:, 0] = 1.0
    for k, (joint, u, _) in enumerate(finger_terms):
        palm_w[:, joint] = member[:, k] * u
        palm_w[:, 0] -= member[:, k] * u
    thumb_poly = np.vstack([skel.joints[list(CHAINS[thumb_c][1])], skel.tips[thumb_c]])
    thumb_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(thumb_poly, axis=0), axis=1))])
    s_thumb, _ = _chain_param(points, thumb_poly)
    r = skel.radii[thumb_c]
    thumb_w = np.zeros((num, NUM_JOINTS))
    thumb_w[:, [0, *CHAINS[thumb_c][1]]] = _chain_weights(s_thumb, thumb_cum, (0.9 * r[0], 0.8 * r[1], 0.6 * r[2]))
    blended = (1 - thenar)[:, None] * palm_w + thenar[:, None] * thumb_w
    weights[palm] = blended[palm]

    avg = _neighbour_matrix(faces, num)
    for _ in range(4):
        weights = 0.5 * weights + 0.5 * (avg @ weights)
    weights = np.clip(weights, 0.0, None)
    weights[weights < 1e-6] = 0.0
    return weights / weights.sum(axis=1, keepdims=True)


def _joint_regressor(points: np.ndarray, skel: _Skeleton) -> sp.csr_matrix:
    """Sparse [16, V] regressor, rows non-negative and summing to one.

    Each row spreads over the surface vertices around the joint (a Gaussian in
    distance) and is then pulled, by a regularised non-negative least squares
    fit, to regress exactly the designed joint centre.
    """
    rows, cols, vals = [], [], []
    radius = np.full(NUM_JOINTS, 0.012)
    for c, (_, chain) in enumerate(CHAINS):
        radius[list(chain)] = skel.radii[c, :3]
    radius[0] = 0.03
    for k in range(NUM_JOINTS):
        target = skel.joints[k]
        dist = np.linalg.norm(points - target, axis=1)
        cand = np.argsort(dist)[: 24 if k else 40]
        prior = np.exp(-((dist[cand] / (1.5 * radius[k])) ** 2))
        prior /= prior.sum()
        # Millimetres make the fit rows comparable to the unit-sum row.
        fit = np.vstack([((points[cand] - target) * 1e3).T, np.ones((1, len(cand)))])
        reg = 0.05 * np.eye(len(cand))
        a = np.vstack([fit * 10.0, reg])
        b = np.concatenate([np.array([0.0, 0.0, 0.0, 10.0]), reg @ prior])
        w, _ = nnls(a, b)
        w /= w.sum()
        keep = w > 1e-6
        rows.extend([k] * int(keep.sum()))
        cols.extend(cand[keep].tolist())
        vals.extend((w[keep] / w[keep].sum()).tolist())
    return sp.csr_matrix((vals, (rows, cols)), shape=(NUM_JOINTS, len(points)))


def _shape_directions(points: np.ndarray, weights: np.ndarray, skel: _Skeleton) -> np.ndarray:
    """[V, 3, 10] analytic shape directions (see the module docstring)."""
    num = len(points)
    joints = skel.joints
    bone_dir = np.zeros((NUM_JOINTS, 3))
    bone_dir[0] = np.array([1.0, 0.0, 0.0])
    for c, (_, chain) in enumerate(CHAINS):
        ends = [joints[chain[1]], joints[chain[2]], skel.tips[c]]
        for k, joint in enumerate(chain):
            bone_dir[joint] = _unit(ends[k] - joints[joint])
    finger_chains = [chain for name, chain in CHAINS if name != "thumb"]
    thumb_chain = CHAINS[-1][1]
    palm_centre = np.array([0.045, 0.0, 0.0])

    def blend(per_joint: dict[int, np.ndarray]) -> np.ndarray:
        out = np.zeros((num, 3))
        for joint, disp in per_joint.items():
            out += weights[:, joint : joint + 1] * disp
        return out

    def rel(joint: int) -> np.ndarray:
        return points - joints[joint]

    def axial(joint: int) -> np.ndarray:
        return (rel(joint) @ bone_dir[joint])[:, None] * bone_dir[joint]

    def radial(joint: int) -> np.ndarray:
        return rel(joint) - axial(joint)

    def lengthen(chains, eps: float) -> dict[int, np.ndarray]:
        out = {}
        for chain in chains:
            base = joints[chain[0]]
            for joint in chain:
                out[joint] = eps * (joints[joint] - base) + eps * axial(joint)
        return out

    def shift(joint_disp: dict[int, np.ndarray], chains) -> dict[int, np.ndarray]:
        out = {}
        for chain in chains:
            for joint in chain:
                out[joint] = np.broadcast_to(joint_disp[chain[0]], (num, 3))
        return out

    dirs = np.zeros((num, 3, NUM_BETAS))
    dirs[:, :, 0] = 0.04 * (points - joints[0])
    dirs[:, :, 1] = blend(lengthen(finger_chains, 0.05))
    dirs[:, :, 2] = blend({j: 0.08 * radial(j) for chain in (*finger_chains, thumb_chain) for j in chain})
    ez, ex, ey = np.eye(3)[2], np.eye(3)[0], np.eye(3)[1]
    width = {chain[0]: 0.06 * (joints[chain[0]][2] - palm_centre[2]) * ez for chain in (*finger_chains, thumb_chain)}
    per = shift(width, (*finger_chains, thumb_chain))
    per[0] = 0.06 * (points[:, 2:3] - palm_centre[2]) * ez
    dirs[:, :, 3] = blend(per)
    length = {chain[0]: 0.05 * (joints[chain[0]][0] - joints[0][0]) * ex for chain in (*finger_chains, thumb_chain)}
    per = shift(length, (*finger_chains, thumb_chain))
    per[0] = 0.05 * (points[:, 0:1] - joints[0][0]) * ex
    dirs[:, :, 4] = blend(per)
    dirs[:, :, 5] = blend(lengthen([thumb_chain], 0.06))
    dirs[:, :, 6] = blend({0: 0.10 * (points[:, 1:2] - palm_centre[1]) * ey})
    middle_z = joints[4][2]
    spread = {}
    for chain in finger_chains:
        angle = 0.04 * (joints[chain[0]][2] - middle_z) / 0.02
        axis = -ey * angle  # rotation about -y swings +x towards +z
        for joint in chain:
            spread[joint] = np.cross(axis, points - joints[chain[0]])
    dirs[:, :, 7] = blend(spread)
    dirs[:, :, 8] = blend({chain[2]: 0.10 * radial(chain[2]) for chain in (*finger_chains, thumb_chain)})
    dirs[:, :, 9] = blend({j: 0.08 * radial(j) for j in thumb_chain})
    return dirs


def _pose_correctives(points: np.ndarray, faces: np.ndarray, weights: np.ndarray, skel: _Skeleton) -> np.ndarray:
    """[V, 3, 135] joint-bulge correctives (see the module docstring)."""
    tri = points[faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(points)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    normals = _unit(normals)
    posedirs = np.zeros((len(points), 3, 9 * (NUM_JOINTS - 1)))
    for c, (_, chain) in enumerate(CHAINS):
        for pos, joint in enumerate(chain):
            zone = 4.0 * weights[:, joint] * weights[:, PARENTS[joint]]  # 1 at an even blend
            bulge = 0.25 * skel.radii[c, pos] * zone[:, None] * normals  # [V, 3] per unit (1 - cos)
            for axis in range(3):
                # 1 - cos(angle) = -(1/2) trace(R - I): the diagonal entries of R_k - I.
                posedirs[:, :, 9 * (joint - 1) + 4 * axis] = -0.5 * bulge
    return posedirs


def _pose_pca(joints: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
    """PCA basis [45, 45] (rows) and mean [45] of plausible curl poses.

    Poses are finger-curl synergies with per-joint variation, drawn from a
    fixed-seed generator so the basis is the same in every process.
    """
    rng = np.random.default_rng(20260)
    frames = joint_frames(joints, side)  # [16, 3, 3]
    lo, hi = limit_boxes()  # [15, 3] each, local (flex, abduction, twist)
    count = 2000
    curl = rng.uniform(0.0, 1.0, size=(count, 5))
    grip = rng.uniform(0.0, 1.0, size=(count, 1))
    local = np.zeros((count, 15, 3))
    for c, (_, chain) in enumerate(CHAINS):
        amount = 0.6 * curl[:, c : c + 1] + 0.4 * grip
        for joint in chain:
            j = joint - 1
            span = hi[j] - lo[j]
            local[:, j, 0] = lo[j, 0] + span[0] * np.clip(amount[:, 0] * 0.8 + rng.normal(0.15, 0.08, count), 0, 1)
            local[:, j, 1:] = lo[j, 1:] + span[1:] * rng.uniform(0.3, 0.7, size=(count, 2))
    poses = np.einsum("jab,njb->nja", frames[1:], local).reshape(count, 45)
    mean = poses.mean(axis=0)
    centred = poses - mean
    _, vectors = np.linalg.eigh(centred.T @ centred)
    components = vectors[:, ::-1].T
    # Fix each component's sign (largest entry positive) so the basis is reproducible.
    biggest = components[np.arange(45), np.abs(components).argmax(axis=1)]
    return components * np.sign(biggest)[:, None], mean


# ---------------------------------------------------------------------------
# Assembly and mirroring
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class HandData:
    """Arrays of a MANO-layout hand model (numpy, one side).

    Attributes
    ----------
    side : "left" | "right"
    v_template : (V, 3) float64
    faces : (F, 3) int64, outward (counter-clockwise) winding
    shapedirs : (V, 3, 10) float64
    posedirs : (V, 3, 135) float64
    J_regressor : (16, V) scipy.sparse.csr_matrix
    weights : (V, 16) float64, rows sum to one
    parents : (16,) int64, -1 for the root
    hands_components : (45, 45) float64, rows are PCA pose directions
    hands_mean : (45,) float64 mean pose (axis-angle of joints 1..15)
    """

    side: str
    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: sp.csr_matrix
    weights: np.ndarray
    parents: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray


def mirror_pose(pose: np.ndarray) -> np.ndarray:
    """Mirror axis-angle rotations through x = 0: (a_x, a_y, a_z) -> (a_x, -a_y, -a_z).

    Parameters
    ----------
    pose : (..., 3k) axis-angle vectors, any number of joints.
    """
    pose = np.asarray(pose, dtype=np.float64)
    flip = np.tile(np.array([1.0, -1.0, -1.0]), pose.shape[-1] // 3)
    return pose * flip


def _mirror(data: HandData) -> HandData:
    """The other side: x negated, winding flipped, pose-dependent terms mirrored."""
    m = np.array([-1.0, 1.0, 1.0])
    # R' = M R M, so entry (a, b) of R - I flips sign with m_a m_b.
    feature_sign = np.tile(np.outer(m, m).ravel(), NUM_JOINTS - 1)
    return HandData(
        side="left" if data.side == "right" else "right",
        v_template=data.v_template * m,
        faces=data.faces[:, [0, 2, 1]].copy(),
        shapedirs=data.shapedirs * m[None, :, None],
        posedirs=data.posedirs * m[None, :, None] * feature_sign[None, None, :],
        J_regressor=data.J_regressor.copy(),
        weights=data.weights.copy(),
        parents=data.parents.copy(),
        hands_components=mirror_pose(data.hands_components),
        hands_mean=mirror_pose(data.hands_mean),
    )


@lru_cache(maxsize=1)
def _right_hand() -> HandData:
    skel = _design_skeleton()
    points, faces, parts = _build_topology(skel)
    points = _relax(points, faces, skel)
    weights = _skinning_weights(points, parts, faces, skel)
    regressor = _joint_regressor(points, skel)
    shapedirs = _shape_directions(points, weights, skel)
    rest_joints = np.asarray(regressor @ points)
    components, mean = _pose_pca(rest_joints, "right")
    return HandData(
        side="right",
        v_template=points,
        faces=faces,
        shapedirs=shapedirs,
        posedirs=_pose_correctives(points, faces, weights, skel),
        J_regressor=regressor,
        weights=weights,
        parents=np.array(PARENTS, dtype=np.int64),
        hands_components=components,
        hands_mean=mean,
    )


@lru_cache(maxsize=2)
def build_procedural_hand(side: str = "right") -> HandData:
    """Build (once per process and side) the procedural hand's arrays.

    Parameters
    ----------
    side : "left" | "right"

    Returns
    -------
    HandData
        Cached and shared: treat the arrays as read-only.
    """
    if side not in ("left", "right"):
        raise HandModelError(f"procedural hand: side {side!r} is not 'left' or 'right'")
    right = _right_hand()
    return right if side == "right" else _mirror(right)
