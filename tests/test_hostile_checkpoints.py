"""Hostile checkpoints (issue 29, "should fix"): load_checkpoint checks every field's form, shapes,
surfel counts and finiteness, and raises FitError naming the file and the field."""
from __future__ import annotations

import copy

import pytest
import torch

from dytact_core.errors import FitError
from dytact_core.fit import fit_window, init_state, load_checkpoint, preset, save_checkpoint
from dytact_core.synth import SynthConfig, generate_capture


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    capture = generate_capture(SynthConfig(views=2, heldout_views=0, frames=5, width=32, height=32, seed=3))
    config = preset("tiny", iterations=2, threads=1, window=3)
    state = fit_window(capture, (0, 3), init_state(capture, config), progress=False)
    path = save_checkpoint(state, tmp_path_factory.mktemp("ck") / "checkpoint.pt")
    return capture, torch.load(path, weights_only=True)


def _edited(saved, tmp_path, edit):
    payload = copy.deepcopy(saved[1])
    edit(payload)
    path = tmp_path / "checkpoint.pt"
    torch.save(payload, path)
    return path


def test_the_checkpoint_as_saved_loads(saved, tmp_path):
    state = load_checkpoint(_edited(saved, tmp_path, lambda p: None), saved[0])
    assert state.step == 2 and state.fitted_until == 3


def _set(field: str, value):
    def edit(payload):
        *head, last = field.split("/")
        target = payload
        for k in head:
            target = target[int(k) if k.isdigit() else k]
        if value is KeyError:
            del target[last]
        else:
            target[last] = value(target[last]) if callable(value) else value
    return edit


@pytest.mark.parametrize("edit, match", [
    (_set("model", {}), r"field 'model.objects.0.pose_quats' is missing, expected a \(T >= 1, 4\) tensor"),
    (_set("model", [1, 2]), r"field 'model' is list, expected a mapping of tensors"),
    (_set("model/lighting.coeffs", KeyError), r"field 'model' does not match the capture's model: lacks "
                                              r"\['lighting.coeffs'\]"),
    (_set("model/hands.right.params.means", lambda t: t[:-1]),
     r"field 'model.hands.right.params.means' has \d+ surfels, field 'model.hands.right.params.colors' \d+: the "
     r"surfel counts of group 'hand_right' disagree"),
    (_set("model/objects.0.params.means", lambda t: t.index_fill(0, torch.tensor([4]), float("nan"))),
     r"field 'model.objects.0.params.means' has 3 non-finite value\(s\) \(NaN or inf\)"),
    (_set("model/objects.0.params.quats", lambda t: t[:, :3]),
     r"field 'model.objects.0.params.quats' has shape \(\d+, 3\), expected \(N, 4\) surfels"),
    (_set("model/lighting.coeffs", lambda t: t.double()), r"field 'model.lighting.coeffs' is a \(9, 3\) float64 "
                                                           r"tensor, expected a float32 tensor"),
    (_set("model/hands.right.params.face_ids", lambda t: t + 10**6),
     r"field 'model.hands.right.params.face_ids' has face ids in \[\d+, \d+\], the hand mesh has \d+ faces"),
    (_set("optimizers/object0/means/state/0/exp_avg", lambda t: t[:-1]),
     r"field 'optimizers.object0.means.state.0.exp_avg' has shape \(\d+, 3\), its parameter \(\d+, 3\)"),
    (_set("optimizers/object0/means/state/0/exp_avg_sq", lambda t: t * float("inf")),
     r"field 'optimizers.object0.means.state.0.exp_avg_sq' has \d+ non-finite value"),
    (_set("optimizers/lighting", KeyError), r"field 'optimizers' does not hold one state per optimiser"),
    (_set("strategy_states/object0/grad2d", lambda t: t[:5]),
     r"field 'strategy_states.object0.grad2d' has 5 entries, group 'object0' \d+ surfels"),
    (_set("generator", torch.zeros(3)), r"field 'generator' is not a random generator state"),
    (_set("python_rng", "seed"), r"field 'python_rng' is not a random generator state"),
    (_set("counters/step", -5), r"field 'counters.step' is -5, expected an integer >= 0"),
    (_set("counters/window", (0, 99)), r"field 'counters.window' is \(0, 99\), expected null or \[start, stop\)"),
    (_set("counters/fit_seconds", float("nan")), r"field 'counters.fit_seconds' is nan"),
    (_set("history", None), r"field 'history' is NoneType, expected a list"),
])
def test_bad_fields_are_fit_errors_naming_the_field(saved, tmp_path, edit, match):
    with pytest.raises(FitError, match=r"checkpoint\.pt: " + match):
        load_checkpoint(_edited(saved, tmp_path, edit), saved[0])
