"""`dytact fit` ends with a plain verdict on its fit's quality, next to the contacts it reports.

A capture of random-noise images fits "without complaint" otherwise: the
contact counts look like any others. The verdict comes from the fit health
(dytact_core/fit/health.py), and a fit of a clean synthetic capture must
get the other verdict, so the check can fail both ways.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from dytact_core.cameras import look_at
from dytact_core.capture import Capture, Frame, ManoSequence, save_capture
from dytact_core.fit.cli import verdict
from dytact_nodes.cli import main

FIT = ["--preset", "tiny", "--seed", "0"]


def noise_capture(path, frames: int = 3, width: int = 48, height: int = 36):
    """Two cameras that see uniform noise, a flat hand in front of them, an object cloud: nothing to explain."""
    K = np.array([[45.0, 0.0, width / 2], [0.0, 45.0, height / 2], [0.0, 0.0, 1.0]])
    cameras = [look_at(f"cam{i}", eye, (0.0, 0.0, 0.0), K, width, height)
               for i, eye in enumerate([(0.6, 0.0, 0.3), (0.0, 0.6, 0.3)])]
    rng = np.random.default_rng(0)
    shots = [Frame(stamp_ns=t * 33_333_333,
                   images=[rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in cameras],
                   masks=[np.full((height, width), 255, np.uint8) for _ in cameras])
             for t in range(frames)]
    right = ManoSequence(side="right", global_orient=np.zeros((frames, 3)), hand_pose=np.zeros((frames, 45)),
                         betas=np.zeros((frames, 10)), transl=np.tile([0.0, 0.0, 0.05], (frames, 1)))
    save_capture(Capture(cameras=cameras, frames=shots, hands={"right": right},
                         object_points=rng.normal(0.0, 0.03, (300, 3)),
                         object_colors=np.full((300, 3), 200, np.uint8)), path)
    return path


def _fit(capture, out, capsys, *more: str) -> tuple[list[str], dict]:
    assert main(["fit", str(capture), "--out", str(out), *FIT, *more]) == 0
    lines = capsys.readouterr().out.splitlines()
    return lines, json.loads((out / "summary.json").read_text())


def test_a_fit_of_noise_says_do_not_trust(tmp_path, capsys):
    lines, summary = _fit(noise_capture(tmp_path / "noise"), tmp_path / "fit", capsys, "--iterations", "10")
    psnr = summary["health"]["training_psnr"]
    assert psnr < 20 and summary["health"]["warnings"]
    contact = [line for line in lines if "template vertices ever in contact" in line]
    assert contact and all(line.endswith("(do not trust: see the fit quality below)") for line in contact)
    end = lines[lines.index(next(line for line in lines if line.startswith("fit quality:"))):]
    assert f"training-view PSNR {psnr:.2f} dB" in end[0]
    assert end[1] == "DO NOT TRUST these contacts: the fit failed 1 quality check(s):"
    assert end[2:] == [f"  - training-view PSNR is {psnr:.1f} dB (below 20)"]


@pytest.mark.slow
def test_a_fit_of_a_clean_capture_is_ok(tmp_path, capsys):
    """The cpu preset, shortened: the tiny preset stays below 20 dB on a synthetic capture (17-18 dB)."""
    from dytact_core.synth import SynthConfig, generate_capture

    capture = generate_capture(SynthConfig(views=2, heldout_views=0, frames=5, width=64, height=64, seed=3))
    save_capture(capture, tmp_path / "clean")
    lines, summary = _fit(tmp_path / "clean", tmp_path / "fit", capsys, "--preset", "cpu", "--iterations", "200")
    assert summary["health"]["warnings"] == [] and summary["health"]["training_psnr"] >= 20
    assert not any("do not trust" in line.lower() for line in lines)
    assert lines[-1].startswith("fit quality: OK")


def test_verdict_names_each_failed_check():
    assert verdict([])[0].startswith("fit quality: OK")
    lines = verdict(["training-view PSNR is 9.9 dB (below 20): the fit does not explain", "frames [3] drift: x"])
    assert lines == ["DO NOT TRUST these contacts: the fit failed 2 quality check(s):",
                     "  - training-view PSNR is 9.9 dB (below 20)", "  - frames [3] drift"]
    assert verdict(["a: b"], reasons=False) == [
        "DO NOT TRUST these contacts: the fit failed 1 quality check(s); the WARNING lines say which"]
