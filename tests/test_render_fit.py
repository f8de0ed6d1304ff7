"""Optimization parity: fitting surfels to an image with the numba kernel
reaches the same loss as fitting with the PyTorch reference (same init, same
optimizer). Fitting is chaotic: tiny per-step differences (the float32
reference's own rounding in the h_u x h_v cross product is ~1e-5 relative)
grow with the number of steps, so the tolerance is set for the step count.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dytact_core.cameras import intrinsics, look_at
from dytact_core.render import rasterize

SIZE, N = 32, 50


def _scene(seed: int, dtype) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)
    return dict(
        means=torch.tensor(rng.normal(scale=0.12, size=(N, 3)), dtype=dtype),
        quats=torch.tensor(rng.normal(size=(N, 4)), dtype=dtype),
        log_scales=torch.tensor(np.log(rng.uniform(0.03, 0.08, size=(N, 2))), dtype=dtype),
        logit_opacities=torch.tensor(rng.normal(size=N), dtype=dtype),
        colors=torch.tensor(rng.uniform(0, 1, size=(N, 3)), dtype=dtype),
    )


def _fit(backend: str, dtype, steps: int) -> list[float]:
    cam = look_at("c", (0.0, -1.0, 0.0), (0.0, 0.0, 0.0), intrinsics(50.0, SIZE, SIZE), SIZE, SIZE)
    viewmats = torch.tensor(cam.viewmat, dtype=dtype)[None]
    Ks = torch.tensor(cam.K, dtype=dtype)[None]

    def render(p: dict[str, torch.Tensor], backend: str) -> torch.Tensor:
        return rasterize(
            p["means"], p["quats"], p["log_scales"].exp(), torch.sigmoid(p["logit_opacities"]),
            p["colors"], viewmats, Ks, SIZE, SIZE, backend=backend,
        ).colors

    with torch.no_grad():
        target = render(_scene(1, dtype), "torch")  # [1, H, W, 3]
    params = {k: v.requires_grad_(True) for k, v in _scene(2, dtype).items()}
    optimizer = torch.optim.Adam(params.values(), lr=0.01)
    losses = []
    for _ in range(steps):
        loss = ((render(params, backend) - target) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


def _check(dtype, steps: int, rel_tol: float, best: bool = False) -> None:
    ref = _fit("torch", dtype, steps)
    cpu = _fit("cpu", dtype, steps)
    assert ref[0] == pytest.approx(cpu[0], rel=1e-5)
    assert cpu[-1] < ref[0] / 20, "the fit should reduce the loss a lot"
    if best:
        assert min(cpu) == pytest.approx(min(ref), rel=rel_tol)
    else:
        assert cpu[-1] == pytest.approx(ref[-1], rel=rel_tol)


def test_fit_with_kernel_reaches_reference_loss():
    # 100 float32 steps: measured 0.3% apart at the end; 2% leaves margin.
    _check(torch.float32, 100, rel_tol=2e-2)


@pytest.mark.slow
def test_fit_with_kernel_reaches_reference_loss_long():
    # 300 float64 steps. The two runs agree to 1e-16 for 40 steps, then the
    # summation-order difference grows about 10x every 10 steps (1e-8 at 110,
    # 1e-2 at 150): past that they are two different descents of the same
    # problem, and Adam (lr 0.01) spikes late in both. So compare the best
    # losses reached, which were 12% apart when measured; 25% allows for that
    # spread, while a wrong gradient would stall far above (the loss falls 150x).
    _check(torch.float64, 300, rel_tol=0.25, best=True)
