"""The realism ladder: the ways a real rig's inputs differ from a clean synthetic capture.

Every function here changes what a fit sees (training images, masks,
background plates, calibration, tracked hands, the object's texture) and
nothing of the ground truth. Each draws from its own random generator,
which :func:`streams` derives from the capture seed apart from the
subject, tracker and object-sample streams, so turning one option on
changes neither the scene nor the draws of another option.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

# One named stream per option; the order is fixed (appending keeps the earlier streams).
STREAMS = ("background", "masks", "read_noise", "exposure", "white_balance", "calibration", "tracker_events")


def streams(seed_sequence: np.random.SeedSequence) -> dict[str, np.random.Generator]:
    """Option name -> its own generator, children of `seed_sequence` in :data:`STREAMS` order."""
    return {name: np.random.default_rng(s) for name, s in zip(STREAMS, seed_sequence.spawn(len(STREAMS)))}


# ---------------------------------------------------------------------------
# Static, cluttered background
# ---------------------------------------------------------------------------
SKIN_RGB = np.array([0.80, 0.58, 0.46])  # the synthetic skin's base albedo (true_hand.skin_albedo)


def _smooth_field(height: int, width: int, cells: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) zero-mean, unit-std random field whose features are about min(H, W) / cells pixels wide."""
    import cv2

    side = min(height, width)
    gy = max(2, int(round(cells * height / side)))
    gx = max(2, int(round(cells * width / side)))
    coarse = rng.normal(size=(gy, gx)).astype(np.float32)
    field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    return (field - field.mean()) / max(field.std(), 1e-12)


def background_palette(object_colors: np.ndarray, rng: np.random.Generator, count: int = 10) -> np.ndarray:
    """(count + 4, 3) RGB in [0, 1]: random colours, two near the skin and two of the object.

    object_colors : (N, 3) RGB in [0, 1], albedos of the object's surface
    """
    import colorsys

    random = [colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.1, 0.8), rng.uniform(0.2, 0.95)) for _ in range(count)]
    skin = np.clip(SKIN_RGB + rng.normal(0.0, 0.05, (2, 3)), 0.0, 1.0)
    picks = np.asarray(object_colors, dtype=np.float64)[rng.integers(0, len(object_colors), 2)]
    obj = np.clip(picks + rng.normal(0.0, 0.04, (2, 3)), 0.0, 1.0)
    return np.concatenate([np.array(random), skin, obj])


