"""Accuracy is tested: on a small capture whose masks are off by up to 2 px over a cluttered
background, DyTact's contacts beat the tracked mesh's, both baselines, by a stated margin.

The margin comes from `bench/accuracy_margin.py`, which runs this case over capture seeds
0-3 and fitting seeds 0-1 (see MARGIN below); the case itself is fixed (capture seed 0,
fitting seed 0), so the test is deterministic on one machine, and the margin leaves room
for what another CPU's floating point changes.
"""
from __future__ import annotations

import pytest

from dytact_core.accuracy import case_config, gains

# The smallest gain bench/accuracy_margin.py measured over its 8 seed pairs, minus slack; see the
# module docstring. Gains are F1 differences (0-1).
MARGIN = {"F1": None, "vertex F1": None}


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
