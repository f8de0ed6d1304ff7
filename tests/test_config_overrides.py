"""`--set KEY=VALUE` and every other way into a FitConfig: values are parsed and checked by the field's type."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dytact_core.errors import ConfigError
from dytact_core.fit import FitConfig, preset
from dytact_core.fit.cli import parse_overrides
from dytact_core.fit.config import _NESTED
from dytact_core.fit.fields import field_types
from dytact_nodes import cli


def _set(*items: str) -> FitConfig:
    return preset("tiny", **parse_overrides(list(items)))


@pytest.mark.parametrize("item,match", [
    ("tau=inf", r"field 'tau' must be a finite number, got 'inf'"),
    ("tau=Infinity", r"field 'tau' must be a finite number, got 'Infinity'"),
    ("tau=nan", r"field 'tau' must be a finite number, got 'nan'"),
    ("tau=-Infinity", r"field 'tau' must be a finite number, got '-Infinity'"),
    ("tau=abc", r"field 'tau' must be a number, got 'abc'"),
    ("iterations=abc", r"field 'iterations' must be an integer, got 'abc'"),
    ("iterations=1.5", r"field 'iterations' must be an integer, got '1.5'"),
    ("window=1.5", r"field 'window' must be an integer, got '1.5'"),
    ("seed=abc", r"field 'seed' must be an integer, got 'abc'"),
    ("density.refine_every=1e3", r"field 'density.refine_every' must be an integer, got '1e3'"),
    ("density.enabled=maybe", r"field 'density.enabled' must be true or false .*got 'maybe'"),
    ("use_refine=2", r"field 'use_refine' must be true or false .*got '2'"),
    ("lr=5", r"field 'lr' is a section, not a value: set one of its fields \('lr.<name>'.*got '5'"),
    ("density=false", r"field 'density' is a section"),
    ("background=5", r"field 'background' must be 3 values, got '5'"),
    ("background=0,0", r"field 'background' must be 3 values, got '0,0'"),
    ("background=0,nan,0", r"field 'background\[1\]' must be a finite number"),
    ("losses.rgb=inf", r"field 'losses.rgb' must be a finite number, got 'inf'"),
    ("device=nonsense", r"field 'device' is 'nonsense', not a torch device; devices here: \['cpu'"),
    ("vertex_values=mean", r"field 'vertex_values' must be one of \('faces', 'corners'\), got 'mean'"),
    ("nope=1", r"unknown field 'nope'"),
    ("=1", r"--set: expected KEY=VALUE, got '=1'"),
    ("tau", r"--set: expected KEY=VALUE, got 'tau'"),
])
def test_bad_set_values_are_config_errors(item, match):
    with pytest.raises(ConfigError, match=match):
        _set(item)


def test_corner_vertex_values_need_the_mesh_readout():
    assert _set("vertex_values=corners").reduce == "corners"
    assert _set("vertex_values=faces").reduce == "mean"
    with pytest.raises(ConfigError, match="'vertex_values' 'corners' needs hand_readout 'mesh', got 'surfels'"):
        _set("vertex_values=corners", "hand_readout=surfels")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_lists_the_devices():
    with pytest.raises(ConfigError, match=r"field 'device' is 'cuda', which this machine does not have; "
                                          r"devices here: \['cpu'\]"):
        _set("device=cuda")


def test_set_values_take_their_field_type():
    cfg = _set("iterations=7", "tau=5e-3", "density.enabled=FALSE", "use_refine=no", "background=[0.5, 1, 0]",
               "mano_dir=null", "backend=torch", "lr.colors=1", "refine.depth=+3", "device=cpu:0")
    assert cfg.iterations == 7 and cfg.tau == 0.005 and cfg.density.enabled is False and cfg.use_refine is False
    assert cfg.background == (0.5, 1.0, 0.0) and cfg.mano_dir is None and cfg.backend == "torch"
    assert isinstance(cfg.lr.colors, float) and cfg.lr.colors == 1.0 and cfg.refine.depth == 3
    assert _set("mano_dir=/opt/mano").mano_dir == "/opt/mano"
    assert _set("density.enabled=on").density.enabled is True


def test_python_values_are_checked_too():
    with pytest.raises(ConfigError, match=r"field 'tau' must be a finite number, got inf"):
        FitConfig(tau=float("inf"))
    with pytest.raises(ConfigError, match=r"field 'iterations' must be an integer, got 1.5"):
        preset("tiny", iterations=1.5)
    with pytest.raises(ConfigError, match=r"field 'use_refine' must be true or false, got 1"):
        preset("tiny", use_refine=1)
    with pytest.raises(ConfigError, match=r"field 'lr' is a section"):
        preset("tiny", lr={"colors": 0.1})


def test_config_from_a_file_is_checked():
    d = preset("tiny").to_dict()
    with pytest.raises(ConfigError, match=r"FitConfig: field 'iterations' must be an integer, got '30'"):
        FitConfig.from_dict({**d, "iterations": "30"})
    with pytest.raises(ConfigError, match=r"FitConfig: field 'lr' is a section, not a value"):
        FitConfig.from_dict({**d, "lr": 5})
    with pytest.raises(ConfigError, match=r"FitConfig.density: field 'enabled' must be true or false, got 'no'"):
        FitConfig.from_dict({**d, "density": {**d["density"], "enabled": "no"}})
    with pytest.raises(ConfigError, match=r"FitConfig: expected a mapping of fields, got \[1\]"):
        FitConfig.from_dict([1])


def test_the_command_line_gives_one_line_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ["dytact_core.fit.cli"])
    cap = tmp_path / "missing"
    assert cli.main(["fit", str(cap), "--out", str(tmp_path / "o"), "--set", "tau=Infinity"]) == 2
    err = capsys.readouterr().err
    assert err == "dytact fit: error: FitConfig: field 'tau' must be a finite number, got 'Infinity'\n"
    assert cli.main(["fit", str(cap), "--out", str(tmp_path / "o"), "--device", "nonsense"]) == 2
    assert "field 'device' is 'nonsense', not a torch device; devices here: ['cpu'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# -- fuzz ---------------------------------------------------------------------------------

def _keys() -> list[str]:
    keys = [f.name for f in dataclasses.fields(FitConfig)]
    keys += [f"{head}.{f.name}" for head, cls in _NESTED.items() for f in dataclasses.fields(cls)]
    return keys + ["nope", "lr.nope", "tau.x", ""]


_WORDS = st.sampled_from(["inf", "-inf", "nan", "Infinity", "NaN", "true", "false", "maybe", "null", "none",
                          "1", "0", "-1", "1.5", "1e3", "1e-3", "abc", "[1,2,3]", "(0, 0, 0)", "0,0,0", "",
                          " ", "1,,2", "[", "cuda", "cpu", "torch", "mano", "10000000000000000000000", "5e400"])
_TEXT = st.one_of(_WORDS, st.text(max_size=12), st.floats().map(repr), st.integers().map(str))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(items=st.lists(st.tuples(st.sampled_from(_keys()), _TEXT), min_size=1, max_size=3))
def test_fuzzed_set_values_give_config_errors_or_typed_configs(items):
    try:
        cfg = _set(*(f"{k}={v}" for k, v in items))
    except ConfigError:
        return
    # Accepted: every field holds a value of its type (finite floats, real booleans).
    for f in dataclasses.fields(FitConfig):
        value, hint = getattr(cfg, f.name), field_types(FitConfig)[f.name]
        if hint in (int, float, bool, str):
            assert type(value) is hint, (f.name, value)
    for head, cls in _NESTED.items():
        for f in dataclasses.fields(cls):
            assert type(getattr(getattr(cfg, head), f.name)) is field_types(cls)[f.name], (head, f.name)
