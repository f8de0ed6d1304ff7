"""The small end-to-end accuracy case that the default test run checks.

A short sphere grasp seen by four cameras over a cluttered background, with
every foreground mask eroded or dilated by up to 2 px, fitted with the cpu
preset's settings at fewer steps. DyTact's accumulated contact must beat the
tracked mesh's (both baselines, rendered and per-vertex F1) by a margin:
`bench/accuracy_margin.py` measures the gains over several capture and
fitting seeds, which is where the test's margin comes from (see
tests/test_accuracy.py).
"""
from __future__ import annotations

from dataclasses import replace

from dytact_core.diagnose import BASELINES, baseline_maps, oracle_maps, score_maps
from dytact_core.fit import FitConfig, preset
from dytact_core.pipeline import estimate_contacts
from dytact_core.synth import SynthConfig, generate_capture

CASE = SynthConfig(object="sphere", scenario="grasp", frames=8, views=4, heldout_views=0, width=112, height=112,
                   background="texture", mask_error_px=2, seed=0)
ITERATIONS = 200


def case_config(**overrides) -> FitConfig:
    """The cpu preset at ITERATIONS steps (plus `overrides`)."""
    return preset("cpu", iterations=ITERATIONS, **overrides)


def gains(capture_seed: int = 0, config: FitConfig | None = None) -> dict[str, float]:
    """DyTact's F1 and vertex F1 minus each baseline's on CASE with `capture_seed`
    (keys "F1 - MANO baseline", ...), plus the raw scores."""
    config = config or case_config()
    capture = generate_capture(replace(CASE, seed=capture_seed))
    result = estimate_contacts(capture, config, progress=False)
    maps = oracle_maps(capture, result.state.model, config, readouts=("DyTact",))["DyTact"]
    ours = score_maps(capture, maps)
    out = {f"DyTact {k}": ours[k] for k in ("F1", "vertex F1")}
    for name, reduce in BASELINES.items():
        base = score_maps(capture, baseline_maps(capture, config.tau, reduce=reduce))
        for k in ("F1", "vertex F1"):
            out[f"{name} {k}"] = base[k]
            out[f"{k} - {name}"] = ours[k] - base[k]
    return out


__all__ = ["CASE", "ITERATIONS", "case_config", "gains"]
