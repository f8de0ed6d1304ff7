"""Loss terms of the DyTact fit and their paper weights.

L = L_c + 100 L_d + 0.005 L_n + 0.01 L_p + 1 L_s + 0.1 L_i with
L_c = 0.8 L1 + 0.2 (1 - SSIM). Images are channel-last [B, H, W, D] like
the rasterizer's outputs (a single [H, W, D] image is accepted too). Every
function returns a 0-d tensor connected to its inputs' graph, also when its
selection is empty (then it is 0), so a fitter can always add it.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from dytact_core.errors import ConfigError

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float32) -> Tensor:  # [size, size]
    """Normalised separable Gaussian window (3DGS: 11 x 11, sigma 1.5)."""
    if size < 1 or size % 2 == 0:
        raise ConfigError(f"gaussian_window: size must be odd and positive, got {size}")
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).to(dtype)


def _as_batch(img: Tensor, name: str) -> Tensor:
    if img.ndim == 3:
        img = img[None]
    if img.ndim != 4:
        raise ConfigError(f"{name}: expected [B, H, W, D] or [H, W, D], got {tuple(img.shape)}")
    return img


def ssim_map(
    img1: Tensor,  # [B, H, W, D]
    img2: Tensor,  # [B, H, W, D]
    window_size: int = 11,
    sigma: float = 1.5,
    padding: str = "same",
) -> Tensor:
    """Per-pixel, per-channel SSIM with a Gaussian window.

    padding="same" zero-pads like 3DGS's training loss and returns
    [B, H, W, D]; padding="valid" keeps only windows inside the image
    (scikit-image's mean) and returns [B, H - w + 1, W - w + 1, D].
    """
    img1, img2 = _as_batch(img1, "ssim"), _as_batch(img2, "ssim")
    if img1.shape != img2.shape:
        raise ConfigError(f"ssim: image shapes differ: {tuple(img1.shape)} vs {tuple(img2.shape)}")
    if padding not in ("same", "valid"):
        raise ConfigError(f"ssim: padding must be 'same' or 'valid', got {padding!r}")
    # The window is the outer product of a 1D Gaussian, so the 2D blur is a
    # column pass then a row pass (2 w instead of w^2 products per pixel; zero
    # padding commutes with it), and the blurred maps go through one call.
    g = gaussian_window(window_size, sigma, torch.float64).sum(dim=1).to(img1)
    if padding == "same":
        return _SSIMSame.apply(img1, img2, g)
    x, y = img1, img2
    return _ssim_from_blurred(_blur(torch.cat([x, y, x * x, y * y, x * y], dim=-1), g, 0), x.shape[-1])[0]


def _blur(stack: Tensor, g: Tensor, pad: int) -> Tensor:  # [B, H, W, c] -> blurred per channel
    """Column then row pass of the 1D window `g` over each channel. The images stay
    channels-last in memory, where the depthwise convolutions run several times
    faster on CPU and the elementwise steps around them read contiguous memory."""
    c, w = stack.shape[-1], g.shape[0]
    nchw = stack.contiguous().permute(0, 3, 1, 2)  # channels-last strides
    out = F.conv2d(nchw, g.view(1, 1, -1, 1).expand(c, 1, w, 1), padding=(pad, 0), groups=c)
    out = F.conv2d(out, g.view(1, 1, 1, -1).expand(c, 1, 1, w), padding=(0, pad), groups=c)
    return out.permute(0, 2, 3, 1).contiguous()


def _ssim_from_blurred(blurred: Tensor, d: int) -> tuple[Tensor, tuple[Tensor, ...]]:
    """SSIM from the blurred (x, y, x^2, y^2, xy) [..., 5 d], and the factors of its
    fraction (2 mu1 mu2 + C1, 2 s12 + C2, mu1^2 + mu2^2 + C1, s11 + s22 + C2, mu1, mu2)."""
    mu1, mu2, e11, e22, e12 = blurred.split(d, dim=-1)
    a1 = 2 * mu1 * mu2 + SSIM_C1
    a2 = 2 * (e12 - mu1 * mu2) + SSIM_C2
    b1 = mu1 * mu1 + mu2 * mu2 + SSIM_C1
    b2 = (e11 - mu1 * mu1) + (e22 - mu2 * mu2) + SSIM_C2
    return (a1 * a2) / (b1 * b2), (a1, a2, b1, b2, mu1, mu2)


class _SSIMSame(torch.autograd.Function):
    """SSIM with zero "same" padding and its backward written out.

    With zero "same" padding and a symmetric window the blur is its own
    adjoint, so the gradient is the blur of the per-pixel gradients of the
    blurred maps: dL/dx = B(g_mu1) + 2 x B(g_e11) + y B(g_e12) (and alike for
    y). Three blurred maps per image instead of autograd's backward through
    five, and no graph of the elementwise steps.
    """

    @staticmethod
    def forward(ctx, x, y, g):  # [B, H, W, D] each, g [w]
        d, pad = x.shape[-1], g.shape[0] // 2
        ssim, parts = _ssim_from_blurred(_blur(torch.cat([x, y, x * x, y * y, x * y], dim=-1), g, pad), d)
        ctx.save_for_backward(x, y, g, ssim, *parts)
        return ssim

    @staticmethod
    def backward(ctx, grad):
        x, y, g, ssim, a1, a2, b1, b2, mu1, mu2 = ctx.saved_tensors
        need_x, need_y = ctx.needs_input_grad[:2]
        den = b1 * b2
        g_a1, g_a2 = grad * a2 / den, grad * a1 / den
        g_b1, g_b2 = -grad * ssim / b1, -grad * ssim / b2
        # a2 = 2 s12 + C2, b2 = s11 + s22 + C2; s11 = e11 - mu1^2, s12 = e12 - mu1 mu2.
        g_e12 = 2 * g_a2
        g_mu1 = 2 * mu2 * g_a1 + 2 * mu1 * g_b1 - 2 * mu1 * g_b2 - mu2 * g_e12
        g_mu2 = 2 * mu1 * g_a1 + 2 * mu2 * g_b1 - 2 * mu2 * g_b2 - mu1 * g_e12
        maps = ([g_mu1] if need_x else []) + ([g_mu2] if need_y else []) + [g_b2, g_e12]
        blurred = _blur(torch.cat(maps, dim=-1), g, g.shape[0] // 2).split(x.shape[-1], dim=-1)
        b_e, b_e12 = blurred[-2], blurred[-1]
        gx = blurred[0] + 2 * x * b_e + y * b_e12 if need_x else None
        gy = blurred[-3] + 2 * y * b_e + x * b_e12 if need_y else None
        return gx, gy, None


def _mask_weights(mask: Tensor | None, like: Tensor) -> Tensor | None:
    if mask is None:
        return None
    if mask.ndim == like.ndim - 1:
        mask = mask[..., None]
    if mask.ndim == 3 and like.ndim == 4:
        mask = mask[None]
    if mask.shape[:-1] != like.shape[:-1] or mask.shape[-1] not in (1, like.shape[-1]):
        raise ConfigError(f"mask shape {tuple(mask.shape)} does not match image shape {tuple(like.shape)}")
    return mask.to(like.dtype).expand_as(like)


def _weighted_mean(values: Tensor, weights: Tensor | None) -> Tensor:
    if weights is None:
        return values.mean()
    return (values * weights).sum() / weights.sum().clamp_min(1.0)


def l1_loss(render: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean |render - target| over pixels and channels, over the mask's pixels if given."""
    render, target = _as_batch(render, "l1_loss"), _as_batch(target, "l1_loss")
    if render.shape != target.shape:
        raise ConfigError(f"l1_loss: image shapes differ: {tuple(render.shape)} vs {tuple(target.shape)}")
    return _weighted_mean((render - target).abs(), _mask_weights(mask, render))


def photometric_loss(
    render: Tensor,  # [B, H, W, D]
    target: Tensor,  # [B, H, W, D]
    mask: Tensor | None = None,  # [B, H, W] or [B, H, W, 1], 1 = foreground
    lambda_dssim: float = 0.2,
) -> Tensor:
    """L_c = (1 - lambda) L1 + lambda (1 - SSIM) (3DGS), both averaged over `mask`'s pixels.

    The SSIM map is computed on the full images (so windows see their
    context) and only its averaging is masked.
    """
    render, target = _as_batch(render, "photometric_loss"), _as_batch(target, "photometric_loss")
    weights = _mask_weights(mask, render)
    l1 = l1_loss(render, target, mask)
    dssim = 1.0 - _weighted_mean(ssim_map(render, target), weights)
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * dssim


def distortion_loss(distortion: Tensor, mask: Tensor | None = None) -> Tensor:  # [C, H, W, 1]
    """L_d: mean of the rasterizer's per-pixel distortion sum_ij w_i w_j |z_i - z_j|."""
    distortion = _as_batch(distortion, "distortion_loss")
    return _weighted_mean(distortion, _mask_weights(mask, distortion))


def mask_loss(alphas: Tensor, mask: Tensor, weights: Tensor | None = None) -> Tensor:  # [C, H, W, 1] each
    """Mean |alpha - mask| over all pixels: the rendered silhouette against the capture's
    foreground mask; with `weights`, each pixel's term times its weight (0 skips it)."""
    alphas, mask = _as_batch(alphas, "mask_loss"), _as_batch(mask, "mask_loss")
    if alphas.shape != mask.shape:
        raise ConfigError(f"mask_loss: shapes differ: {tuple(alphas.shape)} vs {tuple(mask.shape)}")
    err = (alphas - mask.to(alphas.dtype)).abs()
    if weights is not None:
        weights = _as_batch(weights, "mask_loss")
        if weights.shape != err.shape:
            raise ConfigError(f"mask_loss: weights {tuple(weights.shape)} do not match {tuple(err.shape)}")
        err = err * weights.to(err.dtype)
    return err.mean()


def depth_to_normals(depth: Tensor, K: Tensor) -> Tensor:  # [H, W, 1] or [C, H, W, 1]; [3, 3] or [C, 3, 3]
    """Camera-frame normals from a depth map by central differences of back-projected points.

    Pixel (x, y) back-projects to depth * K^-1 (x + 0.5, y + 0.5, 1).
    The normal is normalize(dP/dy x dP/dx), which faces the camera
    (negative z for a fronto-parallel plane) as the rasterizer's normals
    do. The one-pixel border, where a central difference is undefined, is
    zero (2DGS).

    Returns (..., H, W, 3), batched like `depth`.
    """
    single = depth.ndim == 3
    if single:
        depth = depth[None]
    if depth.ndim != 4 or depth.shape[-1] != 1:
        raise ConfigError(f"depth_to_normals: depth must be [H, W, 1] or [C, H, W, 1], got {tuple(depth.shape)}")
    c, h, w, _ = depth.shape
    K = K.to(depth)
    if K.shape == (3, 3):
        K = K.expand(c, 3, 3)
    if K.shape != (c, 3, 3):
        raise ConfigError(f"depth_to_normals: K must be [3, 3] or [{c}, 3, 3], got {tuple(K.shape)}")
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=depth.dtype, device=depth.device) + 0.5,
        torch.arange(w, dtype=depth.dtype, device=depth.device) + 0.5,
        indexing="ij",
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1)  # [H, W, 3]
    rays = torch.einsum("cij,hwj->chwi", torch.linalg.inv(K), pix)
    points = rays * depth  # [C, H, W, 3]
    normals = torch.zeros_like(points)
    if h >= 3 and w >= 3:
        d_dy = points[:, 2:, 1:-1] - points[:, :-2, 1:-1]
        d_dx = points[:, 1:-1, 2:] - points[:, 1:-1, :-2]
        n = torch.linalg.cross(d_dy, d_dx, dim=-1)
        normals[:, 1:-1, 1:-1] = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return normals[0] if single else normals


