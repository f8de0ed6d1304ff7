"""Adaptive density control as strategy objects (gsplat style).

A strategy is a dataclass of tuning values with
``initialize_state(scene_scale) -> dict`` (plain data the caller owns and
checkpoints), ``step_pre_backward(params, optimizers, state, step, info)``
and ``step_post_backward(params, optimizers, state, step, info)``.
`params` maps names to ``nn.Parameter`` [N, ...] (an ``nn.ParameterDict`` or
plain dict) and `optimizers` maps each trainable name to a
``torch.optim.Optimizer`` holding exactly that one parameter. Parameters
without an optimizer (the hands' ``face_ids``) must not require grad; they
are resized with the rest.

Every change of the parameter set goes through
:func:`update_params_with_optimizer`. Optimizer state convention (gsplat's):
rows that survive keep their moments (``exp_avg``, ``exp_avg_sq``)
unchanged; rows created by clone or split start with zero moments; pruned
rows drop theirs; an opacity reset zeroes the opacity moments. The scalar
``step`` entry is shared by the whole tensor and left as it is.

`info` is what the rasterizer returned for the surfels of this strategy's
group, sliced with :func:`slice_info` when several groups were rendered
together:

- ``info[key_for_gradient]``: the screen-space means [C, N, 2] in pixels
  whose ``.grad`` after backward is the 2DGS densification gradient proxy,
  or ``info[key_for_gradient + "_grad"]``: that gradient itself [C, N, 2];
- ``info["radii"]`` [C, N]: > 0 where the surfel was visible;
- ``info["width"]``, ``info["height"]`` and optionally ``info["n_cameras"]``
  (defaults to C);
- ``info["face_scales"]`` [F]: the face scales k of the current frame
  (:class:`BindingStrategy` only, to get world scales k exp(s));
- ``info["grad_threshold_scale"]`` [N]: per-surfel factor on the growth
  threshold (set by :class:`ContactGuidedStrategy`).

As in gsplat, the pixel gradient is scaled by (width / 2, height / 2) to
the NDC gradient 3DGS thresholds, and by the number of cameras since the
loss averages over them.

Split samples use the global torch RNG; a resumable fit checkpoints it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, MutableMapping, Sequence

import torch
from torch import Tensor, nn

from dytact_core.errors import ConfigError
from dytact_core.surfels.rotations import quat_to_matrix

Params = MutableMapping[str, nn.Parameter]
Optimizers = Mapping[str, torch.optim.Optimizer]


# -- the one helper that resizes parameters and optimizer state together ---------------
@torch.no_grad()
def update_params_with_optimizer(
    param_fn: Callable[[str, Tensor], Tensor],
    optimizer_fn: Callable[[str, Tensor], Tensor],
    params: Params,
    optimizers: Optimizers,
    names: Sequence[str] | None = None,
) -> None:
    """Replace ``params[name]`` by ``param_fn(name, p)`` and each of its tensor
    optimizer states ``v`` (except ``step``) by ``optimizer_fn(key, v)``.

    The new parameter keeps ``requires_grad`` and takes the old one's place
    in its optimizer, so Adam continues with the resized moments.
    """
    for name in list(params.keys()) if names is None else names:
        old = params[name]
        new = nn.Parameter(param_fn(name, old.data), requires_grad=old.requires_grad)
        params[name] = new
        if name not in optimizers:
            if old.requires_grad:
                raise ConfigError(f"density strategy: parameter {name!r} requires grad but has no optimizer")
            continue
        opt = optimizers[name]
        found = False
        for group in opt.param_groups:
            if len(group["params"]) != 1:
                raise ConfigError(
                    f"density strategy: the optimizer of {name!r} has a group of {len(group['params'])} "
                    "parameters, expected one parameter per optimizer"
                )
            if group["params"][0] is not old:
                continue
            found = True
            state = opt.state.pop(old, None)
            if state:
                for key, value in state.items():
                    if key != "step" and isinstance(value, Tensor) and value.ndim > 0:
                        state[key] = optimizer_fn(key, value)
                opt.state[new] = state
            group["params"] = [new]
        if not found:
            raise ConfigError(f"density strategy: the optimizer of {name!r} does not hold that parameter")


@torch.no_grad()
def restore_params(params: Params, tensors: Mapping[str, Tensor]) -> None:
    """Replace every parameter by a checkpointed tensor of any row count, keeping ``requires_grad``.

    Density control changes N, so a checkpoint cannot be loaded with
    ``load_state_dict`` into freshly initialised groups. Restore the
    parameters with this first, then build the optimizers on them and load
    the optimizers' state dicts.
    """
    missing = sorted(set(params) - set(tensors))
    if missing:
        raise ConfigError(f"restore_params: checkpoint lacks parameter(s) {missing}")
    for name in list(params.keys()):
        old = params[name]
        value = tensors[name].to(device=old.device, dtype=old.dtype)
        if value.shape[1:] != old.shape[1:]:
            raise ConfigError(
                f"restore_params: parameter {name!r} has shape {tuple(value.shape)}, expected [N, *{tuple(old.shape[1:])}]"
            )
        params[name] = nn.Parameter(value.clone(), requires_grad=old.requires_grad)


def _resize_state(state: dict, fn: Callable[[Tensor], Tensor]) -> None:
    for key in ("grad2d", "count"):
        if isinstance(state.get(key), Tensor):
            state[key] = fn(state[key])


@torch.no_grad()
def duplicate(params: Params, optimizers: Optimizers, state: dict, mask: Tensor) -> int:
    """Clone the surfels in `mask` [N] (appended after the originals); returns how many."""
    sel = torch.where(mask)[0]
    update_params_with_optimizer(
        lambda _, p: torch.cat([p, p[sel]]),
        lambda _, v: torch.cat([v, v.new_zeros((len(sel), *v.shape[1:]))]),
        params, optimizers,
    )
    _resize_state(state, lambda v: torch.cat([v, v.new_zeros(len(sel))]))
    return int(len(sel))


@torch.no_grad()
def split(
    params: Params, optimizers: Optimizers, state: dict, mask: Tensor, scale_factor: float = 1.6
) -> int:
    """Replace each surfel in `mask` [N] by two children (appended at the end).

    Children are sampled from the parent's 2D Gaussian in its own tangent
    plane (2DGS) and get the parent's scales / `scale_factor`; every other
    attribute (face id, opacity, colour, rotation) is copied. `means`,
    `quats` and `scales` are read in the group's own frame (local for the
    hands, canonical for objects), where the tangent plane is the same.
    """
    sel = torch.where(mask)[0]
    rest = torch.where(~mask)[0]
    scales = torch.exp(params["scales"][sel])  # [S, 2]
    rot = quat_to_matrix(params["quats"][sel])  # [S, 3, 3]
    samples = torch.randn(2, len(sel), 2, device=scales.device, dtype=scales.dtype) * scales
    offsets = torch.einsum("sij,csj->csi", rot[:, :, :2], samples)  # [2, S, 3]

    def param_fn(name: str, p: Tensor) -> Tensor:
        if name == "means":
            children = (p[sel] + offsets).reshape(-1, 3)
        elif name == "scales":
            children = (p[sel] - math.log(scale_factor)).repeat(2, 1)
        else:
            children = p[sel].repeat(2, *[1] * (p.ndim - 1))
        return torch.cat([p[rest], children])

    update_params_with_optimizer(
        param_fn,
        lambda _, v: torch.cat([v[rest], v.new_zeros((2 * len(sel), *v.shape[1:]))]),
        params, optimizers,
    )
    _resize_state(state, lambda v: torch.cat([v[rest], v.new_zeros(2 * len(sel))]))
    return int(len(sel))


@torch.no_grad()
def remove(params: Params, optimizers: Optimizers, state: dict, mask: Tensor) -> int:
    """Drop the surfels in `mask` [N]; returns how many."""
    keep = torch.where(~mask)[0]
    update_params_with_optimizer(lambda _, p: p[keep], lambda _, v: v[keep], params, optimizers)
    _resize_state(state, lambda v: v[keep])
    return int(mask.sum())


@torch.no_grad()
def reset_opacity(params: Params, optimizers: Optimizers, value: float) -> None:
    """Clamp every opacity to at most `value` and zero the opacity moments."""
    logit = math.log(value / (1.0 - value))
    update_params_with_optimizer(
        lambda _, p: p.clamp_max(logit), lambda _, v: torch.zeros_like(v), params, optimizers, names=["opacities"]
    )


def slice_info(info: Mapping[str, Any], start: int, stop: int, key_for_gradient: str = "means2d") -> dict:
    """The part of a rasterizer `info` for surfels [start, stop) of a jointly rendered scene.

    The gradient is read from ``info[key].grad`` (after backward) and stored
    as ``key + "_grad"``, since a slice of a tensor has no ``.grad`` of its own.
    """
    out = {k: v for k, v in info.items() if k not in (key_for_gradient, "radii")}
    grad = _screen_grad(info, key_for_gradient)
    out[key_for_gradient + "_grad"] = grad[:, start:stop]
    out["radii"] = info["radii"][:, start:stop]
    out.setdefault("n_cameras", int(info["radii"].shape[0]))
    return out


def _screen_grad(info: Mapping[str, Any], key: str) -> Tensor:
    if key + "_grad" in info:
        return info[key + "_grad"]
    if key not in info:
        raise ConfigError(f"density strategy: info has neither {key!r} nor {key + '_grad'!r}: keys {sorted(info)}")
    grad = info[key].grad
    if grad is None:
        raise ConfigError(f"density strategy: info[{key!r}].grad is None; call step_post_backward after backward")
    return grad


# -- strategies --------------------------------------------------------------------------
@dataclass
class DefaultStrategy:
    """2DGS / gsplat adaptive density control (used for objects).

    Every `refine_every` steps in (refine_start_iter, refine_stop_iter):
    surfels whose mean NDC gradient norm exceeds `grow_grad2d` are cloned
    when their largest world scale is <= `grow_scale3d` x scene scale, else
    split in two; surfels with opacity < `prune_opa` are pruned, and after
    the first opacity reset also those larger than `prune_scale3d` x scene
    scale. Every `reset_every` steps opacities are clamped to
    `reset_opacity`. `enabled=False` turns all of it off. `absgrad` reads
    gsplat's ``.absgrad`` of ``info[key_for_gradient]`` instead of ``.grad``
    (it does not apply when `info` carries the ``key + "_grad"`` slice).
    """

    enabled: bool = True
    prune_opa: float = 0.005
    grow_grad2d: float = 2e-4
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    split_scale_factor: float = 1.6
    reset_opacity: float = 0.01
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 3000
    pause_refine_after_reset: int = 0
    key_for_gradient: str = "means2d"
    absgrad: bool = False

    def __post_init__(self) -> None:
        for name in ("refine_every", "reset_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{type(self).__name__}: field {name!r} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.reset_opacity < 1.0:
            raise ConfigError(f"{type(self).__name__}: field 'reset_opacity' must be in (0, 1), got {self.reset_opacity}")
        if self.split_scale_factor <= 0:
            raise ConfigError(
                f"{type(self).__name__}: field 'split_scale_factor' must be positive, got {self.split_scale_factor}"
            )

    def initialize_state(self, scene_scale: float = 1.0) -> dict:
        """Accumulated gradient norms and visibility counts, allocated at the first step."""
        return {"grad2d": None, "count": None, "scene_scale": float(scene_scale)}

    def check_sanity(self, params: Mapping[str, Tensor], optimizers: Optimizers) -> None:
        """Every strategy needs these parameters, all with the same N."""
        for key in ("means", "quats", "scales", "opacities"):
            if key not in params:
                raise ConfigError(f"{type(self).__name__}: params lack {key!r}: keys {sorted(params)}")
        n = params["means"].shape[0]
        for key, p in params.items():
            if p.shape[0] != n:
                raise ConfigError(f"{type(self).__name__}: params[{key!r}] has {p.shape[0]} rows, means has {n}")
            if p.requires_grad and key not in optimizers:
                raise ConfigError(f"{type(self).__name__}: params[{key!r}] has no optimizer")

    def step_pre_backward(
        self, params: Params, optimizers: Optimizers, state: dict, step: int, info: MutableMapping[str, Any]
    ) -> None:
        """Keep the screen-space gradient of the rasterizer's non-leaf means2d."""
        value = info.get(self.key_for_gradient)
        if isinstance(value, Tensor) and value.requires_grad and not value.is_leaf:
            value.retain_grad()

    def step_post_backward(
        self, params: Params, optimizers: Optimizers, state: dict, step: int, info: Mapping[str, Any]
    ) -> dict[str, int]:
        """Accumulate gradient statistics, then densify, prune and reset on schedule.

        Returns the counts {"cloned", "split", "pruned"} of this step (zeros if nothing ran).
        """
        counts = {"cloned": 0, "split": 0, "pruned": 0}
        if not self.enabled or step >= self.refine_stop_iter:
            return counts
        self._update_state(params, state, info)
        if (
            step > self.refine_start_iter
            and step % self.refine_every == 0
            and step % self.reset_every >= self.pause_refine_after_reset
        ):
            counts["cloned"], counts["split"] = self._grow(params, optimizers, state, info)
            counts["pruned"] = remove(params, optimizers, state, self._prune_mask(params, state, step, info))
            state["grad2d"].zero_()
            state["count"].zero_()
        if step % self.reset_every == 0 and step > 0:
            reset_opacity(params, optimizers, self.reset_opacity)
        return counts

    # -- pieces, overridden by the binding strategy ----------------------------------
    def world_scales(self, params: Mapping[str, Tensor], info: Mapping[str, Any]) -> Tensor:  # [N, 2]
        """World scales used for clone/split and prune decisions (objects: exp(s))."""
        return torch.exp(params["scales"].detach())

    @torch.no_grad()
    def _update_state(self, params: Params, state: dict, info: Mapping[str, Any]) -> None:
        n = params["means"].shape[0]
        if state.get("grad2d") is None:
            state["grad2d"] = torch.zeros(n, device=params["means"].device)
            state["count"] = torch.zeros(n, device=params["means"].device)
        key = self.key_for_gradient
        grad = info[key + "_grad"] if key + "_grad" in info else None
        if grad is None and self.absgrad:
            grad = getattr(info.get(key), "absgrad", None)
        if grad is None:
            grad = _screen_grad(info, key)
        radii = info["radii"]
        if grad.ndim != 3 or grad.shape[1:] != (n, 2) or radii.shape != grad.shape[:2]:
            raise ConfigError(
                f"{type(self).__name__}: expected {key} grad [C, {n}, 2] and radii [C, {n}], got "
                f"{tuple(grad.shape)} and {tuple(radii.shape)}"
            )
        grad = grad.clone()
        n_cameras = info.get("n_cameras", grad.shape[0])
        grad[..., 0] *= info["width"] / 2.0 * n_cameras
        grad[..., 1] *= info["height"] / 2.0 * n_cameras
        visible = radii > 0
        ids = torch.where(visible)[1]
        state["grad2d"].index_add_(0, ids, grad[visible].norm(dim=-1).to(state["grad2d"].dtype))
        state["count"].index_add_(0, ids, torch.ones_like(ids, dtype=state["count"].dtype))

    @torch.no_grad()
    def _grow(self, params: Params, optimizers: Optimizers, state: dict, info: Mapping[str, Any]) -> tuple[int, int]:
        n = params["means"].shape[0]
        mean_grad = state["grad2d"] / state["count"].clamp_min(1.0)
        threshold = torch.full((n,), self.grow_grad2d, device=mean_grad.device)
        scale = info.get("grad_threshold_scale")
        if scale is not None:
            if scale.shape != (n,):
                raise ConfigError(f"{type(self).__name__}: grad_threshold_scale must be [{n}], got {tuple(scale.shape)}")
            threshold = threshold * scale.to(threshold)
        high = mean_grad > threshold
        small = self.world_scales(params, info).max(dim=-1).values <= self.grow_scale3d * state["scene_scale"]
        is_clone = high & small
        is_split = high & ~small
        cloned = duplicate(params, optimizers, state, is_clone)
        is_split = torch.cat([is_split, is_split.new_zeros(cloned)])
        n_split = split(params, optimizers, state, is_split, self.split_scale_factor)
        return cloned, n_split

    @torch.no_grad()
    def _prune_mask(self, params: Params, state: dict, step: int, info: Mapping[str, Any]) -> Tensor:
        prune = torch.sigmoid(params["opacities"].flatten()) < self.prune_opa
        if step > self.reset_every:
            big = self.world_scales(params, info).max(dim=-1).values > self.prune_scale3d * state["scene_scale"]
            prune = prune | big
        return prune


