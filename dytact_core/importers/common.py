"""Pieces every importer shares: MANO PCA, camera conventions, lens undistortion,
resizing, object initialisation from a mesh, and reading the source files.

Conventions of the capture format (what the importers convert to):

* cameras are pinhole, world-to-camera, OpenCV axes (x right, y down, z
  forward), with pixel centres at integer + 0.5 (so pixel (0, 0) covers
  [0, 1) x [0, 1), as in gsplat);
* MANO poses are full axis-angle relative to the flat hand (the model's
  ``flat_hand_mean=True``), translations in metres;
* quaternions in the importers are named by their order: xyzw (scipy,
  DexYCB, HO-Cap) or wxyz (COLMAP, BRICS).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from dytact_core.cameras import Camera
from dytact_core.errors import CaptureError, ConfigError, DytactError, HandModelError
from dytact_core.paths import read_json_object

# A flip of the camera's y and z axes: OpenGL (y up, z backward) <-> OpenCV (y down, z forward).
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


# ---------------------------------------------------------------------------
# MANO
# ---------------------------------------------------------------------------
def pca_to_axis_angle(pca: np.ndarray, components: np.ndarray, mean: np.ndarray | None) -> np.ndarray:
    """(T, 45) full axis-angle of joints 1..15 from (T, n) PCA coefficients.

    ``aa = pca @ components[:n] + mean``. Pass the model file's ``hands_mean``
    as `mean` for data fitted with ``flat_hand_mean=False`` (DexYCB), and None
    for ``flat_hand_mean=True`` (HO-Cap, MANUS), whose mean is zero.
    """
    pca = np.asarray(pca, dtype=np.float64)
    components = np.asarray(components, dtype=np.float64)
    n = pca.shape[-1]
    if components.ndim != 2 or components.shape[1] != 45 or components.shape[0] < n:
        raise HandModelError(f"MANO: hands_components has shape {components.shape}, need at least ({n}, 45)")
    aa = pca @ components[:n]
    return aa if mean is None else aa + np.asarray(mean, dtype=np.float64)


def axis_angle_to_pca(aa: np.ndarray, components: np.ndarray, mean: np.ndarray | None, n: int = 45) -> np.ndarray:
    """Inverse of :func:`pca_to_axis_angle` (least squares when n < 45): (T, 45) -> (T, n)."""
    aa = np.asarray(aa, dtype=np.float64)
    rel = aa if mean is None else aa - np.asarray(mean, dtype=np.float64)
    comps = np.asarray(components, dtype=np.float64)[:n]  # [n, 45]
    sol, *_ = np.linalg.lstsq(comps.T, rel.T, rcond=None)
    return sol.T


def mano_components(side: str, mano_dir: str | Path | None, what: str) -> tuple[np.ndarray, np.ndarray, Path]:
    """(hands_components (45, 45), hands_mean (45,), file) of the official MANO file for `side`.

    Raises HandModelError saying the MANO files are needed when they cannot
    be found: PCA poses cannot be converted without them.
    """
    from dytact_core.hands.mano import load_mano_data, resolve_mano_path

    try:
        path = resolve_mano_path(side, mano_dir)
        data = load_mano_data(path, side)
    except HandModelError as exc:
        raise HandModelError(f"{what}: the official MANO model files are needed to turn its PCA hand poses "
                             f"into axis-angle (pass --mano-dir DIR or set DYTACT_MANO_DIR): {exc}") from None
    return data.hands_components, data.hands_mean, path


def shift_mano_frame(R: np.ndarray, t: np.ndarray, global_orient: np.ndarray, transl: np.ndarray,
                     root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MANO global_orient (T, 3) and transl (T, 3) after moving the world by X -> R X + t.

    MANO rotates about the rest root joint `root` (T, 3) or (3,), J_0(betas),
    and adds transl last: v = Rg (x - J0) + J0 + transl.
    """
    Rg = Rotation.from_matrix(R) * Rotation.from_rotvec(global_orient)
    new_transl = (root + transl) @ R.T + t - root
    return Rg.as_rotvec(), new_transl


