"""The capture format: multi-view RGB frames, tracked MANO hands, an object
initialization and optional ground truth, in memory and on disk.

On disk a capture is a folder::

    capture.json             format name, version, counts, camera names, stamps (ns), meta
    cameras.json             calibration (dytact_core.cameras.save_cameras)
    images/<cam>/<t:06d>.png RGB images
    masks/<cam>/<t:06d>.png  optional foreground masks (0 / 255)
    mano.npz                 tracked MANO parameters, keys "<side>_<field>"
    object_init.ply          object initialization points (+ optional colours)
    backgrounds/<cam>.png    optional background plate per camera (the empty scene, RGB)
    gt.npz                   optional ground truth arrays
    gt/heldout_cameras.json  held-out cameras of the ground truth
    gt/heldout/<cam>/<t:06d>.png        held-out images
    gt/heldout_masks/<cam>/<t:06d>.png  held-out masks

Time stamps are integer nanoseconds. Arrays are written losslessly (PNG, npz
with the source dtype, PLY with doubles), so save and load round-trip
exactly, and the bytes written depend only on the capture (no time stamps
inside the zip members), so the same capture always gives the same files.
"""
from __future__ import annotations

import io
import json
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from dytact_core.cameras import Camera, load_cameras, save_cameras
from dytact_core.errors import CalibrationError, CaptureError, CaptureWarning
from dytact_core.paths import check_component, read_json_object

FORMAT_NAME = "dytact-capture"
FORMAT_VERSION = 1
SIDES = ("left", "right")
MANO_FIELDS = {"global_orient": 3, "hand_pose": 45, "betas": 10, "transl": 3}
_IN_MEMORY = "<in-memory capture>"
# A fixed date inside every zip member, so npz bytes never depend on the clock.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


# ---------------------------------------------------------------------------
# In-memory types
# ---------------------------------------------------------------------------
@dataclass
class ManoSequence:
    """MANO parameters of one hand over T frames (axis-angle, metres).

    Attributes
    ----------
    side : "left" | "right"
    global_orient : (T, 3) float
    hand_pose : (T, 45) float, 15 joints in MANO order
    betas : (T, 10) float
    transl : (T, 3) float
    """

    side: str
    global_orient: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(np.shape(self.global_orient)[0])

    def subset(self, frames: Sequence[int]) -> "ManoSequence":
        idx = np.asarray(frames, dtype=np.int64)
        return ManoSequence(self.side, *(np.asarray(getattr(self, k))[idx] for k in MANO_FIELDS))

    def validate(self, num_frames: int, where: str) -> None:
        """Raise CaptureError unless every field is a finite (T, n) array."""
        if self.side not in SIDES:
            raise CaptureError(f"{where}: field 'side' is {self.side!r}, expected one of {SIDES}")
        for key, width in MANO_FIELDS.items():
            arr = getattr(self, key)
            fname = f"{self.side}_{key}"
            if not isinstance(arr, np.ndarray) or arr.dtype.kind != "f":
                raise CaptureError(f"{where}: field {fname!r} must be a float array, got {type(arr).__name__} "
                                   f"{getattr(arr, 'dtype', '')}")
            if arr.shape != (num_frames, width):
                raise CaptureError(f"{where}: field {fname!r} has shape {arr.shape}, expected {(num_frames, width)}")
            bad = ~np.isfinite(arr)
            if bad.any():
                t, j = np.argwhere(bad)[0]
                raise CaptureError(
                    f"{where}: field {fname!r} has a non-finite value {arr[t, j]} at frame {t}, index {j}")


@dataclass
class Frame:
    """One synchronized multi-view frame.

    Attributes
    ----------
    stamp_ns : int, nanoseconds
    images : C x (H, W, 3) uint8 RGB, in camera order
    masks : C x (H, W) uint8 (0 background / 255 foreground), or None
    """

    stamp_ns: int
    images: list[np.ndarray]
    masks: list[np.ndarray] | None = None


