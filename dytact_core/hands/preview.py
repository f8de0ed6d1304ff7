"""Small numpy z-buffer renderer for looking at hand meshes.

Used to produce docs/hand_rest.png and docs/hand_grasp.png:

    python -m dytact_core.hands.preview --out docs

It is a preview tool (orthographic views, Lambertian shading, supersampled
edges), not the synthetic-capture renderer.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _look_rotation(view_dir: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rows: image right, image down, depth (into the screen)."""
    forward = view_dir / np.linalg.norm(view_dir)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, (V, 3) for vertices (V, 3) and faces (F, 3)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def render_view(
    vertices: np.ndarray,  # [V, 3]
    faces: np.ndarray,  # [F, 3]
    view_dir: np.ndarray,  # [3]
    up: np.ndarray,  # [3]
    size: int = 360,
    supersample: int = 3,
    color: tuple[float, float, float] = (0.87, 0.68, 0.58),
) -> np.ndarray:  # [size, size, 3] uint8
    """Orthographic Lambertian render of a mesh on a white background."""
    rot = _look_rotation(np.asarray(view_dir, float), np.asarray(up, float))
    cam = vertices @ rot.T
    normals = vertex_normals(vertices, faces) @ rot.T
    res = size * supersample
    lo = cam[:, :2].min(axis=0)
    hi = cam[:, :2].max(axis=0)
    scale = 0.9 * res / (hi - lo).max()
    centre = 0.5 * (lo + hi)
    px = (cam[:, :2] - centre) * scale + res / 2
    depth = np.full((res, res), np.inf)
    shade = np.ones((res, res, 3))
    lights = np.array([[-0.4, -0.6, -0.7], [0.6, 0.2, -0.5]])
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    base = np.asarray(color)
    for f in faces:
        p = px[f]
        x0, y0 = np.floor(p.min(axis=0)).astype(int)
        x1, y1 = np.ceil(p.max(axis=0)).astype(int)
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, res - 1), min(y1, res - 1)
        if x1 < x0 or y1 < y0:
            continue
        area = (p[1, 0] - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[2, 0] - p[0, 0]) * (p[1, 1] - p[0, 1])
        if abs(area) < 1e-12:
            continue
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
        w1 = ((xs - p[0, 0]) * (p[2, 1] - p[0, 1]) - (p[2, 0] - p[0, 0]) * (ys - p[0, 1])) / area
        w2 = ((p[1, 0] - p[0, 0]) * (ys - p[0, 1]) - (xs - p[0, 0]) * (p[1, 1] - p[0, 1])) / area
        w0 = 1.0 - w1 - w2
        inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
        if not inside.any():
            continue
        z = w0 * cam[f[0], 2] + w1 * cam[f[1], 2] + w2 * cam[f[2], 2]
        sub = depth[y0 : y1 + 1, x0 : x1 + 1]
        closer = inside & (z < sub)
        if not closer.any():
            continue
        sub[closer] = z[closer]
        n = w0[..., None] * normals[f[0]] + w1[..., None] * normals[f[1]] + w2[..., None] * normals[f[2]]
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        # Two-sided so that a view from inside never shows black holes.
        lambert = np.abs(n @ lights.T) @ np.array([0.65, 0.3])
        shade[y0 : y1 + 1, x0 : x1 + 1][closer] = (0.18 + lambert[closer, None]) * base
    image = np.clip(shade, 0, 1).reshape(size, supersample, size, supersample, 3).mean(axis=(1, 3))
    return (image * 255 + 0.5).astype(np.uint8)


def render_sheet(vertices: np.ndarray, faces: np.ndarray, size: int = 360) -> np.ndarray:
    """Three views side by side: back of the hand, palm, and radial side."""
    views = (
        (np.array([0.0, -1.0, 0.0]), np.array([1.0, 0.0, 0.0])),
        (np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])),
        (np.array([0.3, -0.5, 1.0]), np.array([1.0, 0.0, 0.0])),
    )
    return np.concatenate([render_view(vertices, faces, d, u, size) for d, u in views], axis=1)


def main(argv: list[str] | None = None) -> int:
    import torch
    from PIL import Image

    from dytact_core.hands import load_hand_model

    parser = argparse.ArgumentParser(description="Render the procedural hand to PNG.")
    parser.add_argument("--out", type=Path, default=Path("docs"))
    parser.add_argument("--size", type=int, default=360)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    model = load_hand_model(side="right", kind="procedural", dtype=torch.float64)
    faces = model.faces.numpy()
    zeros = torch.zeros(1, 3, dtype=torch.float64)
    betas = torch.zeros(1, 10, dtype=torch.float64)
    rest = model(zeros, torch.zeros(1, 45, dtype=torch.float64), betas, zeros).vertices[0].numpy()
    Image.fromarray(render_sheet(rest, faces, args.size)).save(args.out / "hand_rest.png")
    grasp_pose = torch.as_tensor(grasp_pose_right(), dtype=torch.float64)[None]
    grasp = model(zeros, grasp_pose, betas, zeros).vertices[0].numpy()
    Image.fromarray(render_sheet(grasp, faces, args.size)).save(args.out / "hand_grasp.png")
    return 0


def grasp_pose_right() -> np.ndarray:
    """(45,) a power-grasp pose of the right procedural hand (fingers curled, thumb opposed)."""
    from dytact_core.hands.clamp import _procedural_frames

    frames = _procedural_frames("right")
    local = np.zeros((15, 3))  # per joint: flexion, abduction, twist (radians)
    curl = {1: 0.8, 2: 1.0, 3: 0.6, 4: 0.85, 5: 1.05, 6: 0.65, 7: 0.95, 8: 1.1, 9: 0.7, 10: 0.9, 11: 1.1, 12: 0.7}
    for joint, angle in curl.items():
        local[joint - 1, 0] = angle
    local[12] = (0.5, -0.15, 0.0)  # thumb CMC: across the palm, towards the fingers
    local[13, 0] = 0.45
    local[14, 0] = 0.55
    return np.einsum("jab,jb->ja", frames[1:], local).ravel()


if __name__ == "__main__":
    raise SystemExit(main())