def normal_consistency_loss(
    normals: Tensor,  # [C, H, W, 3] rendered (alpha-weighted) normals
    depth: Tensor,  # [C, H, W, 1] rendered depth
    alphas: Tensor,  # [C, H, W, 1]
    Ks: Tensor,  # [C, 3, 3]
    viewmats: Tensor | None = None,  # [C, 4, 4], given when `normals` are in the world frame
) -> Tensor:
    """L_n (2DGS): mean over pixels of 1 - <n_rendered, alpha * n_from_depth>.

    As in 2DGS, the depth normal is weighted by the (detached) alpha, so
    transparent pixels pull nothing, and the depth normals carry gradient to
    the depth. `normals` are camera-frame unless `viewmats` is given, in
    which case they are rotated from world to camera first.
    """
    normals, depth, alphas = (_as_batch(t, "normal_consistency_loss") for t in (normals, depth, alphas))
    c, h, w, _ = normals.shape
    if normals.shape[-1] != 3 or depth.shape != (c, h, w, 1) or alphas.shape != (c, h, w, 1):
        raise ConfigError(
            "normal_consistency_loss: expected normals [C, H, W, 3], depth and alphas [C, H, W, 1], got "
            f"{tuple(normals.shape)}, {tuple(depth.shape)}, {tuple(alphas.shape)}"
        )
    if viewmats is not None:
        if viewmats.shape != (c, 4, 4):
            raise ConfigError(f"normal_consistency_loss: viewmats must be [{c}, 4, 4], got {tuple(viewmats.shape)}")
        normals = torch.einsum("cij,chwj->chwi", viewmats[:, :3, :3].to(normals), normals)
    from_depth = depth_to_normals(depth, Ks) * alphas.detach()
    return (1.0 - (normals * from_depth).sum(dim=-1)).mean()