@dataclass
class GroundTruth:
    """Exact ground truth of a synthetic capture.

    The true hands share the procedural model's topology, so per-vertex
    quantities are indexed by template vertex.

    Attributes
    ----------
    hand_vertices : side -> (T, V, 3) float64, true hand surface per frame (world)
    hand_faces : side -> (F, 3) int64
    object_vertices : (Vo, 3) float64 object mesh in its canonical frame
    object_faces : (Fo, 3) int64
    object_poses : (T, 4, 4) float64 object-to-world
    distance : side -> (T, V) float64, unsigned distance of each true hand vertex
        to the object surface (metres)
    mano : side -> ManoSequence, the true MANO-format parameters (the true hand is
        the model at these parameters plus per-vertex detail and soft tissue)
    heldout_cameras : Ch cameras for novel-view evaluation
    heldout_images : T x Ch x (H, W, 3) uint8
    heldout_masks : T x Ch x (H, W) uint8, or None
    tau : contact threshold (metres)
    """

    hand_vertices: dict[str, np.ndarray]
    hand_faces: dict[str, np.ndarray]
    object_vertices: np.ndarray
    object_faces: np.ndarray
    object_poses: np.ndarray
    distance: dict[str, np.ndarray]
    mano: dict[str, ManoSequence]
    heldout_cameras: list[Camera] = field(default_factory=list)
    heldout_images: list[list[np.ndarray]] = field(default_factory=list)
    heldout_masks: list[list[np.ndarray]] | None = None
    tau: float = 0.004

    @property
    def contact(self) -> dict[str, np.ndarray]:
        """side -> (T, V) bool, instantaneous contact d < tau."""
        return {s: d < self.tau for s, d in self.distance.items()}

    @property
    def contact_value(self) -> dict[str, np.ndarray]:
        """side -> (T, V) float64, c = 1 - min(d, tau) / tau."""
        return {s: 1.0 - np.minimum(d, self.tau) / self.tau for s, d in self.distance.items()}

    @property
    def accumulated(self) -> dict[str, np.ndarray]:
        """side -> (V,) float64, sum of the contact value over frames."""
        return {s: c.sum(axis=0) for s, c in self.contact_value.items()}

    @property
    def contact_frames(self) -> dict[str, np.ndarray]:
        """side -> (V,) int64, number of frames each vertex is in contact."""
        return {s: c.sum(axis=0).astype(np.int64) for s, c in self.contact.items()}

    def object_vertices_world(self, frame: int) -> np.ndarray:
        """(Vo, 3) object mesh vertices in world coordinates at `frame`."""
        pose = self.object_poses[frame]
        return self.object_vertices @ pose[:3, :3].T + pose[:3, 3]

    def subset(self, frames: Sequence[int], heldout: bool = True) -> "GroundTruth":
        idx = [int(i) for i in frames]
        return GroundTruth(
            hand_vertices={s: v[idx] for s, v in self.hand_vertices.items()},
            hand_faces=dict(self.hand_faces),
            object_vertices=self.object_vertices,
            object_faces=self.object_faces,
            object_poses=self.object_poses[idx],
            distance={s: d[idx] for s, d in self.distance.items()},
            mano={s: m.subset(idx) for s, m in self.mano.items()},
            heldout_cameras=list(self.heldout_cameras) if heldout else [],
            heldout_images=[self.heldout_images[i] for i in idx] if heldout and self.heldout_images else [],
            heldout_masks=[self.heldout_masks[i] for i in idx] if heldout and self.heldout_masks else None,
            tau=self.tau,
        )


