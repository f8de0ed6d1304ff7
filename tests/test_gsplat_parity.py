"""The CPU kernel with ``convention="gsplat"`` against gsplat 1.5.3's own
definition of 2DGS, on CPU; and ``_gsplat.py``'s argument mapping, run through
gsplat's real ``rasterization_2dgs`` with CPU stand-ins for its CUDA kernels.

The reference is gsplat's PyTorch projection
(``gsplat.cuda._torch_impl_2dgs._fully_fused_projection_2dgs``: filter centres,
ray transforms, centre depths, normals, radii) followed by a dense
compositing written here from gsplat's CUDA forward kernel
(RasterizeToPixels2DGSFwd.cu): pixel centres at +0.5, rho = min(rho3d, rho2d)
around gsplat's means2d, alpha = min(0.999, o exp(-rho / 2)), surfels with
alpha < 1/255 or p_z = 0 skipped, front to back by centre depth, stop before
T <= 1e-4, the centre depth composited as an extra channel, gsplat's
distortion and median. Every surfel that gsplat's projection keeps
(centre depth in (near, far), a bounding conic) composites at every pixel:
gsplat's tile culling (3.33 half extents) is left out, see ``_gsplat``.
Gradients come from autograd through both, so the kernel's hand-written
backward is checked against gsplat's projection, not the project's.

Inputs are float32. The kernel runs on them; the reference on exact float64
copies, so it stands for the exact function. The remaining differences are
the float32 projection and the rounding of the outputs.

gsplat installs with ``--no-deps`` (the Makefile's ``.gsplat`` step). Its
package binds every CUDA op lazily (``_wrapper._make_lazy_cuda_func`` loads
or JIT-compiles the extension on the first call of one), so importing it and
calling its PyTorch reference functions never builds anything, and none of
its declared dependencies (jaxtyping, rich, ninja) is imported on that path.
"""
from __future__ import annotations

import sys
import types

import pytest
import torch

import gsplat  # noqa: F401  (make test installs it: see the Makefile's .gsplat step)
from gsplat.cuda import _torch_impl
from gsplat.cuda._torch_impl_2dgs import _fully_fused_projection_2dgs
from test_render import MAPS, PARAMS, SCENES, _contract, _rel_err, make_scene

from dytact_core.render import _gsplat, rasterize
from dytact_core.render._project import project_surfels

NEAR = 0.01


def _project(params: dict, viewmats, Ks, width: int, height: int, far: float):
    """gsplat's reference projection with the unused third scale set to 1 (gsplat's
    reference multiplies the normal by it; its CUDA kernel does not)."""
    scales3 = torch.cat([params["scales"], torch.ones_like(params["scales"][:, :1])], dim=1)
    radii, means2d, depths, M, normals = _fully_fused_projection_2dgs(
        params["means"], params["quats"], scales3, viewmats, Ks, width, height, NEAR, far,
    )
    # Kept: depth in (near, far) and a bounding conic; radii also hold gsplat's
    # screen-box culling, which only saves work in a tiled rasterizer.
    z2 = (M[..., 2, :2] ** 2).sum(-1) - M[..., 2, 2] ** 2
    kept = (depths > NEAR) & (depths < far) & (z2 != 0)
    return means2d, M, depths, normals, kept, radii