# ---------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------
def invert_rigid(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R^T, -R^T t): camera-to-world <-> world-to-camera."""
    R = np.asarray(R, dtype=np.float64)
    return R.T.copy(), -R.T @ np.asarray(t, dtype=np.float64)


def opengl_to_opencv(R_c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation of an OpenGL camera (y up, z back) as an OpenCV camera's."""
    return np.asarray(R_c2w, dtype=np.float64) @ GL_TO_CV


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotations (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotations (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    return quat_xyzw_to_matrix(q[..., [1, 2, 3, 0]])


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float, centre_at_integer: bool = True) -> np.ndarray:
    """K in the capture's convention (pixel centres at integer + 0.5).

    centre_at_integer : the source puts pixel centres at integer coordinates
        (OpenCV, librealsense, COLMAP's OPENCV model as used by the toolkits),
        so the principal point moves by half a pixel.
    """
    shift = 0.5 if centre_at_integer else 0.0
    return np.array([[fx, 0.0, cx + shift], [0.0, fy, cy + shift], [0.0, 0.0, 1.0]], dtype=np.float64)


def opencv_matrix(K: np.ndarray) -> np.ndarray:
    """The same intrinsics with pixel centres at integers (what cv2 expects)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


_NAME_BAD = re.compile(r"[^A-Za-z0-9_]")


def camera_name(source: str) -> str:
    """A capture camera name (a ROS topic token) for a source camera name or serial."""
    name = _NAME_BAD.sub("_", str(source))
    return name if name[:1].isalpha() else f"cam_{name}"


# ---------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------
def image_size(path: Path) -> tuple[int, int]:
    """(width, height) a JPEG or PNG declares in its header, without decoding it."""
    from dytact_core.capture import read_image_bytes

    _, _, width, height = read_image_bytes(path)
    return width, height


def _decode(path: Path, size: tuple[int, int] | None, flags: int) -> np.ndarray:
    """Decode a JPEG or PNG, refused before decoding when its header declares another (width, height) than `size`."""
    import cv2

    from dytact_core.capture import read_image_bytes

    data, kind, width, height = read_image_bytes(path)
    if size is not None and (width, height) != tuple(size):
        raise CaptureError(f"{path}: image is {width}x{height} (its {kind} header), expected {size[0]}x{size[1]}; "
                           "not decoded")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise CaptureError(f"{path}: not a readable image")
    return img


def read_color(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a JPEG or PNG; with `size` (width, height), a file of another size is refused
    before decoding."""
    import cv2

    return np.ascontiguousarray(_decode(path, size, cv2.IMREAD_COLOR)[..., ::-1])


def read_grey(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) uint8 of a grey (or label) PNG; `size` as for :func:`read_color`."""
    import cv2

    return _decode(path, size, cv2.IMREAD_GRAYSCALE)


def undistort(image: np.ndarray, K: np.ndarray, dist: Sequence[float], mask: bool = False) -> np.ndarray:
    """Resample a view of a distorted lens to the pinhole camera with the same K.

    image : (H, W, 3) or (H, W) uint8; K : (3, 3) in the capture's convention;
    dist : OpenCV coefficients (k1, k2, p1, p2[, k3...]); mask : nearest
    neighbour and 0 / 255 output instead of bilinear.
    """
    import cv2

    dist = np.asarray(dist, dtype=np.float64)
    if not np.any(dist):
        return image
    h, w = image.shape[:2]
    Kcv = opencv_matrix(K)
    map1, map2 = cv2.initUndistortRectifyMap(Kcv, dist, None, Kcv, (w, h), cv2.CV_32FC1)
    out = cv2.remap(image, map1, map2, cv2.INTER_NEAREST if mask else cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.where(out > 127, 255, 0).astype(np.uint8) if mask else out


def target_size(width: int, height: int, scale: float | None, resolution: tuple[int, int] | None) -> tuple[int, int]:
    """Output (width, height) for --scale or --resolution (at most one)."""
    if scale is not None and resolution is not None:
        raise ConfigError("import: give --scale or --resolution, not both")
    if resolution is not None:
        w, h = (int(v) for v in resolution)
        if w < 8 or h < 8:
            raise ConfigError(f"import: field '--resolution' is {w}x{h}, expected at least 8x8")
        return w, h
    if scale is None:
        return width, height
    if not (np.isfinite(scale) and 0 < scale <= 1):
        raise ConfigError(f"import: field '--scale' is {scale!r}, expected a number in (0, 1]")
    return max(8, int(round(width * scale))), max(8, int(round(height * scale)))


def resize_camera(cam: Camera, width: int, height: int) -> Camera:
    """The camera at another image size (rows 0 and 1 of K scaled)."""
    if (width, height) == (cam.width, cam.height):
        return cam
    K = cam.K.copy()
    K[0] *= width / cam.width
    K[1] *= height / cam.height
    return Camera(name=cam.name, K=K, R=cam.R, t=cam.t, width=width, height=height)


def resize_image(image: np.ndarray, width: int, height: int, mask: bool = False) -> np.ndarray:
    """Area-averaged downsampling (a mask is thresholded back to 0 / 255)."""
    import cv2

    if image.shape[1] == width and image.shape[0] == height:
        return image
    out = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return np.where(out > 127, 255, 0).astype(np.uint8) if mask else out


# ---------------------------------------------------------------------------
# Object initialisation from a mesh
# ---------------------------------------------------------------------------
@dataclass
class ObjectTrack:
    """The object's mesh and its per-frame poses from the dataset (optional fit inputs).

    vertices : (V, 3) mesh in its own frame (metres); faces : (F, 3) int64
    poses : (T, 4, 4) object-to-world per imported frame (identity where not valid)
    valid : (T,) bool, the dataset has a pose for that frame
    mesh_file : the source mesh, for provenance
    """

    vertices: np.ndarray
    faces: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    mesh_file: str


def load_mesh(path: Path) -> Any:
    """A trimesh.Trimesh of an OBJ / PLY (textures kept), with a clear error when unreadable."""
    import trimesh

    if not path.is_file():
        raise CaptureError(f"{path}: object mesh file is missing")
    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as exc:  # any parse failure of a foreign file: name it
        raise CaptureError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        raise CaptureError(f"{path}: mesh has no faces or non-finite vertices")
    return mesh


def _texture_image(visual: Any) -> np.ndarray | None:
    material = getattr(visual, "material", None)
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    return np.asarray(image.convert("RGB"), dtype=np.uint8)


def sample_mesh(mesh: Any, count: int, pose: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (count, 3) on the mesh surface moved by `pose` (4, 4), and their colours.

    Faces are drawn by area; the colour is the texture's texel at the point's
    UV (nearest, V pointing up as in OBJ) where the mesh has a texture, else
    the interpolated vertex colours where it has those, else None.
    """
    rng = np.random.default_rng(seed)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    tri = verts[faces]  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise CaptureError("object mesh: every face has zero area")
    face = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)  # [N, 3]
    points = np.einsum("nk,nkc->nc", bary, tri[face])
    colors = None
    visual = mesh.visual
    uv = getattr(visual, "uv", None)
    image = _texture_image(visual) if uv is not None else None
    if image is not None and len(uv) == len(verts):
        uvp = np.einsum("nk,nkc->nc", bary, np.asarray(uv, dtype=np.float64)[faces[face]]) % 1.0
        h, w = image.shape[:2]
        col = np.clip(np.floor(uvp[:, 0] * w), 0, w - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - uvp[:, 1]) * h), 0, h - 1).astype(np.int64)
        colors = image[row, col]
    elif getattr(visual, "kind", None) == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3]
        colors = np.clip(np.einsum("nk,nkc->nc", bary, vc[faces[face]]) + 0.5, 0, 255).astype(np.uint8)
    pose = np.asarray(pose, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3], colors