@dataclass
class Capture:
    """A multi-view capture of hands manipulating an object.

    Attributes
    ----------
    cameras : C calibrated cameras
    frames : T frames, each with C images in camera order
    hands : side -> tracked ManoSequence (keys "left" / "right")
    object_points : (M, 3) float64 object initialization points (world, first frame)
    object_colors : (M, 3) uint8 RGB, or None
    gt : GroundTruth or None
    object_poses : (T, 4, 4) float64 object -> world pose per frame from the
        dataset (an importer's ``object_track.npz``), or None; the fit starts
        each frame's object pose from it where `object_pose_valid` is True.
        Only the motion relative to the first frame is used (the object
        points are in the world at the first frame)
    object_pose_valid : (T,) bool, or None with `object_poses`
    backgrounds : C x (H, W, 3) uint8 RGB, in camera order, or None: a background
        plate per camera, the image of the empty scene (the cameras do not move),
        the size of that camera's images
    meta : JSON-serializable dict (scenario, units, provenance)
    source : where the capture was loaded from (used in error messages)
    """

    cameras: list[Camera]
    frames: list[Frame]
    hands: dict[str, ManoSequence]
    object_points: np.ndarray
    object_colors: np.ndarray | None = None
    gt: GroundTruth | None = None
    object_poses: np.ndarray | None = None
    object_pose_valid: np.ndarray | None = None
    backgrounds: list[np.ndarray] | None = None
    meta: dict = field(default_factory=dict)
    source: str = field(default=_IN_MEMORY, compare=False, repr=False)

    # -- helpers for fitters -------------------------------------------------
    @property
    def num_frames(self) -> int:
        return len(self.frames)

    @property
    def num_cameras(self) -> int:
        return len(self.cameras)

    @property
    def stamps_ns(self) -> np.ndarray:
        """(T,) int64 frame time stamps in nanoseconds."""
        return np.array([f.stamp_ns for f in self.frames], dtype=np.int64)

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def images_array(self, frame: int) -> np.ndarray:
        """(C, H, W, 3) uint8 images of one frame; all cameras must share one size."""
        self._check_stackable(frame)
        return np.stack(self.frames[frame].images)

    def masks_array(self, frame: int) -> np.ndarray:
        """(C, H, W) uint8 masks of one frame; all cameras must share one size."""
        masks = self.frames[frame].masks
        if masks is None:
            raise CaptureError(f"{self.source}: field 'masks' of frame {frame} is None (capture has no masks)")
        self._check_stackable(frame)
        return np.stack(masks)

    def _check_stackable(self, frame: int) -> None:
        if not 0 <= frame < self.num_frames:
            raise CaptureError(f"{self.source}: field 'frame' is {frame}, capture has {self.num_frames} frames")
        sizes = {c.name: (c.height, c.width) for c in self.cameras}
        if len(set(sizes.values())) > 1:
            raise CaptureError(f"{self.source}: frame {frame} cannot be stacked, camera sizes differ: {sizes}")

    def subset(self, frames: Sequence[int] | None = None, cameras: Sequence[int | str] | None = None) -> "Capture":
        """A new capture with only the given frame indices and cameras (indices or names)."""
        fidx = list(range(self.num_frames)) if frames is None else [int(i) for i in frames]
        for i in fidx:
            if not 0 <= i < self.num_frames:
                raise CaptureError(f"{self.source}: field 'frames' has index {i}, capture has {self.num_frames} frames")
        if cameras is None:
            cidx = list(range(self.num_cameras))
        else:
            names = self.camera_names
            cidx = []
            for c in cameras:
                if isinstance(c, str):
                    if c not in names:
                        raise CaptureError(f"{self.source}: field 'cameras' names unknown camera {c!r}; have {names}")
                    cidx.append(names.index(c))
                elif 0 <= int(c) < self.num_cameras:
                    cidx.append(int(c))
                else:
                    raise CaptureError(f"{self.source}: field 'cameras' has index {c}, capture has {self.num_cameras}")
        new_frames = [
            Frame(
                stamp_ns=self.frames[i].stamp_ns,
                images=[self.frames[i].images[c] for c in cidx],
                masks=None if self.frames[i].masks is None else [self.frames[i].masks[c] for c in cidx],
            )
            for i in fidx
        ]
        return Capture(
            cameras=[self.cameras[c] for c in cidx],
            frames=new_frames,
            hands={s: m.subset(fidx) for s, m in self.hands.items()},
            object_points=self.object_points,
            object_colors=self.object_colors,
            gt=None if self.gt is None else self.gt.subset(fidx),
            object_poses=None if self.object_poses is None else self.object_poses[fidx],
            object_pose_valid=None if self.object_pose_valid is None else self.object_pose_valid[fidx],
            backgrounds=None if self.backgrounds is None else [self.backgrounds[c] for c in cidx],
            meta=dict(self.meta),
            source=self.source,
        )

    # -- validation ----------------------------------------------------------
    def validate(self) -> None:
        """Check the capture is complete and consistent.

        Raises
        ------
        CaptureError naming the file (or the in-memory field), the field and
        the value, for: no cameras or frames, camera counts that differ between
        frames, image or mask sizes that disagree with the calibration, stamps
        that do not strictly increase, non-finite or mis-shaped parameters.
        """
        src = self.source
        if not self.cameras:
            raise CaptureError(f"{src}/cameras.json: field 'cameras' is empty")
        if not self.frames:
            raise CaptureError(f"{src}/capture.json: field 'num_frames' is 0")
        names = self.camera_names
        if len(set(names)) != len(names):
            raise CaptureError(f"{src}/cameras.json: field 'name' has duplicates: {names}")
        # Camera names become folder names when the capture is saved.
        for i, name in enumerate(names):
            check_component(name, f"{src}/cameras.json", f"cameras[{i}].name", CaptureError)
        C = len(self.cameras)
        for t, fr in enumerate(self.frames):
            if len(fr.images) != C:
                raise CaptureError(f"{src}/images: frame {t} has {len(fr.images)} camera images, expected {C} "
                                   f"(field 'images', frame 0 has {len(self.frames[0].images)})")
            if fr.masks is not None and len(fr.masks) != C:
                raise CaptureError(f"{src}/masks: frame {t} has {len(fr.masks)} masks, expected {C}")
            for cam, img in zip(self.cameras, fr.images):
                _check_image(img, cam, f"{src}/images/{cam.name}/{t:06d}.png", rgb=True)
            if fr.masks is not None:
                for cam, m in zip(self.cameras, fr.masks):
                    _check_image(m, cam, f"{src}/masks/{cam.name}/{t:06d}.png", rgb=False)
        stamps = [fr.stamp_ns for fr in self.frames]
        for t, s in enumerate(stamps):
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
                raise CaptureError(f"{src}/capture.json: field 'stamps_ns' has non-integer value {s!r} at frame {t}")
            if s < 0:
                raise CaptureError(f"{src}/capture.json: field 'stamps_ns' has negative value {s} at frame {t}")
        for t in range(1, len(stamps)):
            if stamps[t] <= stamps[t - 1]:
                raise CaptureError(f"{src}/capture.json: field 'stamps_ns' does not increase at frame {t}: "
                                   f"{stamps[t - 1]} then {stamps[t]}")
        if not self.hands:
            raise CaptureError(f"{src}/mano.npz: field 'hands' is empty (need 'left' and/or 'right')")
        for side, seq in self.hands.items():
            if side != seq.side:
                raise CaptureError(f"{src}/mano.npz: hand stored under {side!r} has field 'side' = {seq.side!r}")
            seq.validate(self.num_frames, f"{src}/mano.npz")
        _check_points(self.object_points, self.object_colors, f"{src}/object_init.ply")
        if self.object_poses is not None or self.object_pose_valid is not None:
            _check_object_track(self.object_poses, self.object_pose_valid, self.num_frames, f"{src}/{OBJECT_TRACK}")
        if self.backgrounds is not None:
            _check_backgrounds(self.backgrounds, self.cameras, src)
        if self.gt is not None:
            _validate_gt(self.gt, self.num_frames, src)
        try:
            json.dumps(self.meta)
        except (TypeError, ValueError) as exc:
            raise CaptureError(f"{src}/capture.json: field 'meta' is not JSON-serializable ({exc})") from None