def _composite(
    means2d: torch.Tensor,  # [N, 2] gsplat's filter centres
    M: torch.Tensor,  # [N, 3, 3] rows x, y, z of K WH
    feats: torch.Tensor,  # [N, F] colours then the centre depth
    opacities: torch.Tensor,  # [N]
    normals: torch.Tensor,  # [N, 3]
    depths: torch.Tensor,  # [N]
    kept: torch.Tensor,  # [N] bool
    width: int,
    height: int,
    densify: torch.Tensor | None = None,  # [N, 2] gsplat's proxy leaf
) -> tuple[torch.Tensor, ...]:
    """One camera, every pixel against every kept surfel, as gsplat's forward kernel."""
    order = torch.sort(torch.where(kept, depths, torch.full_like(depths, float("inf"))), stable=True).indices
    order = order[: int(kept.sum())]
    m2, M, f, o, n, z = means2d[order], M[order], feats[order], opacities[order], normals[order], depths[order]
    if densify is not None:
        # gsplat's densify gradient is dL/dM[0, 2] z, dL/dM[1, 2] z.
        shift = torch.zeros_like(M)
        shift[:, :2, 2] = densify[order] * z[:, None]
        M = M + shift
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    px = (xs.reshape(-1, 1) + 0.5).to(M)  # [P, 1]
    py = (ys.reshape(-1, 1) + 0.5).to(M)
    h_u = -M[None, :, 0] + M[None, :, 2] * px[..., None]  # [P, N, 3]
    h_v = -M[None, :, 1] + M[None, :, 2] * py[..., None]
    p = torch.linalg.cross(h_u, h_v, dim=-1)
    hit = p[..., 2] != 0
    pz = torch.where(hit, p[..., 2], torch.ones_like(p[..., 2]))
    s3 = (p[..., 0] / pz) ** 2 + (p[..., 1] / pz) ** 2
    s2 = 2.0 * ((m2[None, :, 0] - px) ** 2 + (m2[None, :, 1] - py) ** 2)
    alpha = torch.clamp(o * torch.exp(-0.5 * torch.minimum(s3, s2)), max=0.999)
    a = torch.where(hit & (alpha >= 1.0 / 255.0), alpha, torch.zeros_like(alpha))  # [P, N]
    T_after = torch.cumprod(1.0 - a, dim=1)
    T = torch.cat([torch.ones_like(a[:, :1]), T_after[:, :-1]], dim=1)  # before each surfel
    w = torch.where(T_after > 1e-4, a * T, torch.zeros_like(a))  # gsplat stops at next_T <= 1e-4
    acc = w.sum(1, keepdim=True)
    d = f[:, -1]
    # distort += 2 (w d (1 - T) - w sum_{j<i} w_j d_j)
    front = torch.cumsum(w * d, dim=1) - w * d
    distortion = (2.0 * w * (d * (1.0 - T) - front)).sum(1, keepdim=True)
    last = ((w > 0) & (T > 0.5)) * torch.arange(1, w.shape[1] + 1)
    median = torch.where(last.amax(1) > 0, d[last.argmax(1)], torch.zeros_like(acc[:, 0]))[:, None]
    shape = (height, width, -1)
    return (
        (w @ f).reshape(shape), acc.reshape(shape), (w @ n).reshape(shape),
        distortion.reshape(shape), median.reshape(shape),
    )