def _select(values: Tensor, mask: Tensor | None, name: str) -> Tensor:
    if mask is None:
        return values
    if mask.shape != values.shape[:1] or mask.dtype != torch.bool:
        raise ConfigError(f"{name}: mask must be bool [{values.shape[0]}], got {mask.dtype} {tuple(mask.shape)}")
    return values[mask]


def _mean_or_zero(values: Tensor, source: Tensor) -> Tensor:
    return values.mean() if values.numel() else source.sum() * 0.0


def visible_from_radii(radii: Tensor) -> Tensor:  # [C, N] -> [N]
    """Surfels visible in at least one camera (radius > 0)."""
    if radii.ndim != 2:
        raise ConfigError(f"visible_from_radii: radii must be [C, N], got {tuple(radii.shape)}")
    return (radii > 0).any(dim=0)


def position_regularizer(
    local_means: Tensor,  # [N, 3]
    visible: Tensor | None = None,  # [N] bool
    threshold: float = 1.0,
) -> Tensor:
    """L_p = mean(relu(|x_local| - threshold)) over visible hand surfels (GaussianAvatars)."""
    if local_means.ndim != 2 or local_means.shape[1] != 3:
        raise ConfigError(f"position_regularizer: local_means must be [N, 3], got {tuple(local_means.shape)}")
    sel = _select(local_means, visible, "position_regularizer")
    return _mean_or_zero(F.relu(sel.norm(dim=-1) - threshold), local_means)


