"""bench/gpu_check.py without a GPU: its arguments parse, and it exits cleanly."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

_PATH = Path(__file__).resolve().parent.parent / "bench" / "gpu_check.py"


def _gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", _PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_arguments_parse():
    gc = _gpu_check()
    args = gc.parse_args(["--parts", "parity", "fit", "--steps", "20", "--repeats", "2"])
    assert args.parts == ["parity", "fit"] and args.steps == 20 and args.repeats == 2
    assert gc.parse_args([]).parts == list(gc.PARTS)


@pytest.mark.parametrize("argv", [["--parts", "render"], ["--steps", "0"], ["--budget", "-1"], ["--repeats", "x"]])
def test_bad_arguments_exit_with_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as stop:
        _gpu_check().parse_args(argv)
    assert stop.value.code == 2
    assert "usage:" in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here: the check would run")
def test_without_cuda_it_says_so_and_exits_0(capsys):
    assert _gpu_check().main(["--parts", "timing"]) == 0
    out = capsys.readouterr().out
    assert "no CUDA device here" in out and "nothing to check" in out
