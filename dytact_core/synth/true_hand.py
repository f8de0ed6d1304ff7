"""The "true" hand of a synthetic subject: the procedural hand plus detail and soft tissue.

The template cannot express the detail on purpose: it is a per-vertex scalar
offset along the vertex normal (thicker fingertip pads on the palmar side,
bulging knuckles on the dorsal side), smooth in the rest pose and applied
along the posed normals. Soft tissue then flattens the skin against the
object: every vertex that would enter it is moved onto the surface along
the inward direction (the nearest surface point of the exact SDF), so
contacts form area patches.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dytact_core.errors import HandModelError

TIP_JOINTS = (3, 6, 9, 12, 15)
KNUCKLE_JOINTS = (1, 2, 4, 5, 7, 8, 10, 11)
CHAINS = ((1, 2, 3), (4, 5, 6), (7, 8, 9), (10, 11, 12), (13, 14, 15))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of an outward-oriented mesh.

    vertices : (V, 3) or (B, V, 3); faces : (F, 3) -> same shape as vertices
    """
    from scipy.sparse import csr_matrix

    v = np.asarray(vertices, dtype=np.float64)
    flat = v.reshape(-1, v.shape[-2], 3)  # [B, V, 3]
    B, V = flat.shape[:2]
    tri = flat[:, faces]  # [B, F, 3, 3]
    fn = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])  # twice the area, [B, F, 3]
    F = len(faces)
    incidence = csr_matrix((np.ones(3 * F), (faces.T.reshape(-1), np.tile(np.arange(F), 3))), shape=(V, F))
    out = (incidence @ fn.transpose(1, 0, 2).reshape(F, B * 3)).reshape(V, B, 3).transpose(1, 0, 2)
    out = out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-15)
    return out.reshape(v.shape)