def scale_regularizer(
    local_log_scales: Tensor,  # [N, 2]
    visible: Tensor | None = None,  # [N] bool
    threshold: float = 0.6,
) -> Tensor:
    """L_s = mean(relu(exp(s_local) - threshold)) over visible hand surfels and both axes."""
    if local_log_scales.ndim != 2 or local_log_scales.shape[1] != 2:
        raise ConfigError(f"scale_regularizer: local_log_scales must be [N, 2], got {tuple(local_log_scales.shape)}")
    sel = _select(local_log_scales, visible, "scale_regularizer")
    return _mean_or_zero(F.relu(torch.exp(sel) - threshold), local_log_scales)


def isotropy_loss(
    scales: Tensor,  # [N, 2] world scales
    mask: Tensor | None = None,  # [N] bool, surfels in contact voxels
    ratio: float = 0.4,
) -> Tensor:
    """L_i = mean((min(s') / max(s') - ratio)^2) over the masked surfels (DyTact, tau_s = 0.4)."""
    if scales.ndim != 2 or scales.shape[1] != 2:
        raise ConfigError(f"isotropy_loss: scales must be [N, 2], got {tuple(scales.shape)}")
    sel = _select(scales, mask, "isotropy_loss")
    r = sel.min(dim=-1).values / sel.max(dim=-1).values.clamp_min(1e-12)
    return _mean_or_zero((r - ratio) ** 2, scales)