# ---------------------------------------------------------------------------
# Source files
# ---------------------------------------------------------------------------
def read_yaml(path: Path) -> dict:
    """A YAML mapping (safe loader), with the file named in every error."""
    import yaml

    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path}: not valid YAML ({exc})") from None
    except RecursionError:  # PyYAML composes nested collections recursively
        raise CaptureError(f"{path}: not valid YAML (nested too deeply to parse)") from None
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: expected a mapping, got {type(data).__name__}")
    return data


def read_json(path: Path) -> dict:
    """A JSON object, with the file named in every error."""
    return read_json_object(path, CaptureError)


def read_npy_arrays(path: Path, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Arrays of an .npz (the given keys) or an .npy (key ''), never unpickling objects."""
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    try:
        if path.suffix == ".npy":
            return {"": np.load(path, allow_pickle=False)}
        with np.load(path, allow_pickle=False) as z:
            names = list(z.files)
            missing = [k for k in (keys or ()) if k not in names]
            if missing:
                raise CaptureError(f"{path}: field {missing[0]!r} is missing (have {names}); "
                                   "unknown layout version")
            return {k: z[k] for k in (keys or names)}
    except DytactError:
        raise
    except Exception as exc:  # a damaged or pickled array file: name it
        raise CaptureError(f"{path}: not a readable numpy file ({type(exc).__name__}: {exc})") from None


def require(data: dict, keys: Sequence[str], path: Path, what: str = "layout") -> None:
    """Raise CaptureError naming the first missing key (an unknown layout version)."""
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: expected a mapping with fields {list(keys)}, got {str(data)[:80]!r}; "
                           f"unknown {what} version")
    missing = [k for k in keys if k not in data]
    if missing:
        raise CaptureError(f"{path}: field {missing[0]!r} is missing (have {sorted(data)}); "
                           f"unknown {what} version")


def numbers(value: Any, shape: tuple[int, ...], path: Path, field: str) -> np.ndarray:
    """`value` as a finite float64 array of `shape`, else CaptureError naming the field."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{path}: field {field!r} is not numeric: {str(value)[:80]!r}") from None
    if arr.size == int(np.prod(shape)):
        arr = arr.reshape(shape)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise CaptureError(f"{path}: field {field!r} is {str(value)[:80]!r}, expected {int(np.prod(shape))} "
                           f"finite numbers {shape}")
    return arr


