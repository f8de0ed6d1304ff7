"""The contact benchmark: a tiny run end to end, and the targets check."""
from __future__ import annotations

import json

from dytact_core.benchmark import ROWS, BenchCase, rewrite_report, run_benchmark, targets
from dytact_core.fit import preset
from dytact_core.synth import SynthConfig


def _rows(f1_base: float, f1: float, psnr: float = 31.0, surfels: int = 1000, mb: float = 1.0) -> dict:
    dytact = {"F1": f1, "PSNR": psnr, "surfels": surfels, "MB": mb}
    return {"MANO baseline": {"F1": f1_base}, **{name: dict(dytact) for name in ROWS[1:]}}


def _status(lines: list[str]) -> list[str]:
    return [line.rsplit("|", 2)[1].strip() for line in lines if line.startswith("| ") and "target" not in line]


def test_targets_report_each_target_met_or_not():
    good = {"a": _rows(0.4, 0.65), "b": _rows(0.3, 0.61)}
    assert _status(targets(good, seconds=60)) == ["met"] * 6
    bad = {"a": _rows(0.4, 0.65), "b": _rows(0.5, 0.55, psnr=25.0, surfels=20_001, mb=14.0)}
    assert _status(targets(bad, seconds=31 * 60)) == ["not met"] * 6
    text = "\n".join(targets(bad, seconds=31 * 60))
    assert "a 1.62x; b 1.10x" in text and "b 25.0 dB" in text and "31.0 min" in text


def test_tiny_benchmark_end_to_end(tmp_path):
    case = BenchCase("tiny grasp", SynthConfig(frames=5, views=3, heldout_views=1, width=48, height=48, seed=3))
    cfg = preset("tiny", iterations=4)
    results = run_benchmark(tmp_path, cfg, [case], log=lambda s: None)
    rows = results["tiny grasp"]
    assert set(ROWS) <= set(rows)
    for name in ROWS[1:]:
        assert 0.0 <= rows[name]["F1"] <= 1.0 and rows[name]["surfels"] > 0 and rows[name]["fit s/frame"] > 0
    report = (tmp_path / "report.md").read_text()
    assert "| tiny grasp | w/o refinement |" in report and "## Targets" in report
    assert (tmp_path / "tiny_grasp_right_contact.png").stat().st_size > 0
    assert (tmp_path / "tiny_grasp_views.png").stat().st_size > 0
    assert json.loads((tmp_path / "results.json").read_text())["results"]["tiny grasp"]["_meta"]["frames"] == 5
    (tmp_path / "report.md").unlink()
    rewrite_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == report