@dataclass
class BindingStrategy(DefaultStrategy):
    """Density control with binding inheritance (GaussianAvatars), for the hands.

    Children keep their parent's ``face_ids`` (split and clone copy every
    row), world scales are k[face] exp(s) with k from ``info["face_scales"]``,
    and a face never loses its last surfel: when every surfel of a face is
    marked for pruning, its most opaque one is kept.
    """

    def check_sanity(self, params: Mapping[str, Tensor], optimizers: Optimizers) -> None:
        super().check_sanity(params, optimizers)
        if "face_ids" not in params:
            raise ConfigError(f"BindingStrategy: params lack 'face_ids': keys {sorted(params)}")

    def world_scales(self, params: Mapping[str, Tensor], info: Mapping[str, Any]) -> Tensor:
        face_scales = info.get("face_scales")
        if face_scales is None:
            raise ConfigError("BindingStrategy: info lacks 'face_scales' [F] (face_frames(vertices)[2])")
        return face_scales.detach()[params["face_ids"]][:, None] * torch.exp(params["scales"].detach())

    @torch.no_grad()
    def _prune_mask(self, params: Params, state: dict, step: int, info: Mapping[str, Any]) -> Tensor:
        prune = super()._prune_mask(params, state, step, info)
        return keep_last_per_face(prune, params["face_ids"], params["opacities"].flatten())


