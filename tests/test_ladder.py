"""The realism ladder's scoring and report (dytact_core.ladder)."""
from __future__ import annotations

import numpy as np
import pytest

from dytact_core.benchmark import BenchCase, error_closed
from dytact_core.diagnose import BASELINES
from dytact_core.fit import preset
from dytact_core.ladder import RUNGS, _closed_by_hand, rung_case, run_one, summary_lines
from dytact_core.synth import SynthConfig


def _row(case: str, ours: dict[str, float], bases: dict[str, dict[str, float]]) -> dict:
    """A ladder row with per-hand vertex F1 / F1 (instant F1 0.5), pooled as the mean."""
    def scores(by_side):
        sides = {s: {"F1": v, "vertex F1": v, "instant F1": 0.5} for s, v in by_side.items()}
        return {k: float(np.mean([r[k] for r in sides.values()])) for k in ("F1", "vertex F1", "instant F1")}, sides

    row = {"case": case, "PSNR": 28.0, "object pose error mm max": 1.0}
    for name, by_side in {"DyTact (corners)": ours, **bases}.items():
        row[name], row[f"{name} by hand"] = scores(by_side)
    return row


def test_worst_closed_counts_each_hand():
    """Pooled, DyTact closes half of both baselines' error; its right hand loses to them."""
    bases = {b: {"left": 0.6, "right": 0.8} for b in BASELINES}
    row = _row("handover / clean", {"left": 0.98, "right": 0.78}, bases)
    closed = _closed_by_hand([row], "DyTact (corners)", "vertex F1")
    assert closed == pytest.approx([error_closed(0.98, 0.6)] * 2 + [error_closed(0.78, 0.8)] * 2)
    pooled = error_closed(row["DyTact (corners)"]["vertex F1"], 0.7)
    assert pooled > 0.5
    line = summary_lines([row], "DyTact (corners)")[-1]
    assert f"{error_closed(0.78, 0.8):+.0%}" in line  # the right hand's loss, not the pooled gain
    # Rows from before the per-hand scores: the pooled numbers alone.
    old = {k: v for k, v in row.items() if not k.endswith("by hand")}
    assert _closed_by_hand([old], "DyTact (corners)", "vertex F1") == []
    assert f"{pooled:+.0%}" in summary_lines([old], "DyTact (corners)")[-1]


@pytest.mark.slow  # a whole (tiny) fit and every readout: about 15 s idle
def test_run_one_scores_every_hand_and_readout():
    case = rung_case(BenchCase("handover", SynthConfig(object="box", scenario="handover", frames=7, views=2,
                                                       heldout_views=1, width=64, height=64, supersample=1,
                                                       object_points=200, seed=1)), "clean")
    row = run_one(case, preset("tiny", iterations=3))
    for name in [*BASELINES, "DyTact (faces)", "DyTact (corners)"]:
        assert set(row[f"{name} by hand"]) == {"left", "right"}
        for key in ("vertex F1", "instant F1"):
            pooled = np.mean([row[f"{name} by hand"][s][key] for s in ("left", "right")])
            assert row[name][key] == pytest.approx(pooled)
    assert len(row["object pose error mm per frame"]) == 7
    assert row["case"] == "handover / clean" and np.isfinite(row["PSNR"])


def test_rungs_are_known():
    with pytest.raises(Exception, match="unknown rung"):
        rung_case(BenchCase("x", SynthConfig()), "no such rung")
    assert "clean" in RUNGS and RUNGS["clean"] == {}
