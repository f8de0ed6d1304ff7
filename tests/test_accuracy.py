"""Accuracy is tested: on a small capture whose masks are off by up to 2 px over a cluttered
background, DyTact's contacts beat the tracked mesh's, both baselines, by a stated margin.

The case is fixed (capture seed 0, fitting seed 0), so the test is deterministic on one
machine. Its margin comes from `bench/accuracy_margin.py`: over fitting seeds 0 and 1 of
this capture the smallest gains were +0.171 (F1, against the per-vertex baseline) and
+0.307 (vertex F1); the margin is about half of that, room for what another CPU's
floating point or a small change of the method moves. The same small case (4 views,
112 px, 200 steps) on capture seeds 1 and 2 gained -0.166 to +0.105: it guards this
capture against a regression, it is not evidence that every small capture is won.
"""
from __future__ import annotations

import pytest

from dytact_core.accuracy import case_config, gains

# About half the smallest gain bench/accuracy_margin.py measured on this capture (module docstring).
MARGIN = {"F1": 0.08, "vertex F1": 0.15}


@pytest.fixture(scope="module")
def measured():
    return gains(0, case_config(seed=0))


@pytest.mark.parametrize("key", ["F1", "vertex F1"])
@pytest.mark.parametrize("baseline", ["MANO baseline", "MANO baseline (per vertex)"])
def test_dytact_beats_the_tracked_mesh(measured, key, baseline):
    gain = measured[f"{key} - {baseline}"]
    assert gain >= MARGIN[key], (f"DyTact {key} {measured[f'DyTact {key}']:.3f} against {baseline} "
                                 f"{measured[f'{baseline} {key}']:.3f}: gain {gain:+.3f}, below the margin "
                                 f"{MARGIN[key]:+.3f}")