def keep_last_per_face(prune: Tensor, face_ids: Tensor, score: Tensor) -> Tensor:
    """`prune` [N] with, for every face whose surfels would all go, its highest-`score` surfel kept.

    Ties go to the lowest index.
    """
    n = prune.shape[0]
    if n == 0:
        return prune
    num_faces = int(face_ids.max()) + 1
    kept = torch.zeros(num_faces, dtype=torch.long, device=prune.device)
    kept.index_add_(0, face_ids, (~prune).long())
    orphan = (kept == 0)[face_ids]  # [N]: my face would lose all its surfels
    best = torch.full((num_faces,), -math.inf, dtype=score.dtype, device=score.device)
    best.scatter_reduce_(0, face_ids, score, reduce="amax")
    candidate = orphan & (score == best[face_ids])
    index = torch.arange(n, device=prune.device)
    first = torch.full((num_faces,), n, dtype=torch.long, device=prune.device)
    first.scatter_reduce_(0, face_ids[candidate], index[candidate], reduce="amin")
    rescue = candidate & (first[face_ids] == index)
    return prune & ~rescue


_VOXEL_OFFSET = 1 << 20


def contact_voxel_mask(
    hand_means: Tensor,  # [Nh, 3]
    object_means: Tensor,  # [No, 3]
    voxel_size: float,
) -> tuple[Tensor, Tensor]:
    """Which surfels lie in a contact voxel: a voxel of edge `voxel_size` holding both kinds.

    The grid is anchored at the world origin (voxel index floor(x / size)),
    so it does not move with the surfels between steps.

    Returns
    -------
    hand_mask : (Nh,) bool
    object_mask : (No,) bool
    """
    if not voxel_size > 0:
        raise ConfigError(f"contact_voxel_mask: voxel_size must be positive, got {voxel_size}")
    for name, t in (("hand_means", hand_means), ("object_means", object_means)):
        if t.ndim != 2 or t.shape[1] != 3:
            raise ConfigError(f"contact_voxel_mask: {name} must be [N, 3], got {tuple(t.shape)}")
    nh = hand_means.shape[0]
    coords = torch.floor(torch.cat([hand_means, object_means]).detach() / voxel_size).long()
    if coords.shape[0] == 0:
        empty = torch.zeros(0, dtype=torch.bool, device=hand_means.device)
        return empty, empty.clone()
    # One int64 key per voxel (21 bits per axis): a 1-D unique is ~20x faster than unique(dim=0).
    coords = coords + _VOXEL_OFFSET
    if int(coords.min()) < 0 or int(coords.max()) >= 2 * _VOXEL_OFFSET:
        raise ConfigError(
            f"contact_voxel_mask: surfels span voxel indices beyond +-{_VOXEL_OFFSET} at voxel size {voxel_size}"
        )
    keys = (coords[:, 0] << 42) | (coords[:, 1] << 21) | coords[:, 2]
    _, inverse = torch.unique(keys, return_inverse=True)
    num_voxels = int(inverse.max()) + 1
    has_hand = torch.zeros(num_voxels, dtype=torch.bool, device=coords.device)
    has_object = torch.zeros_like(has_hand)
    has_hand[inverse[:nh]] = True
    has_object[inverse[nh:]] = True
    contact = (has_hand & has_object)[inverse]
    return contact[:nh], contact[nh:]