def listed(value: Any, path: Path, field: str) -> list:
    """`value` if it is a list, else CaptureError naming the field (a string would iterate by character)."""
    if not isinstance(value, list):
        raise CaptureError(f"{path}: field {field!r} is {str(value)[:80]!r}, expected a list")
    return value


def integer(value: Any, path: Path, field: str, minimum: int = 0) -> int:
    """`value` as an int >= `minimum` (an integral number or its text), else CaptureError naming the field."""
    number: int | None = None
    if isinstance(value, bool):
        pass  # YAML reads `yes` as True: not a count
    elif isinstance(value, (int, np.integer)):
        number = int(value)
    elif isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer():
        number = int(value)
    elif isinstance(value, str) and re.fullmatch(r"\s*[+-]?\d{1,18}\s*", value):
        number = int(value)
    if number is None or number < minimum:
        raise CaptureError(f"{path}: field {field!r} is {str(value)[:80]!r}, expected an integer >= {minimum}")
    return number


def parse_frames(text: str | None, num_frames: int, where: str) -> list[int] | None:
    """'a:b' (b exclusive, either may be empty) -> frame indices; None -> None."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(-?\d*)\s*:\s*(-?\d*)\s*", str(text))
    if not m:
        raise ConfigError(f"{where}: field '--frames' is {text!r}, expected a:b (b exclusive)")
    a = int(m.group(1)) if m.group(1) else 0
    b = int(m.group(2)) if m.group(2) else num_frames
    frames = list(range(num_frames))[a:b]
    if len(frames) < 1:
        raise ConfigError(f"{where}: field '--frames' is {text!r}, which selects no frame of {num_frames}")
    return frames


def longest_run(valid: np.ndarray) -> list[int]:
    """Indices of the longest run of consecutive True values (the first one on ties)."""
    best, start = (0, 0), None
    for i, v in enumerate(list(valid) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return list(range(*best))


def select_cameras(available: Sequence[str], wanted: Sequence[str] | None, where: Path) -> list[str]:
    """The requested cameras (names or indices) in the order given, all of them by default."""
    if not wanted:
        return list(available)
    out = []
    for w in wanted:
        w = str(w)
        if w in available:
            out.append(w)
        elif w.isdigit() and int(w) < len(available):
            out.append(available[int(w)])
        else:
            raise CaptureError(f"{where}: camera {w!r} is not in the sequence (serials {list(available)})")
    return out


def frame_stamps(count: int, fps: float) -> list[int]:
    """Integer nanosecond stamps of `count` frames at `fps`, starting at 0."""
    if not (np.isfinite(fps) and fps > 0):
        raise ConfigError(f"import: field '--fps' is {fps!r}, expected a number > 0")
    return [int(round(i * 1e9 / fps)) for i in range(count)]