def background_texture(height: int, width: int, palette: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float64 RGB in [0, 1]: a cluttered static scene behind the workspace.

    A shaded base colour, then rectangles, ellipses and striped patches of
    palette colours (each with its own mid-frequency texture), then an overall
    mid-frequency texture. Sizes are fractions of the image, so the clutter
    looks the same at any resolution; edges are hard here and antialiased by
    the renderer's box filter when drawn at the supersampled size.
    """
    import cv2

    side = min(height, width)
    base = palette[rng.integers(len(palette))] * rng.uniform(0.6, 1.0)
    img = base * (1.0 + 0.25 * _smooth_field(height, width, 2.0, rng))[..., None]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    for _ in range(int(rng.integers(14, 22))):
        kind = rng.choice(("rectangle", "ellipse", "stripes"))
        colour = palette[rng.integers(len(palette))]
        centre = (rng.uniform(0, width), rng.uniform(0, height))
        size = (rng.uniform(0.06, 0.4) * side, rng.uniform(0.06, 0.4) * side)
        angle = rng.uniform(0.0, 180.0)
        region = np.zeros((height, width), np.uint8)
        if kind == "ellipse":
            axes = (max(1, int(size[0] / 2)), max(1, int(size[1] / 2)))
            cv2.ellipse(region, (int(centre[0]), int(centre[1])), axes, angle, 0, 360, 1, thickness=-1)
        else:
            box = cv2.boxPoints((centre, size, angle))
            cv2.fillPoly(region, [np.round(box).astype(np.int32)], 1)
        inside = region.astype(bool)
        if not inside.any():
            continue
        paint = colour * (1.0 + 0.12 * _smooth_field(height, width, rng.uniform(4.0, 12.0), rng))[..., None]
        if kind == "stripes":
            other = palette[rng.integers(len(palette))]
            period = rng.uniform(0.03, 0.1) * side
            theta = rng.uniform(0.0, math.pi)
            phase = (xx * math.cos(theta) + yy * math.sin(theta)) / period
            paint = np.where((np.floor(phase) % 2 == 0)[..., None], paint, other)
        img[inside] = paint[inside]
    img *= (1.0 + 0.06 * _smooth_field(height, width, 24.0, rng))[..., None]
    return np.clip(img, 0.0, 1.0)


# ---------------------------------------------------------------------------
# Segmentation errors
# ---------------------------------------------------------------------------
def grow_or_shrink(mask: np.ndarray, radius: int) -> np.ndarray:
    """A 0/255 mask dilated (radius > 0) or eroded (radius < 0) by a disc of |radius| pixels.

    Exact Euclidean morphology: dilation adds every pixel within `radius` of
    the foreground; erosion removes every foreground pixel within |radius| of
    the background (the image border is not background, so a hand cut by the
    border stays cut there).
    """
    fg = mask > 0
    if radius == 0 or not fg.any() or fg.all():
        return mask.copy()
    if radius > 0:
        out = ndimage.distance_transform_edt(~fg) <= radius
    else:
        out = ndimage.distance_transform_edt(fg) > -radius
    return np.where(out, 255, 0).astype(np.uint8)


def _disc(shape: tuple[int, int], centre: tuple[int, int], radius: int) -> np.ndarray:
    yy, xx = np.ogrid[0:shape[0], 0:shape[1]]
    return (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius * radius


def blemish_radius(shape: tuple[int, int]) -> int:
    """Largest radius (pixels) of a hole or a blob: 2 px at 64 px, growing with the image."""
    return max(2, int(round(min(shape) / 32)))


def segmentation_errors(mask: np.ndarray, error_px: int, holes: int, blobs: int,
                        rng: np.random.Generator) -> np.ndarray:
    """A mask as a segmentation model might give it.

    mask : (H, W) uint8 0 / 255, exact
    error_px : N; the mask is eroded or dilated (equal chance) by a whole
        number of pixels drawn uniformly from 1..N (0: no boundary error)
    holes : discs of background punched inside the foreground
    blobs : discs of spurious foreground added in the background near it
    The random draws are the same in number whatever the mask holds.
    """
    out = mask.copy()
    if error_px > 0:
        sign = 1 if rng.random() < 0.5 else -1
        out = grow_or_shrink(out, sign * int(rng.integers(1, error_px + 1)))
    r_max = blemish_radius(mask.shape)
    near = 3 * r_max
    for _ in range(holes):
        r, pick = int(rng.integers(1, r_max + 1)), rng.random()
        # Centres deeper inside than the hole's radius, else any foreground pixel.
        depth = ndimage.distance_transform_edt(out > 0)
        cand = np.argwhere(depth > r) if (depth > r).any() else np.argwhere(depth > 0)
        _paint(out, cand, pick, r, 0)
    # Blobs gather around the foreground before any blob was added.
    fg = out > 0
    gap = ndimage.distance_transform_edt(~fg) if fg.any() else np.zeros(fg.shape)
    # A pixel clear of the foreground, the centre at most `near` from it.
    cand = np.argwhere((gap > 0) & (gap <= near))
    for _ in range(blobs):
        r, pick = int(rng.integers(1, r_max + 1)), rng.random()
        _paint(out, cand[gap[cand[:, 0], cand[:, 1]] > r + 1], pick, r, 255)
    return out


def _paint(mask: np.ndarray, candidates: np.ndarray, pick: float, radius: int, value: int) -> None:
    """Set a disc of `radius` around the candidate centre (K, 2) that `pick` in [0, 1) selects."""
    if not len(candidates):
        return
    y, x = candidates[min(int(pick * len(candidates)), len(candidates) - 1)]
    mask[_disc(mask.shape, (int(y), int(x)), radius)] = value


# ---------------------------------------------------------------------------
# Camera response: exposure, white balance, read noise, JPEG
# ---------------------------------------------------------------------------
def camera_gains(count: int, exposure_jitter: float, white_balance_jitter: float,
                 rng_exposure: np.random.Generator, rng_white_balance: np.random.Generator) -> np.ndarray:
    """(count, 3) per-camera RGB gains: an exposure gain in [1 - e, 1 + e] times per-channel
    white-balance gains in [1 - w, 1 + w] (uniform; no draw for an option that is 0)."""
    gains = np.ones((count, 3))
    if exposure_jitter > 0:
        gains *= rng_exposure.uniform(1 - exposure_jitter, 1 + exposure_jitter, (count, 1))
    if white_balance_jitter > 0:
        gains *= rng_white_balance.uniform(1 - white_balance_jitter, 1 + white_balance_jitter, (count, 3))
    return gains


def camera_response(image: np.ndarray, gain: np.ndarray, read_noise: float, jpeg_quality: int,
                    rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 as the camera delivers it: gains, Gaussian read noise, 8 bits, JPEG.

    image : (H, W, 3) uint8, the ideal image
    gain : (3,) RGB gains (exposure and white balance)
    read_noise : std of the additive noise in 1/255 units (0: none, no draw)
    jpeg_quality : 0 (none) or 1..100, encoded and decoded with OpenCV (4:2:0 chroma)
    """
    import cv2

    out = image
    if np.any(gain != 1.0) or read_noise > 0:
        x = image.astype(np.float64) * gain
        if read_noise > 0:
            x = x + rng.normal(0.0, read_noise, image.shape)
        out = np.clip(np.floor(x + 0.5), 0, 255).astype(np.uint8)
    if jpeg_quality:
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(out[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


# ---------------------------------------------------------------------------
# Calibration error
# ---------------------------------------------------------------------------
def random_rotations(count: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) rotation vectors: uniformly random axes, angles normal with std `sigma` (radians)."""
    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.normal(0.0, sigma, (count, 1))


def miscalibrated(cameras: list, rot_deg: float, transl_mm: float, rng: np.random.Generator) -> list:
    """The cameras as a calibration with error would give them.

    Each camera turns about its own centre by a random rotation (uniform
    axis, angle normal with std `rot_deg`) and its centre moves in a random
    direction by a distance normal with std `transl_mm` (so the RMS of the
    angle and of the shift are the stated values). Intrinsics are kept.
    """
    from scipy.spatial.transform import Rotation

    from dytact_core.cameras import Camera

    turns = Rotation.from_rotvec(random_rotations(len(cameras), math.radians(rot_deg), rng)).as_matrix()
    shifts = random_rotations(len(cameras), transl_mm * 1e-3, rng)  # a random direction times a normal length
    out = []
    for cam, dR, dc in zip(cameras, turns, shifts):
        R = dR @ cam.R
        centre = cam.center + dc
        out.append(Camera(cam.name, cam.K.copy(), R, -R @ centre, cam.width, cam.height))
    return out


# ---------------------------------------------------------------------------
# Tracker errors
# ---------------------------------------------------------------------------
def smooth_noise(frames: int, shape: tuple[int, ...], correlation_frames: float,
                 rng: np.random.Generator) -> np.ndarray:
    """(frames, *shape) Gaussian noise, unit std per entry, smooth over time.

    White noise filtered by a Gaussian of std `correlation_frames` frames
    (normalised to unit energy, so the marginal std stays 1); the filter
    runs over a longer draw, so the first and last frames are as smooth as
    the middle.
    """
    half = int(math.ceil(3 * correlation_frames))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / correlation_frames) ** 2)
    k /= np.sqrt((k * k).sum())
    white = rng.normal(size=(frames + 2 * half, *shape))
    return np.stack([np.tensordot(k, white[t:t + 2 * half + 1], axes=(0, 0)) for t in range(frames)])


def lost_frames(frames: int, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """(k,) sorted frames (never the first) where the tracker lost the hand, k = round(fraction (T - 1))."""
    k = int(round(fraction * (frames - 1)))
    return np.sort(rng.choice(np.arange(1, frames), size=k, replace=False)) if k else np.zeros(0, np.int64)


def swapped_pairs(frames: int, fraction: float, rng: np.random.Generator) -> list[int]:
    """Sorted first frames t of disjoint adjacent pairs (t, t + 1) that come out swapped.

    round(fraction (T - 1)) pairs are asked for; pairs are taken in a random
    order and skipped when they share a frame with one already taken.
    """
    want = int(round(fraction * (frames - 1)))
    taken: list[int] = []
    used: set[int] = set()
    for t in rng.permutation(frames - 1) if want else []:
        if len(taken) == want:
            break
        if t in used or t + 1 in used:
            continue
        taken.append(int(t))
        used |= {int(t), int(t) + 1}
    return sorted(taken)


# ---------------------------------------------------------------------------
# Plain objects
# ---------------------------------------------------------------------------
PLAIN_RGB = {"sphere": (0.15, 0.35, 0.85), "box": (0.1, 0.6, 0.3), "cylinder": (0.85, 0.15, 0.15),
             "mug": (0.93, 0.93, 0.95)}


def plain_albedo(name: str):
    """(P, 3) -> (P, 3) albedo of a plain, matte object: one colour (one of its checkerboard's),
    with a +-2% smooth variation over a few centimetres, as a real plain surface has."""
    colour = np.array(PLAIN_RGB[name])

    def albedo(p: np.ndarray) -> np.ndarray:
        wave = np.sin(np.einsum("pi,i->p", p, np.array([41.0, -23.0, 57.0])) + 0.7)
        return colour * (1.0 + 0.02 * wave)[:, None]

    return albedo