def _check_image(img: np.ndarray, cam: Camera, where: str, rgb: bool) -> None:
    want = (cam.height, cam.width, 3) if rgb else (cam.height, cam.width)
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
        raise CaptureError(f"{where}: field 'image' must be uint8, got {getattr(img, 'dtype', type(img).__name__)}")
    if img.shape != want:
        raise CaptureError(f"{where}: field 'image' has shape {img.shape}, but camera {cam.name!r} in "
                           f"cameras.json is {cam.width}x{cam.height} (expected shape {want})")


def _check_points(points: np.ndarray, colors: np.ndarray | None, where: str) -> None:
    if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind != "f":
        raise CaptureError(f"{where}: field 'points' must be a float (M, 3) array, got "
                           f"{getattr(points, 'shape', type(points).__name__)} {getattr(points, 'dtype', '')}")
    bad = ~np.isfinite(points)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise CaptureError(f"{where}: field 'points' has a non-finite value {points[i, j]} at point {i}")
    if colors is not None:
        if not isinstance(colors, np.ndarray) or colors.shape != points.shape or colors.dtype != np.uint8:
            raise CaptureError(f"{where}: field 'colors' must be uint8 {points.shape}, got "
                               f"{getattr(colors, 'shape', None)} {getattr(colors, 'dtype', None)}")


BACKGROUNDS = "backgrounds"  # optional: backgrounds/<cam>.png, one plate per training camera


def _check_backgrounds(plates: object, cameras: list[Camera], src: str) -> None:
    names = [c.name for c in cameras]
    if not isinstance(plates, (list, tuple)):
        raise CaptureError(f"{src}/{BACKGROUNDS}: field 'backgrounds' must be a list of one (H, W, 3) uint8 "
                           f"image per camera, got {type(plates).__name__}")
    if len(plates) != len(cameras):
        raise CaptureError(f"{src}/{BACKGROUNDS}: field 'backgrounds' has {len(plates)} images, expected "
                           f"{len(cameras)} (one per camera: {names})")
    for cam, img in zip(cameras, plates):
        where = f"{src}/{BACKGROUNDS}/{cam.name}.png"
        want = (cam.height, cam.width, 3)
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
            raise CaptureError(f"{where}: field 'backgrounds' of camera {cam.name!r} must be uint8 RGB, got "
                               f"{getattr(img, 'dtype', type(img).__name__)}")
        if img.shape != want:
            raise CaptureError(f"{where}: field 'backgrounds' of camera {cam.name!r} has shape {img.shape}, "
                               f"expected {want} (the camera is {cam.width}x{cam.height} in cameras.json)")


OBJECT_TRACK = "object_track.npz"  # optional: the dataset's per-frame object poses (importers write it)


def _check_object_track(poses: np.ndarray | None, valid: np.ndarray | None, T: int, where: str) -> None:
    if poses is None or valid is None:
        raise CaptureError(f"{where}: fields 'poses' and 'valid' come together, got only one")
    if np.shape(poses) != (T, 4, 4) or np.shape(valid) != (T,) or np.asarray(valid).dtype != bool:
        raise CaptureError(f"{where}: expected poses (T={T}, 4, 4) and bool valid (T,), got {np.shape(poses)} "
                           f"and {np.shape(valid)} {np.asarray(valid).dtype}")
    for t in np.flatnonzero(valid):
        P = poses[t]
        if not np.all(np.isfinite(P)) or not np.allclose(P[3], [0, 0, 0, 1]) or not np.allclose(
                P[:3, :3] @ P[:3, :3].T, np.eye(3), atol=1e-6) or np.linalg.det(P[:3, :3]) <= 0:
            raise CaptureError(f"{where}: field 'poses' at frame {t} is not a rigid transform: {P.tolist()}")