def mesh_vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:  # [V, 3], [F, 3] -> [V, 3]
    """Unit vertex normals: the area-weighted sum of the faces' normals (outward for
    counter-clockwise faces, as the hand meshes are wound). Differentiable."""
    tri = vertices[faces]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    out = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), n.repeat_interleave(3, dim=0))
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def penetration_loss(
    points: Tensor,  # [M, 3] object surfel centres, world
    vertices: Tensor,  # [V, 3] posed hand mesh
    normals: Tensor,  # [V, 3] its outward unit vertex normals
    radius: float,
    scale: float,
    margin: float = 0.0,
    weights: Tensor | None = None,  # [M] per-point weights (no gradient), e.g. opacities
) -> Tensor:
    """Mean depth beyond `margin` of object points inside the hand, over the points
    within `radius` of it.

    A point's signed distance is its offset from the nearest hand vertex along
    that vertex's outward normal; negative means inside the skin. Skin gives
    way where it presses on an object, so the template mesh may sink `margin`
    metres into it unpenalised. Depths are in units of `scale` (the contact
    threshold), so 1 means tau deep; with `weights`, each point's depth is
    multiplied by its weight before the mean. The
    nearest vertex is found without gradient; the loss moves the points and
    the mesh apart along the normal. Points deeper than `radius` are not
    judged (the nearest vertex may then be on the far side of a finger).
    """
    if points.ndim != 2 or points.shape[1] != 3 or vertices.shape != normals.shape:
        raise ConfigError(f"penetration_loss: expected points [M, 3] and matching vertices/normals [V, 3], got "
                          f"{tuple(points.shape)}, {tuple(vertices.shape)}, {tuple(normals.shape)}")
    if points.shape[0] == 0 or vertices.shape[0] == 0:
        return points.sum() * 0.0 + vertices.sum() * 0.0
    with torch.no_grad():
        # Only points inside the mesh's box grown by `radius` can be within
        # `radius` of a vertex: the distances are taken for those alone.
        pts, verts = points.detach(), vertices.detach()
        lo, hi = verts.min(dim=0).values - radius, verts.max(dim=0).values + radius
        candidates = torch.nonzero(((pts >= lo) & (pts <= hi)).all(dim=1))[:, 0]
        dist, idx = torch.cdist(pts[candidates], verts).min(dim=1) if candidates.numel() else (pts[:0, 0], candidates)
        close = dist < radius
        near, i = candidates[close], idx[close]
    if near.numel() == 0:
        return points.sum() * 0.0 + vertices.sum() * 0.0
    p = points[near]
    signed = ((p - vertices[i]) * normals[i]).sum(-1)
    depth = F.relu(-signed - margin)
    if weights is not None:
        depth = depth * weights.detach()[near]
    return depth.mean() / scale


def temporal_smoothness(values: Tensor) -> Tensor:  # [T, D] -> scalar
    """Mean squared difference of consecutive rows (0 for a single row)."""
    if values.ndim != 2:
        raise ConfigError(f"temporal_smoothness: values must be [T, D], got {tuple(values.shape)}")
    if values.shape[0] < 2:
        return values.sum() * 0.0
    return ((values[1:] - values[:-1]) ** 2).sum(-1).mean()