def _reference(scene: dict, params: dict, like: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The maps ``rasterize`` returns, from gsplat's projection and the dense compositing.

    ``like`` [C, N, 3]: normals whose orientation an edge-on surfel takes (where
    n . mu_c is rounding noise, the sign is whatever the rounding gives).
    """
    W, H, far = scene["width"], scene["height"], scene["far"]
    viewmats, Ks = scene["viewmats"].double(), scene["Ks"].double()
    means2d, M, depths, normals, kept, _ = _project(params, viewmats, Ks, W, H, far)
    if like is not None:
        mean_c = torch.einsum("cij,nj->cni", viewmats[:, :3, :3], params["means"]) + viewmats[:, None, :3, 3]
        edge_on = (normals * mean_c).sum(-1).abs() < 1e-5 * mean_c.norm(dim=-1)
        flip = edge_on & ((normals * like.double()).sum(-1) < 0)
        normals = torch.where(flip[..., None], -normals, normals)
    bg = scene["background"].double()
    maps = {m: [] for m in MAPS}
    for c in range(viewmats.shape[0]):
        feats = torch.cat([params["colors"], depths[c, :, None]], dim=1)
        rgbd, acc, nrm, dist, med = _composite(
            means2d[c], M[c], feats, params["opacities"], normals[c], depths[c], kept[c], W, H,
        )
        maps["colors"].append(rgbd[..., :3] + (1.0 - acc) * bg)
        maps["alphas"].append(acc)
        maps["depth_expected"].append(rgbd[..., 3:] / acc.clamp(min=1e-10))
        maps["depth_median"].append(med)
        maps["normals"].append(nrm)
        maps["distortion"].append(dist)
    return {m: torch.stack(v) for m, v in maps.items()}


def _leaves(scene: dict, dtype) -> dict[str, torch.Tensor]:
    return {k: scene[k].float().to(dtype).clone().requires_grad_(True) for k in PARAMS}


def _kernel(scene: dict, params: dict, **kw):
    return rasterize(
        **params, viewmats=scene["viewmats"].float(), Ks=scene["Ks"].float(), width=scene["width"],
        height=scene["height"], background=scene["background"].float(), near=NEAR, far=scene["far"],
        backend="cpu", convention="gsplat", **kw,
    )


def _compare(ref: dict, out, ref_params: dict, params: dict) -> tuple[float, float]:
    """Assert forward 1e-5 (abs) and gradients 1e-4 (relative); return the worst of each."""
    fwd = 0.0
    for m in MAPS:
        a, b = getattr(out, m).double(), ref[m]
        if m == "depth_expected":  # defined where something was composited
            defined = ref["alphas"] > 1e-3
            a, b = a[defined], b[defined]
        err = float((a - b).abs().max()) if a.numel() else 0.0
        assert err < 1e-5, (m, err)
        fwd = max(fwd, err)
    _contract([ref[m] for m in MAPS]).backward()
    _contract([getattr(out, m) for m in MAPS]).backward()
    grad = 0.0
    for k in PARAMS:
        err = _rel_err(ref_params[k].grad, params[k].grad.double())
        assert err < 1e-4, (k, err)
        grad = max(grad, err)
    return fwd, grad


@pytest.mark.parametrize("kind", SCENES)
def test_kernel_matches_gsplat_reference_float32(kind):
    scene = make_scene(kind)
    ref_params = _leaves(scene, torch.float64)
    params = _leaves(scene, torch.float32)
    with torch.no_grad():
        like = project_surfels(*(params[k] for k in PARAMS[:4]), scene["viewmats"].float(), scene["Ks"].float(),
                               scene["width"], scene["height"], NEAR, scene["far"], "gsplat").normals
    ref = _reference(scene, ref_params, like)
    out = _kernel(scene, params)
    assert out.colors.dtype == torch.float32
    # The scene must exercise what differs between the conventions.
    assert float(ref["alphas"].detach().max()) > 0.5
    _compare(ref, out, ref_params, params)


def test_projected_convention_is_not_gsplat():
    """The parity above is not vacuous: the project's own convention misses it."""
    scene = make_scene("grazing")
    ref = _reference(scene, _leaves(scene, torch.float64))
    out = rasterize(
        **_leaves(scene, torch.float64), viewmats=scene["viewmats"], Ks=scene["Ks"], width=scene["width"],
        height=scene["height"], background=scene["background"], far=scene["far"], backend="cpu",
        convention="projected",
    )
    assert float((out.alphas - ref["alphas"]).abs().max()) > 1e-3


# ---------------------------------------------------------------- the mapping of _gsplat.py


def _stand_in_projection(means, quats, scales, viewmats, Ks, width, height, eps2d=0.3, near_plane=0.01,
                         far_plane=1e10, radius_clip=0.0, packed=False, sparse_grad=False):
    assert not packed and radius_clip == 0.0
    radii, means2d, depths, M, normals = _fully_fused_projection_2dgs(
        means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane,
    )
    # The CUDA kernel's normal is the unit rotated z axis; the reference scales it by
    # scales[:, 2], which the mapping sets to 1 (checked here).
    assert torch.equal(scales[:, 2], torch.ones_like(scales[:, 2]))
    return radii, means2d, depths, M, normals


def _stand_in_isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height, packed=False,
                          n_images=None, image_ids=None, gaussian_ids=None):
    assert not packed
    return _torch_impl._isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height)