class HandEvaluator:
    """numpy float64 in, numpy float64 out around a torch hand model (no gradients)."""

    def __init__(self, model) -> None:
        import torch

        self.model = model
        self.side = model.side
        self.faces = np.asarray(model.faces.detach().cpu().numpy(), dtype=np.int64)
        self.weights = np.asarray(model.weights.detach().cpu().numpy(), dtype=np.float64)
        self.v_template = np.asarray(model.v_template.detach().cpu().numpy(), dtype=np.float64)
        self._dtype = model.v_template.dtype
        self._torch = torch

    def __call__(self, global_orient: np.ndarray, hand_pose: np.ndarray, betas: np.ndarray,
                 transl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inputs (B, 3), (B, 45), (B, 10), (B, 3) -> vertices (B, V, 3), joints (B, 16, 3)."""
        torch = self._torch

        def t(x, n):
            x = np.asarray(x, dtype=np.float64).reshape(-1, n)
            return torch.as_tensor(x, dtype=self._dtype)

        with torch.no_grad():
            out = self.model(t(global_orient, 3), t(hand_pose, 45), t(betas, 10), t(transl, 3))
        return out.vertices.double().cpu().numpy(), out.joints.double().cpu().numpy()

    def rest(self, betas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) vertices and (16, 3) joints in the rest pose with shape `betas` (10,)."""
        v, j = self(np.zeros(3), np.zeros(45), betas, np.zeros(3))
        return v[0], j[0]


@dataclass(frozen=True)
class HandFrame:
    """Canonical directions of a hand in its rest pose (unit vectors).

    palmar : out of the palm; fingers flex towards it
    forward : wrist to middle-finger MCP, orthogonal to palmar
    """

    palmar: np.ndarray
    forward: np.ndarray


def hand_frame(joints: np.ndarray, side: str) -> HandFrame:
    """Palm directions from rest joints (16, 3).

    For a right hand, with `lateral` from the pinky MCP to the index MCP and
    `forward` from the wrist to the middle MCP, the palm faces
    lateral x forward; the mirrored left hand flips the cross product.
    """
    if side not in ("left", "right"):
        raise HandModelError(f"hand_frame: field 'side' is {side!r}, expected 'left' or 'right'")
    forward = joints[4] - joints[0]
    lateral = joints[1] - joints[7]
    palmar = np.cross(lateral, forward) * (1.0 if side == "right" else -1.0)
    palmar /= np.linalg.norm(palmar)
    forward = forward - palmar * (forward @ palmar)
    return HandFrame(palmar=palmar, forward=forward / np.linalg.norm(forward))


def detail_offsets(rest_vertices: np.ndarray, rest_joints: np.ndarray, faces: np.ndarray, weights: np.ndarray,
                   side: str, pad_mm: float = 1.8, knuckle_mm: float = 1.3) -> np.ndarray:
    """Per-vertex normal offsets (V,) in metres: fingertip pads and knuckle bulges.

    Each bump is a Gaussian around an anatomical point times a smooth
    one-sided weight (n . palmar)^2 on the palmar side for pads and on the
    dorsal side for knuckles, so the field is smooth and zero elsewhere.
    """
    frame = hand_frame(rest_joints, side)
    n = vertex_normals(rest_vertices, faces)
    cos_palm = n @ frame.palmar
    palmar_w = np.clip(cos_palm, 0, None) ** 2
    dorsal_w = np.clip(-cos_palm, 0, None) ** 2
    dominant = np.argmax(weights, axis=1)
    out = np.zeros(len(rest_vertices))
    for j in TIP_JOINTS:
        seg = rest_joints[j] - rest_joints[j - 1]
        axis = seg / np.linalg.norm(seg)
        own = dominant == j
        if not own.any():
            raise HandModelError(f"detail_offsets: no vertex is dominated by joint {j}; weights look wrong")
        tip = rest_vertices[own][np.argmax((rest_vertices[own] - rest_joints[j]) @ axis)]
        length = (tip - rest_joints[j]) @ axis
        centre = rest_joints[j] + axis * (0.55 * length)
        sigma = max(0.45 * length, 3e-3)
        r2 = np.sum((rest_vertices - centre) ** 2, axis=1)
        out += pad_mm * 1e-3 * np.exp(-r2 / (2 * sigma**2)) * palmar_w
    for j in KNUCKLE_JOINTS:
        r2 = np.sum((rest_vertices - rest_joints[j]) ** 2, axis=1)
        out += knuckle_mm * 1e-3 * np.exp(-r2 / (2 * 0.0055**2)) * dorsal_w
    return out


def apply_detail(vertices: np.ndarray, faces: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Posed template vertices (B, V, 3) + offsets (V,) along the posed normals -> (B, V, 3)."""
    return vertices + offsets[:, None] * vertex_normals(vertices, faces)


def press_against(vertices: np.ndarray, shape, pose: np.ndarray) -> np.ndarray:
    """Soft tissue: move vertices (V, 3) world that are inside the object onto its surface.

    pose : (4, 4) object-to-world. Vertices outside are returned unchanged (bit-exact).
    """
    R, t = pose[:3, :3], pose[:3, 3]
    local = np.einsum("vi,ij->vj", vertices - t, R)
    d, _ = shape.signed_distance(local)
    inside = d < 0
    if not inside.any():
        return vertices
    out = vertices.copy()
    out[inside] = np.einsum("vj,ij->vi", shape.push_out(local[inside]), R) + t
    return out


def distance_to_object(vertices: np.ndarray, shape, pose: np.ndarray) -> np.ndarray:
    """(V,) exact unsigned distance of world points (V, 3) to the object at `pose` (4, 4)."""
    R, t = pose[:3, :3], pose[:3, 3]
    return shape.distance(np.einsum("vi,ij->vj", vertices - t, R))


def nail_weights(rest_vertices: np.ndarray, rest_joints: np.ndarray, faces: np.ndarray, weights: np.ndarray,
                 side: str) -> np.ndarray:
    """(V,) in [0, 1]: where the nail sits (dorsal side of each distal segment, towards the tip)."""
    frame = hand_frame(rest_joints, side)
    n = vertex_normals(rest_vertices, faces)
    dorsal = np.clip(-(n @ frame.palmar), 0, None)
    dominant = np.argmax(weights, axis=1)
    out = np.zeros(len(rest_vertices))
    for j in TIP_JOINTS:
        axis = rest_joints[j] - rest_joints[j - 1]
        axis /= np.linalg.norm(axis)
        own = dominant == j
        along = (rest_vertices - rest_joints[j]) @ axis
        length = along[own].max()
        centre = rest_joints[j] + axis * (0.6 * length)
        r2 = np.sum((rest_vertices - centre) ** 2, axis=1)
        out = np.maximum(out, np.exp(-r2 / (2 * (0.35 * length) ** 2)) * dorsal**2)
    return np.clip((out - 0.35) / 0.3, 0, 1)


# Fixed random wave vectors (rad/m) and phases of the skin texture: 12 brightness
# waves over wavelengths 8-40 mm (a few pixels or more at the hand) and 6 slower hue waves.
_SKIN_RNG = np.random.default_rng(20261213)
_SKIN_WAVES = _SKIN_RNG.normal(size=(18, 3))
_SKIN_WAVES *= (2 * np.pi / np.concatenate([np.geomspace(0.008, 0.04, 12), np.geomspace(0.02, 0.06, 6)]))[:, None] \
    / np.linalg.norm(_SKIN_WAVES, axis=1, keepdims=True)
_SKIN_PHASES = _SKIN_RNG.uniform(0, 2 * np.pi, size=18)


def skin_albedo(attributes: np.ndarray) -> np.ndarray:
    """(P, 3) skin RGB from (P, 4) attributes: canonical template position (3) and nail weight (1).

    The texture is a sum of fixed sinusoids (wavelengths 8-60 mm) of the
    canonical position, so it moves with the skin and carries photometric
    detail everywhere; nails are lighter and pinker.
    """
    p, nail = attributes[:, :3], attributes[:, 3]
    # float32 sines are several times faster and ample for an albedo.
    phase = np.einsum("pi,ki->pk", p, _SKIN_WAVES) + _SKIN_PHASES  # [P, 18]
    waves = np.sin(phase.astype(np.float32)).astype(np.float64)
    bright = 1.0 + 0.05 * waves[:, :12].sum(axis=1) / np.sqrt(6.0)
    red = 0.025 * waves[:, 12:].sum(axis=1) / np.sqrt(3.0)
    base = np.array([0.80, 0.58, 0.46])
    skin = base[None] * bright[:, None] + np.stack([red, -0.4 * red, -0.6 * red], axis=1)
    nail_rgb = np.array([0.93, 0.78, 0.76])
    return np.clip(skin * (1 - nail[:, None]) + nail_rgb * nail[:, None], 0.0, 1.0)