TERMS = ("rgb", "distortion", "normal", "position", "scale", "isotropy", "penetration", "pose_smooth", "root_smooth",
         "mask")


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (paper) and the warm-up of the 2DGS geometry terms.

    2DGS switches the normal term on after step 7000 and the distortion
    term after step 3000 of 30000. Fits here are shorter, so the starts are
    fractions of the fit's iteration count: a term is active when
    step > round(start * total_steps).

    Three terms are ours, not the paper's: `penetration` keeps the object
    surfels out of the posed hand meshes beyond `penetration_margin` metres
    of give in the skin (judged within `penetration_radius`), and
    `pose_smooth` and `root_smooth` keep consecutive frames' hand pose
    corrections close: `pose_smooth` those of the finger joints,
    `root_smooth` those of the wrist (its rotation, and its translation
    with 1 cm weighing like 1 rad). They only act on what the pose
    correction and the object fit can move.
    A tracker's error is partly new in every frame, so the smoothness prior
    must stay weak: at 1.0 it held the corrections almost equal across frames
    and the per-frame part of the error stayed; 0.1 lets it be corrected
    (held-out PSNR +2.0 / +1.3 dB on the benchmark's sphere grasp and
    handover, vertex F1 0.839 -> 0.894 and 0.745 -> 0.834, one fit each).
    The wrist's pose moves the whole hand, which the cameras see, and its
    error is most of the tracker's (on the benchmark's mug the tracked
    translation alone, with the rest of the pose and the shape exact, leaves
    a mean vertex error of 5.4 mm; 7.4 mm with all of it tracked), so it
    needs no prior. With `root_smooth` 0 instead of 0.1 the fitted mesh's
    mean error on the vertices a training camera sees fell from 4.8 to
    3.9 mm on the mug, and the held-out PSNR rose from 27.74 to 29.00 dB
    (handover 28.57 -> 30.23; one fit each).
    The fingers keep the prior: hidden fingertips have only it and the
    penetration term to go by, and with both priors at 0 the mug's contact F1
    fell further (0.896 -> 0.784; 0.812 with the fingers' prior kept).

    With `penetration_opacity` (default) each object surfel's depth counts
    times its opacity. The surfels that end up inside a hand are mostly
    faint ones off the object's surface (on the benchmark's handover, opacity
    below 0.1: median 0.4 mm, p90 3.1 mm outside the true surface; above
    0.9: 0.5 mm inside, p90 1.0 mm outside), and unweighted they pushed the
    hand away: its mesh sat a median 1.4 mm farther from the object than the
    true hand at every distance up to 8 mm, 0.8 mm with the weights
    (held-out PSNR 27.80 -> 28.32 dB, the fitted mesh against the true
    object F1 0.738 -> 0.787, one fit each with frame_order="cycle").

    `mask` is ours too: the mean |alpha - mask| of the rendered silhouette
    against the capture's foreground masks (skipped for a capture without
    masks). The colour loss sees a missing or extra silhouette only through
    the colours there; this term pulls the opacity and the outline directly.
    On the benchmark's handover at 0.5 the three fitting seeds' F1 went from
    0.685 / 0.743 / 0.664 to 0.717 / 0.712 / 0.753 and instant F1 from
    0.442 / 0.501 / 0.428 to 0.502 / 0.535 / 0.543; on the sphere and the mug
    (one seed each) F1 moved by +0.006 and -0.003.
    """

    rgb: float = 1.0
    distortion: float = 100.0
    normal: float = 0.005
    position: float = 0.01
    scale: float = 1.0
    isotropy: float = 0.1
    penetration: float = 1.0
    pose_smooth: float = 0.1
    root_smooth: float = 0.0
    mask: float = 0.5
    penetration_radius: float = 0.006
    penetration_margin: float = 0.002
    penetration_opacity: bool = True
    lambda_dssim: float = 0.2
    position_threshold: float = 1.0
    scale_threshold: float = 0.6
    isotropy_ratio: float = 0.4
    normal_start: float = 7000 / 30000
    distortion_start: float = 3000 / 30000

    def __post_init__(self) -> None:
        for f in fields(self):
            if getattr(self, f.name) < 0:
                raise ConfigError(f"LossWeights: field {f.name!r} must be >= 0, got {getattr(self, f.name)}")
        for name in ("lambda_dssim", "normal_start", "distortion_start"):
            if getattr(self, name) > 1:
                raise ConfigError(f"LossWeights: field {name!r} must be <= 1, got {getattr(self, name)}")

    def start_step(self, term: str, total_steps: int) -> int:
        """Last step at which `term` is still off (0 for terms without warm-up)."""
        if term not in TERMS:
            raise ConfigError(f"LossWeights: unknown loss term {term!r}, expected one of {TERMS}")
        frac = {"normal": self.normal_start, "distortion": self.distortion_start}.get(term, 0.0)
        return int(round(frac * total_steps))

    def weight(self, term: str, step: int, total_steps: int) -> float:
        """Weight of `term` at `step`: 0 during its warm-up."""
        start = self.start_step(term, total_steps)
        if start > 0 and step <= start:
            return 0.0
        return float(getattr(self, term))


def combine_losses(
    terms: Mapping[str, Tensor], weights: LossWeights, step: int, total_steps: int
) -> tuple[Tensor, dict[str, float]]:
    """Weighted sum of the given terms at `step`; also each weighted term as a float, for logging."""
    if not terms:
        raise ConfigError("combine_losses: no loss terms given")
    total = None
    logged: dict[str, float] = {}
    for name, value in terms.items():
        w = weights.weight(name, step, total_steps)
        part = w * value
        logged[name] = float(part.detach())
        total = part if total is None else total + part
    return total, logged
