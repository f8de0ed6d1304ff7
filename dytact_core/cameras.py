"""Pinhole cameras in the OpenCV convention (x right, y down, z forward).

This is ROS's optical frame. Extrinsics are world-to-camera: a world point
X maps to camera coordinates R @ X + t. Pixel centres sit at integer + 0.5,
as in gsplat, so pixel (0, 0) covers [0, 1) x [0, 1).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from dytact_core.errors import CalibrationError

_ROT_TOL = 1e-5


def _as_matrix(value, shape: tuple[int, ...], name: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: field {name!r} is not numeric: {value!r}") from None
    if arr.shape != shape:
        raise CalibrationError(f"{where}: field {name!r} has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{where}: field {name!r} has non-finite values: {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Camera:
    """A calibrated, distortion-free pinhole camera.

    Attributes
    ----------
    name : str
    K : (3, 3) float64 intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    R : (3, 3) float64 world-to-camera rotation
    t : (3,) float64 world-to-camera translation
    width, height : int image size in pixels
    """

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    where: str = field(default="camera", compare=False, repr=False)

    def __post_init__(self) -> None:
        where = f"{self.where} {self.name!r}"
        K = _as_matrix(self.K, (3, 3), "K", where)
        R = _as_matrix(self.R, (3, 3), "R", where)
        t = _as_matrix(self.t, (3,), "t", where)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(
                f"{where}: field 'K' has non-positive focal length fx={K[0, 0]}, fy={K[1, 1]}"
            )
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise CalibrationError(f"{where}: field 'K' is not upper triangular with K[2] = [0, 0, 1]: {K.tolist()}")
        orth_err = float(np.abs(R @ R.T - np.eye(3)).max())
        if orth_err > _ROT_TOL or np.linalg.det(R) < 0:
            raise CalibrationError(
                f"{where}: field 'R' is not a rotation (|R R^T - I| = {orth_err:.3g}, det = {np.linalg.det(R):.3g})"
            )
        for key in ("width", "height"):
            val = getattr(self, key)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val <= 0:
                raise CalibrationError(f"{where}: field {key!r} must be a positive integer, got {val!r}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- derived quantities -------------------------------------------------
    @property
    def viewmat(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    # -- projection ---------------------------------------------------------
    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """points : (..., 3) world -> (..., 3) camera coordinates."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.R.T + self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Parameters
        ----------
        points : (..., 3) world coordinates

        Returns
        -------
        uv : (..., 2) continuous pixel coordinates (pixel centres at +0.5)
        depth : (...,) camera z; points with depth <= 0 get uv = nan
        """
        pc = self.world_to_camera(points)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = pc @ self.K.T
            uv = proj[..., :2] / proj[..., 2:3]
        uv[z <= 0] = np.nan
        return uv, z

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`project`: uv (..., 2) and depth (...,) -> world (..., 3)."""
        uv = np.asarray(uv, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        homo = np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1)
        rays = homo @ np.linalg.inv(self.K).T
        pc = rays * depth[..., None]
        return (pc - self.t) @ self.R

    # -- serialization ------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> "Camera":
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: camera entry must be an object, got {str(d)[:80]!r}")
        missing = [k for k in ("name", "width", "height", "K", "R", "t") if k not in d]
        if missing:
            raise CalibrationError(f"{where}: camera entry is missing field(s) {missing}")
        return cls(
            name=str(d["name"]), K=d["K"], R=d["R"], t=d["t"],
            width=d["width"], height=d["height"], where=where,
        )


def intrinsics(fov_x_deg: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with square pixels, a horizontal field of view and a centred principal point."""
    if not 0 < fov_x_deg < 180:
        raise CalibrationError(f"intrinsics: field 'fov_x_deg' must be in (0, 180), got {fov_x_deg}")
    f = 0.5 * width / np.tan(np.deg2rad(fov_x_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def look_at(
    name: str,
    eye: Sequence[float],
    target: Sequence[float],
    K: np.ndarray,
    width: int,
    height: int,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> Camera:
    """A camera at `eye` looking at `target`; image 'up' is as close to `up` as possible."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    z = target - eye
    if np.linalg.norm(z) < 1e-12:
        raise CalibrationError(f"look_at {name!r}: eye and target coincide at {eye.tolist()}")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # y down in the image
    R = np.stack([x, y, z])  # rows: camera axes in world
    return Camera(name=name, K=K, R=R, t=-R @ eye, width=width, height=height)


def dome_rig(
    n: int,
    radius: float,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    width: int = 256,
    height: int = 256,
    fov_x_deg: float = 30.0,
    elevation_deg: tuple[float, float] = (15.0, 60.0),
    prefix: str = "cam",
    start: int = 0,
    phase_deg: float = 0.0,
) -> list[Camera]:
    """`n` cameras on a hemisphere dome around `target`, all looking at it.

    Cameras spiral in azimuth (golden angle) and spread evenly in elevation
    within `elevation_deg`, so any subset of consecutive cameras covers the
    dome. Names are f"{prefix}{start + i}".
    """
    if n <= 0:
        raise CalibrationError(f"dome_rig: field 'n' must be positive, got {n}")
    if radius <= 0:
        raise CalibrationError(f"dome_rig: field 'radius' must be positive, got {radius}")
    target = np.asarray(target, dtype=np.float64)
    K = intrinsics(fov_x_deg, width, height)
    lo, hi = np.deg2rad(elevation_deg)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    cams = []
    for i in range(n):
        el = lo + (hi - lo) * (i + 0.5) / n
        az = np.deg2rad(phase_deg) + i * golden
        eye = target + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cams.append(look_at(f"{prefix}{start + i}", eye, target, K, width, height))
    return cams


def save_cameras(cameras: Sequence[Camera], path: str | Path) -> None:
    """Write cameras to a JSON file: {"cameras": [camera dicts]}."""
    Path(path).write_text(json.dumps({"cameras": [c.to_dict() for c in cameras]}, indent=1))


def load_cameras(path: str | Path) -> list[Camera]:
    """Read cameras written by :func:`save_cameras`; errors name the file and field."""
    from dytact_core.paths import read_json_object

    path = Path(path)
    data = read_json_object(path, CalibrationError, missing="camera file does not exist")
    if not isinstance(data.get("cameras"), list):
        raise CalibrationError(f"{path}: expected an object with a 'cameras' list")
    cams = [Camera.from_dict(d, where=f"{path}: cameras[{i}]") for i, d in enumerate(data["cameras"])]
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise CalibrationError(f"{path}: camera names are not unique: {names}")
    return cams
