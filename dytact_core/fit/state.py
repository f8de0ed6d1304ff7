"""The state of a fit (`FitState`) and how a fresh one is built: the model,
one Adam per tensor, the density-control strategies and the RNG."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Sequence

import torch
from torch import Tensor

from dytact_core.capture import Capture
from dytact_core.fit.config import FitConfig
from dytact_core.fit.model import DyTactModel
from dytact_core.surfels import BindingStrategy, ContactGuidedStrategy, DefaultStrategy


@dataclass
class FitState:
    """Everything needed to continue a fit: model, optimisers, strategies, counters.

    `step` counts every optimisation step since the start; `window` is the
    frame range being fitted and `window_step` the steps done in it;
    `fitted_until` is one past the last frame whose window has started
    (frames after it get their object pose from the previous frame).
    """

    config: FitConfig
    model: DyTactModel
    optimizers: dict[str, dict[str, torch.optim.Optimizer]]
    strategies: dict[str, Any]
    strategy_states: dict[str, dict]
    generator: torch.Generator
    step: int = 0
    window: tuple[int, int] | None = None
    window_step: int = 0
    fitted_until: int = 0
    history: list[dict] = field(default_factory=list)
    fit_seconds: float = 0.0


def _adam(params: Sequence[Tensor], lr: float) -> torch.optim.Adam:
    return torch.optim.Adam([{"params": list(params), "lr": lr}], eps=1e-15)


def build_optimizers(model: DyTactModel, config: FitConfig) -> dict[str, dict[str, torch.optim.Optimizer]]:
    """One Adam per resizable tensor (what the strategies need), plus poses and the MLP."""
    lr = config.lr
    opts: dict[str, dict[str, torch.optim.Optimizer]] = {}
    for name, params in model.group_params().items():
        kind = "hand" if name.startswith("hand") else "object"
        rates = {
            "means": getattr(lr, f"{kind}_means"), "quats": getattr(lr, f"{kind}_quats"),
            "scales": getattr(lr, f"{kind}_scales"), "opacities": lr.opacities, "colors": lr.colors,
        }
        opts[name] = {k: _adam([p], rates[k]) for k, p in params.items() if p.requires_grad}
    opts.update(_pose_optimizers(model, config))
    if model.refine is not None:
        opts["refine"] = {"mlp": _adam(model.refine.parameters(), lr.refine)}
    if model.lighting is not None:
        opts["lighting"] = {"coeffs": _adam([model.lighting.coeffs], lr.shading)}
    if model.shape_delta is not None:
        opts["hand_shape"] = {s: _adam([model.shape_delta[s]], lr.hand_shape) for s in model.sides}
    return opts


def _pose_optimizers(model: DyTactModel, config: FitConfig) -> dict[str, dict[str, torch.optim.Optimizer]]:
    """Adams for the per-frame tensors (object poses, hand pose corrections); names end in "_pose"."""
    lr = config.lr
    opts = {f"object{i}_pose": {"pose_quats": _adam([o.pose_quats], lr.pose_quats),
                                "pose_trans": _adam([o.pose_trans], lr.pose_trans)}
            for i, o in enumerate(model.objects)}
    if model.pose_delta is not None:
        opts.update({f"hand_{s}_pose": {"pose_delta": _adam([model.pose_delta[s]], lr.hand_pose),
                                        "transl_delta": _adam([model.transl_delta[s]], lr.hand_transl)}
                     for s in model.sides})
    return opts


def build_strategies(model: DyTactModel, config: FitConfig) -> dict[str, Any]:
    """Binding-inheritance control for hands, regular control for objects, each
    wrapped in the contact-guided strategy (inactive when the ablation turns it off)."""
    d = config.density
    # Every DensityConfig field but the contact-guided ones is a strategy field of the same name.
    common = {k: v for k, v in asdict(d).items() if not k.startswith("contact_")}
    out = {}
    for name in model.group_params():
        base = BindingStrategy(**common) if name.startswith("hand") else DefaultStrategy(**common)
        out[name] = ContactGuidedStrategy(
            base=base, tau=config.tau, grad_factor=d.contact_grad_factor, enabled=d.contact_guided,
        )
    return out


def scene_extent(model: DyTactModel, frames: int) -> float:
    """Radius of the hands' bounding sphere over the first `frames` frames: the 3DGS 'scene scale'."""
    pts = torch.cat([getattr(model, f"vertices_{s}")[:frames].reshape(-1, 3) for s in model.sides])
    center = pts.mean(0)
    return float((pts - center).norm(dim=-1).max())


def init_state(capture: Capture, config: FitConfig) -> FitState:
    """A fresh state: the model initialised from the capture and new optimisers."""
    _set_threads(config)
    torch.manual_seed(config.seed)
    model = DyTactModel.from_capture(capture, config).to(config.device)
    strategies = build_strategies(model, config)
    extent = scene_extent(model, config.window or capture.num_frames)
    return FitState(
        config=config,
        model=model,
        optimizers=build_optimizers(model, config),
        strategies=strategies,
        strategy_states={k: s.initialize_state(scene_scale=extent) for k, s in strategies.items()},
        generator=torch.Generator().manual_seed(config.seed),
    )


def _set_threads(config: FitConfig) -> None:
    # Results are reproducible bit for bit only at a fixed thread count.
    if config.threads:
        torch.set_num_threads(config.threads)



def _rebuild_pose_optimizers(state: FitState) -> None:
    state.optimizers.update(_pose_optimizers(state.model, state.config))


def _clear_pose_moments(state: FitState) -> None:
    for name, opts in state.optimizers.items():
        if name.endswith("_pose"):
            for opt in opts.values():
                opt.state.clear()