def _stand_in_rasterize(means2d, ray_transforms, colors, opacities, normals, densify, image_width, image_height,
                        tile_size, isect_offsets, flatten_ids, backgrounds=None, masks=None, packed=False,
                        absgrad=False, distloss=False):
    """Dense stand-in for gsplat's CUDA rasterizer: depths are the last colour channel."""
    assert not packed and backgrounds is None and masks is None and distloss
    radii = _STATE["radii"]  # [C, N, 2] from the projection of this call
    out = []
    for c in range(means2d.shape[0]):
        kept = (radii[c] > 0).all(-1)
        out.append(_composite(means2d[c], ray_transforms[c], colors[c], opacities[c], normals[c],
                              colors[c, :, -1], kept, image_width, image_height, densify[c]))
    rgbd, alphas, nrm, dist, med = (torch.stack(v) for v in zip(*out))
    return rgbd, alphas, nrm, dist, med


_STATE: dict = {}


def _cpu_gsplat(monkeypatch) -> types.ModuleType:
    """gsplat.rendering with its CUDA ops replaced by CPU stand-ins."""
    rendering = sys.modules["gsplat.rendering"]

    def projection(*args, **kwargs):
        result = _stand_in_projection(*args, **kwargs)
        _STATE["radii"] = result[0]
        return result

    class _Torch(types.ModuleType):
        """torch, except that zeros_like ignores rasterization_2dgs's device='cuda'."""

        def __getattr__(self, name):
            return getattr(torch, name)

        @staticmethod
        def zeros_like(t, **kwargs):
            kwargs.pop("device", None)
            return torch.zeros_like(t, **kwargs)

    monkeypatch.setattr(rendering, "fully_fused_projection_2dgs", projection)
    monkeypatch.setattr(rendering, "isect_tiles", _stand_in_isect_tiles)
    monkeypatch.setattr(rendering, "isect_offset_encode", _torch_impl._isect_offset_encode)
    monkeypatch.setattr(rendering, "rasterize_to_pixels_2dgs", _stand_in_rasterize)
    monkeypatch.setattr(rendering, "torch", _Torch("torch"))
    return rendering


@pytest.mark.parametrize("kind", ["overlap", "multicam"])
def test_gsplat_mapping_with_reference_kernels_matches_cpu_kernel(kind, monkeypatch):
    """gsplat's rasterization_2dgs (real Python, CPU stand-in kernels) through
    ``_gsplat.render_with`` gives the kernel's maps, gradients and proxy."""
    rendering = _cpu_gsplat(monkeypatch)
    scene = make_scene(kind)
    params = _leaves(scene, torch.float64)
    viewmats, Ks = scene["viewmats"], scene["Ks"]
    C = viewmats.shape[0]
    bg = scene["background"][None].expand(C, -1)
    out = _gsplat.render_with(
        rendering.rasterization_2dgs, *(params[k] for k in PARAMS), viewmats, Ks,
        scene["width"], scene["height"], bg, NEAR, scene["far"],
    )
    cpu_params = _leaves(scene, torch.float64)
    cpu = rasterize(**cpu_params, viewmats=viewmats, Ks=Ks, width=scene["width"], height=scene["height"],
                    background=scene["background"], near=NEAR, far=scene["far"], backend="cpu",
                    convention="gsplat")
    for m in MAPS:
        a, b = getattr(out, m), getattr(cpu, m)
        if m == "depth_expected":
            a, b = a[cpu.alphas > 1e-3], b[cpu.alphas > 1e-3]
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9, msg=m)
    assert out.radii.shape == cpu.radii.shape and out.radii.dtype == torch.int32
    _contract([getattr(out, m) for m in MAPS]).backward()
    _contract([getattr(cpu, m) for m in MAPS]).backward()
    for k in PARAMS:
        assert _rel_err(cpu_params[k].grad, params[k].grad) < 1e-8, k
    # gsplat's densification proxy is the kernel's means2d gradient.
    assert _rel_err(cpu.means2d.grad, out.means2d.grad) < 1e-8