@dataclass
class ContactGuidedStrategy:
    """Contact-guided density control (DyTact) around a base strategy.

    The scene is voxelised with edge tau / sqrt(3) (a voxel's diagonal is
    tau, so a hand and an object surfel sharing a voxel are within the
    contact distance). Surfels in contact voxels get the isotropy loss
    (the fitter applies it to :meth:`contact_masks`) and a growth threshold
    lowered by `grad_factor` (the paper gives no value; 0.5 is ours).
    `enabled=False` makes the masks empty and leaves the base untouched,
    for the ablation.
    """

    base: DefaultStrategy = field(default_factory=DefaultStrategy)
    tau: float = 0.004
    grad_factor: float = 0.5
    enabled: bool = True

    def __post_init__(self) -> None:
        if not self.tau > 0:
            raise ConfigError(f"ContactGuidedStrategy: field 'tau' must be positive, got {self.tau}")
        if not self.grad_factor > 0:
            raise ConfigError(f"ContactGuidedStrategy: field 'grad_factor' must be positive, got {self.grad_factor}")

    @property
    def voxel_size(self) -> float:
        return self.tau / math.sqrt(3.0)

    def contact_masks(
        self, hand_means: Sequence[Tensor], object_means: Sequence[Tensor]
    ) -> tuple[list[Tensor], list[Tensor]]:
        """Contact-voxel masks for every hand group [Nh_i] and object group [No_j].

        All hands and all objects share one grid: a voxel counts when it holds
        a surfel of any hand and of any object.
        """
        if not hand_means and not object_means:
            return [], []
        ref = (list(hand_means) + list(object_means))[0]

        def cat(groups: Sequence[Tensor]) -> Tensor:
            return torch.cat(list(groups)) if groups else ref.new_zeros((0, 3))

        hands, objects = cat(hand_means), cat(object_means)
        if self.enabled:
            hand_mask, object_mask = contact_voxel_mask(hands, objects, self.voxel_size)
        else:
            hand_mask = torch.zeros(hands.shape[0], dtype=torch.bool, device=hands.device)
            object_mask = torch.zeros(objects.shape[0], dtype=torch.bool, device=objects.device)
        hand_sizes = [g.shape[0] for g in hand_means]
        object_sizes = [g.shape[0] for g in object_means]
        return list(torch.split(hand_mask, hand_sizes)), list(torch.split(object_mask, object_sizes))

    def initialize_state(self, scene_scale: float = 1.0) -> dict:
        return self.base.initialize_state(scene_scale)

    def check_sanity(self, params: Mapping[str, Tensor], optimizers: Optimizers) -> None:
        self.base.check_sanity(params, optimizers)

    def step_pre_backward(
        self, params: Params, optimizers: Optimizers, state: dict, step: int, info: MutableMapping[str, Any]
    ) -> None:
        self.base.step_pre_backward(params, optimizers, state, step, info)

    def step_post_backward(
        self,
        params: Params,
        optimizers: Optimizers,
        state: dict,
        step: int,
        info: Mapping[str, Any],
        contact_mask: Tensor | None = None,  # [N] bool
    ) -> dict[str, int]:
        """The base strategy's step with the threshold lowered on `contact_mask` [N]."""
        if self.enabled and contact_mask is not None:
            n = params["means"].shape[0]
            if contact_mask.shape != (n,):
                raise ConfigError(f"ContactGuidedStrategy: contact_mask must be [{n}], got {tuple(contact_mask.shape)}")
            info = dict(info)
            info["grad_threshold_scale"] = torch.where(
                contact_mask,
                torch.tensor(self.grad_factor, device=contact_mask.device),
                torch.tensor(1.0, device=contact_mask.device),
            )
        return self.base.step_post_backward(params, optimizers, state, step, info)