def _validate_gt(gt: GroundTruth, T: int, src: str) -> None:
    where = f"{src}/gt.npz"

    def finite(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
        arr = np.asarray(arr)
        if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
            raise CaptureError(f"{where}: field {name!r} has shape {arr.shape}, expected {shape} (None = any)")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise CaptureError(f"{where}: field {name!r} has non-finite values")

    finite("object_vertices", gt.object_vertices, (None, 3))
    finite("object_faces", gt.object_faces, (None, 3))
    finite("object_poses", gt.object_poses, (T, 4, 4))
    for side, verts in gt.hand_vertices.items():
        finite(f"{side}_hand_vertices", verts, (T, None, 3))
        V = verts.shape[1]
        finite(f"{side}_hand_faces", gt.hand_faces[side], (None, 3))
        finite(f"{side}_distance", gt.distance[side], (T, V))
        gt.mano[side].validate(T, where)
    for i, cam in enumerate(gt.heldout_cameras):
        check_component(cam.name, f"{src}/gt/heldout_cameras.json", f"cameras[{i}].name", CaptureError)
    if gt.heldout_images and len(gt.heldout_images) != T:
        raise CaptureError(f"{where}: field 'heldout_images' has {len(gt.heldout_images)} frames, expected {T}")
    for t, imgs in enumerate(gt.heldout_images):
        if len(imgs) != len(gt.heldout_cameras):
            raise CaptureError(f"{where}: field 'heldout_images' frame {t} has {len(imgs)} views, "
                               f"expected {len(gt.heldout_cameras)}")
        for cam, img in zip(gt.heldout_cameras, imgs):
            _check_image(img, cam, f"{src}/gt/heldout/{cam.name}/{t:06d}.png", rgb=True)


# ---------------------------------------------------------------------------
# Deterministic file writers / readers
# ---------------------------------------------------------------------------
def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write a deflated npz readable by np.load whose bytes do not depend on the clock."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=6)


def read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    # zipfile raises NotImplementedError for an unknown compression and
    # RuntimeError for an encrypted member; zlib and EOF errors for torn data.
    except (OSError, ValueError, EOFError, NotImplementedError, RuntimeError, zipfile.BadZipFile,
            zlib.error) as exc:
        raise CaptureError(f"{path}: not a readable npz file ({type(exc).__name__}: {exc})") from None


def write_png(path: Path, image: np.ndarray) -> None:
    """image : (H, W, 3) uint8 RGB or (H, W) uint8."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    data = image[..., ::-1] if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(data), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise CaptureError(f"{path}: PNG encoding failed for an image of shape {image.shape}")
    path.write_bytes(buf.tobytes())


_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"
_EXTENSION_FORMAT = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}
# JPEG markers without a length field (TEM, RST0-7), and the SOFn markers (all of C0-CF but
# DHT C4, JPG C8 and DAC CC), whose segment starts with precision, height, width.
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_header(data: bytes) -> tuple[str, int, int] | None:
    """(format, width, height) that PNG or JPEG bytes declare, read from the header without decoding.

    PNG: the IHDR chunk, which the signature must be followed by. JPEG:
    the first start-of-frame segment before the scan data. None for
    other bytes, or a header that declares no size (or a size of 0).
    """
    if data.startswith(_PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return ("PNG", width, height) if width and height else None
    if not data.startswith(_JPEG_MAGIC):
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before them
            return None
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                return None
            height, width = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
            return ("JPEG", width, height) if width and height else None
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None


def read_image_bytes(path: Path, what: str = "image") -> tuple[bytes, str, int, int]:
    """(bytes, format, width, height) of a PNG or JPEG file, checked before anything decodes it.

    The size comes from the header (:func:`image_header`), so a caller can
    refuse a file whose size it knows to be wrong before decoding (a few
    hundred KB of PNG can declare 20000 x 20000 pixels, 1.2 GB decoded).
    Bytes of another format than the file name says (JPEG bytes in
    ``000001.png``) are read with a :class:`CaptureWarning` naming the file:
    a PNG is lossless and a JPEG is not, so the pixels may not be what the
    writer meant.

    Raises CaptureError naming the file when it is missing, or is neither
    PNG nor JPEG with a readable header (`what` names what was expected).
    """
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    data = path.read_bytes()
    header = image_header(data)
    if header is None:
        raise CaptureError(f"{path}: not a readable {what} (no PNG or JPEG header with a size; "
                           f"first bytes {data[:8]!r})")
    kind, width, height = header
    named = _EXTENSION_FORMAT.get(path.suffix.lower())
    if named is not None and named != kind:
        warnings.warn(f"{path}: the file holds {kind} data, not {named} as its name says; read as {kind}"
                      + (" (lossy compression: the pixels may differ from the original)" if kind == "JPEG" else ""),
                      CaptureWarning, stacklevel=3)
    return data, kind, width, height


def read_png(path: Path, rgb: bool, camera: Camera | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB if `rgb` else (H, W) uint8.

    A PNG in another form is converted with a :class:`CaptureWarning` that
    names the file and each conversion: 16-bit values are scaled to 8 bits
    (rounded value / 257), an alpha channel is dropped, grey is copied to
    R, G and B for an image, colour is converted to grey for a mask.
    Palette and 1-, 2- or 4-bit PNGs are expanded to 8 bits without loss
    and without a warning. With `camera`, a file whose header declares
    another size than the camera's is refused before it is decoded.
    """
    import cv2

    data, kind, width, height = read_image_bytes(path, "PNG image")
    if camera is not None and (width, height) != (camera.width, camera.height):
        declared = (height, width, 3) if rgb else (height, width)
        expected = (camera.height, camera.width, 3) if rgb else (camera.height, camera.width)
        raise CaptureError(f"{path}: field 'image' has shape {declared} (its {kind} header), but camera "
                           f"{camera.name!r} in cameras.json is {camera.width}x{camera.height} (expected shape "
                           f"{expected}); not decoded")
    # cv2 returns None on undecodable bytes after the header.
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable PNG image")
    converted = []
    if img.dtype == np.uint16:
        img = np.rint(img / 257.0).astype(np.uint8)
        converted.append("16-bit values scaled to 8 bits")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
        converted.append("alpha channel dropped")
    if rgb and img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
        converted.append("grey copied to R, G and B")
    elif not rgb and img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
        converted.append("colour converted to grey")
    if converted:
        warnings.warn(f"{path}: {'image' if rgb else 'mask'} converted on load ({'; '.join(converted)})",
                      CaptureWarning, stacklevel=2)
    return np.ascontiguousarray(img[..., ::-1]) if rgb else img


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
    "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
    "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8",
}


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY: double x, y, z and optional uchar red, green, blue.

    points : (M, 3) float; colors : (M, 3) uint8 or None
    """
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(points), dtype=fields)
    for i, k in enumerate("xyz"):
        rec[k] = points[:, i]
    if colors is not None:
        for i, k in enumerate(("red", "green", "blue")):
            rec[k] = colors[:, i]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {'double' if t == '<f8' else 'uchar'} {k}" for k, t in fields]
    header.append("end_header")
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + rec.tobytes())


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the vertex element of a PLY point cloud (binary little-endian or ascii).

    Returns
    -------
    points : (M, 3) float64
    colors : (M, 3) uint8 or None (when the file has no red/green/blue)
    """
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise CaptureError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    body_start = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props, in_vertex, elements_before = None, 0, [], False, False
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            in_vertex = len(parts) > 1 and parts[1] == "vertex"
            if in_vertex:
                if len(parts) != 3 or not parts[2].isdigit():
                    raise CaptureError(f"{path}: header line {line.strip()!r}: the vertex count must be "
                                       "an integer >= 0")
                count = int(parts[2])
            elif not props:
                elements_before = True
        elif parts[0] == "property" and in_vertex:
            if len(parts) > 1 and parts[1] == "list":
                raise CaptureError(f"{path}: field 'vertex' has a list property {parts[-1]!r}, not supported")
            if len(parts) != 3:
                raise CaptureError(f"{path}: header line {line.strip()!r}: expected 'property TYPE NAME'")
            if parts[1] not in _PLY_TYPES:
                raise CaptureError(f"{path}: field {parts[2]!r} has unknown PLY type {parts[1]!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    names = [p[0] for p in props]
    if elements_before or not {"x", "y", "z"} <= set(names):
        raise CaptureError(f"{path}: field 'vertex' must come first and hold x, y, z; has {names}")
    if fmt == "binary_little_endian":
        dtype = np.dtype([(k, "<" + t) for k, t in props])
        if len(raw) - body_start < dtype.itemsize * count:
            raise CaptureError(f"{path}: field 'vertex' is truncated: {count} vertices declared, "
                               f"{(len(raw) - body_start) // dtype.itemsize} present")
        rec = np.frombuffer(raw, dtype=dtype, count=count, offset=body_start)
        cols = {k: rec[k] for k in names}
    elif fmt == "ascii":
        # loadtxt allocates `count` rows up front: a count no file of this size can hold is refused first.
        body = raw[body_start:]
        lines = body.count(b"\n") + (1 if body and not body.endswith(b"\n") else 0)
        if count > lines:
            raise CaptureError(f"{path}: field 'vertex' is truncated: {count} vertices declared, the file has "
                               f"{lines} lines after the header")
        try:
            table = np.loadtxt(io.BytesIO(raw[body_start:]), ndmin=2, max_rows=count)
        except ValueError as exc:
            raise CaptureError(f"{path}: field 'vertex' has unparsable ascii rows ({exc})") from None
        if table.shape != (count, len(names)):
            raise CaptureError(f"{path}: field 'vertex' has shape {table.shape}, expected {(count, len(names))}")
        cols = {k: table[:, i] for i, k in enumerate(names)}
    else:
        raise CaptureError(f"{path}: field 'format' is {fmt!r}, expected binary_little_endian or ascii")
    points = np.stack([cols[k].astype(np.float64) for k in "xyz"], axis=1)
    colors = None
    if {"red", "green", "blue"} <= set(names):
        colors = np.stack([cols[k] for k in ("red", "green", "blue")], axis=1).astype(np.uint8)
    return points, colors


# ---------------------------------------------------------------------------
# save / load
# ---------------------------------------------------------------------------
def save_capture(capture: Capture, directory: str | Path) -> Path:
    """Validate `capture` and write it to `directory` (created; existing files are overwritten)."""
    capture.validate()
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "num_frames": capture.num_frames,
        "num_cameras": capture.num_cameras,
        "camera_names": capture.camera_names,
        "stamps_ns": [int(s) for s in capture.stamps_ns],
        "hands": sorted(capture.hands),
        "has_masks": capture.frames[0].masks is not None,
        "has_gt": capture.gt is not None,
        "num_object_points": int(len(capture.object_points)),
        "meta": capture.meta,
    }
    (root / "capture.json").write_text(json.dumps(header, indent=1, sort_keys=True))
    save_cameras(capture.cameras, root / "cameras.json")
    for t, fr in enumerate(capture.frames):
        for c, cam in enumerate(capture.cameras):
            write_png(root / "images" / cam.name / f"{t:06d}.png", fr.images[c])
            if fr.masks is not None:
                write_png(root / "masks" / cam.name / f"{t:06d}.png", fr.masks[c])
    mano = {f"{s}_{k}": getattr(m, k) for s, m in capture.hands.items() for k in MANO_FIELDS}
    write_npz(root / "mano.npz", mano)
    write_ply(root / "object_init.ply", capture.object_points, capture.object_colors)
    if capture.object_poses is not None:
        write_npz(root / OBJECT_TRACK, {"poses": np.asarray(capture.object_poses, dtype=np.float64),
                                        "valid": np.asarray(capture.object_pose_valid, dtype=bool)})
    if capture.backgrounds is not None:
        for cam, plate in zip(capture.cameras, capture.backgrounds):
            write_png(root / BACKGROUNDS / f"{cam.name}.png", plate)
    if capture.gt is not None:
        _save_gt(capture.gt, root)
    return root


def _save_gt(gt: GroundTruth, root: Path) -> None:
    arrays: dict[str, np.ndarray] = {
        "tau": np.array(gt.tau, dtype=np.float64),
        "object_vertices": gt.object_vertices,
        "object_faces": gt.object_faces,
        "object_poses": gt.object_poses,
    }
    for side in gt.hand_vertices:
        arrays[f"{side}_hand_vertices"] = gt.hand_vertices[side]
        arrays[f"{side}_hand_faces"] = gt.hand_faces[side]
        arrays[f"{side}_distance"] = gt.distance[side]
        # Derived, stored for tools that read gt.npz without this package.
        arrays[f"{side}_accumulated"] = gt.accumulated[side]
        arrays[f"{side}_contact_frames"] = gt.contact_frames[side]
        for k in MANO_FIELDS:
            arrays[f"{side}_mano_{k}"] = getattr(gt.mano[side], k)
    write_npz(root / "gt.npz", arrays)
    (root / "gt").mkdir(exist_ok=True)
    save_cameras(gt.heldout_cameras, root / "gt" / "heldout_cameras.json")
    for t, imgs in enumerate(gt.heldout_images):
        for c, cam in enumerate(gt.heldout_cameras):
            write_png(root / "gt" / "heldout" / cam.name / f"{t:06d}.png", imgs[c])
            if gt.heldout_masks is not None:
                write_png(root / "gt" / "heldout_masks" / cam.name / f"{t:06d}.png", gt.heldout_masks[t][c])


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# The form of each header field, checked before anything is read by it.
_HEADER_FIELDS = (
    ("num_frames", lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    ("num_cameras", lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    ("camera_names", lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v), "a list of names"),
    ("stamps_ns", lambda v: isinstance(v, list) and all(_is_int(x) and x >= 0 for x in v),
     "a list of integer nanoseconds >= 0"),
    ("hands", lambda v: isinstance(v, list) and all(x in SIDES for x in v), f"a list of sides from {list(SIDES)}"),
    ("has_masks", lambda v: isinstance(v, bool), "true or false"),
    ("has_gt", lambda v: isinstance(v, bool), "true or false"),
    ("meta", lambda v: isinstance(v, dict), "an object"),
)


def _read_header(root: Path) -> dict:
    path = root / "capture.json"
    header = read_json_object(path, CaptureError)
    if header.get("format") != FORMAT_NAME:
        raise CaptureError(f"{path}: field 'format' is {header.get('format')!r}, expected {FORMAT_NAME!r}")
    if header.get("version") != FORMAT_VERSION:
        raise CaptureError(f"{path}: field 'version' is {header.get('version')!r}; this reader knows "
                           f"version {FORMAT_VERSION}")
    for key in ("num_frames", "num_cameras", "camera_names", "stamps_ns", "hands", "has_masks", "has_gt"):
        if key not in header:
            raise CaptureError(f"{path}: field {key!r} is missing")
    for key, ok, expected in _HEADER_FIELDS:
        if key in header and not ok(header[key]):
            raise CaptureError(f"{path}: field {key!r} is {str(header[key])[:80]!r}, expected {expected}")
    if len(header["stamps_ns"]) != header["num_frames"]:
        raise CaptureError(f"{path}: field 'stamps_ns' has {len(header['stamps_ns'])} entries, "
                           f"field 'num_frames' is {header['num_frames']}")
    return header


def _load_cameras(path: Path) -> list[Camera]:
    """The cameras of `path`, their names checked before any becomes a folder name."""
    try:
        cameras = load_cameras(path)
    except CalibrationError as exc:
        raise CaptureError(str(exc)) from None
    for i, cam in enumerate(cameras):
        check_component(cam.name, str(path), f"cameras[{i}].name", CaptureError)
    return cameras


def _mano_from(arrays: dict[str, np.ndarray], side: str, prefix: str, path: Path) -> ManoSequence:
    vals = {}
    for k in MANO_FIELDS:
        key = f"{side}_{prefix}{k}"
        if key not in arrays:
            raise CaptureError(f"{path}: field {key!r} is missing (have {sorted(arrays)})")
        vals[k] = arrays[key]
    return ManoSequence(side=side, **vals)


def load_capture(directory: str | Path, load_gt: bool = True) -> Capture:
    """Read and validate a capture folder written by :func:`save_capture`.

    Raises CaptureError naming the file, field and value for missing files,
    an unknown format or version, and every check of :meth:`Capture.validate`.
    """
    root = Path(directory)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture folder does not exist")
    header = _read_header(root)
    cameras = _load_cameras(root / "cameras.json")
    names = [c.name for c in cameras]
    if names != list(header["camera_names"]):
        raise CaptureError(f"{root}/capture.json: field 'camera_names' is {header['camera_names']}, "
                           f"but cameras.json has {names}")
    frames = []
    for t, stamp in enumerate(header["stamps_ns"]):
        images = _read_frame_dir(root / "images", cameras, t, rgb=True)
        masks = _read_frame_dir(root / "masks", cameras, t, rgb=False) if header["has_masks"] else None
        frames.append(Frame(stamp_ns=stamp, images=images, masks=masks))
    mano_path = root / "mano.npz"
    arrays = read_npz(mano_path)
    hands = {side: _mano_from(arrays, side, "", mano_path) for side in header["hands"]}
    points, colors = read_ply(root / "object_init.ply")
    gt = _load_gt(root, len(frames)) if header["has_gt"] and load_gt else None
    poses = valid = None
    if (root / OBJECT_TRACK).is_file():
        track = read_npz(root / OBJECT_TRACK)
        for key in ("poses", "valid"):
            if key not in track:
                raise CaptureError(f"{root / OBJECT_TRACK}: field {key!r} is missing (have {sorted(track)})")
        poses, valid = track["poses"], track["valid"]
    # Optional, so found by its folder: then every camera needs its plate.
    plates = [read_png(root / BACKGROUNDS / f"{n}.png", rgb=True) for n in names] \
        if (root / BACKGROUNDS).is_dir() else None
    capture = Capture(cameras=cameras, frames=frames, hands=hands, object_points=points,
                      object_colors=colors, gt=gt, object_poses=poses, object_pose_valid=valid,
                      backgrounds=plates, meta=header.get("meta", {}), source=str(root))
    capture.validate()
    return capture


def _read_frame_dir(base: Path, cameras: list[Camera], t: int, rgb: bool) -> list[np.ndarray]:
    out = []
    for cam in cameras:
        folder = base / cam.name
        if not folder.is_dir():
            raise CaptureError(f"{folder}: folder is missing (camera {cam.name!r})")
        out.append(read_png(folder / f"{t:06d}.png", rgb, cam))
    return out


def _load_gt(root: Path, T: int) -> GroundTruth:
    path = root / "gt.npz"
    arrays = read_npz(path)
    for key in ("tau", "object_vertices", "object_faces", "object_poses"):
        if key not in arrays:
            raise CaptureError(f"{path}: field {key!r} is missing")
    if arrays["tau"].shape != () or arrays["tau"].dtype.kind not in "fiu" or not np.isfinite(arrays["tau"]):
        raise CaptureError(f"{path}: field 'tau' must be one finite number, got {arrays['tau']!r}")
    sides = [s for s in SIDES if f"{s}_hand_vertices" in arrays]
    for side in sides:
        for key in ("hand_faces", "distance"):
            if f"{side}_{key}" not in arrays:
                raise CaptureError(f"{path}: field {side + '_' + key!r} is missing")
    cams = _load_cameras(root / "gt" / "heldout_cameras.json")
    heldout = [_read_frame_dir(root / "gt" / "heldout", cams, t, rgb=True) for t in range(T)]
    has_masks = (root / "gt" / "heldout_masks").is_dir()
    heldout_masks = ([_read_frame_dir(root / "gt" / "heldout_masks", cams, t, rgb=False)
                      for t in range(T)] if has_masks and cams else None)
    return GroundTruth(
        hand_vertices={s: arrays[f"{s}_hand_vertices"] for s in sides},
        hand_faces={s: arrays[f"{s}_hand_faces"] for s in sides},
        object_vertices=arrays["object_vertices"],
        object_faces=arrays["object_faces"],
        object_poses=arrays["object_poses"],
        distance={s: arrays[f"{s}_distance"] for s in sides},
        mano={s: _mano_from(arrays, s, "mano_", path) for s in sides},
        heldout_cameras=cams,
        heldout_images=heldout if cams else [],
        heldout_masks=heldout_masks,
        tau=float(arrays["tau"]),
    )


@dataclass
class Tracking:
    """What a hand tracker and an object source give a live rig, from a capture folder: per-frame stamps, the
    tracked MANO hands and the object initialization (no images read)."""

    stamps_ns: np.ndarray  # (T,) int64
    hands: dict[str, ManoSequence]
    object_points: np.ndarray  # (M, 3) float64
    object_colors: np.ndarray | None
    source: str


def load_tracking(directory: str | Path) -> Tracking:
    """The header, ``mano.npz`` and ``object_init.ply`` of capture folder `directory` (what ``dytact import``
    writes), checked as :func:`load_capture` checks them; CaptureError naming the file and field otherwise."""
    root = Path(directory)
    if not root.is_dir():
        raise CaptureError(f"{root}: capture folder does not exist")
    header = _read_header(root)
    mano_path = root / "mano.npz"
    arrays = read_npz(mano_path)
    hands = {side: _mano_from(arrays, side, "", mano_path) for side in header["hands"]}
    for side, seq in hands.items():
        seq.validate(header["num_frames"], f"{mano_path}: hand {side!r}")
    points, colors = read_ply(root / "object_init.ply")
    _check_points(points, colors, str(root / "object_init.ply"))
    return Tracking(np.asarray(header["stamps_ns"], dtype=np.int64), hands, points, colors, str(root))
