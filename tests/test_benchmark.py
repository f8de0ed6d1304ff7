"""The contact benchmark: a tiny run end to end, and the targets check."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dytact_core.benchmark import (ROWS, BenchCase, ablation_lines, ablations, error_closed, rewrite_report,
                                   row_names, run_benchmark, run_cases, targets)
from dytact_core.errors import ConfigError
from dytact_core.fit import preset
from dytact_core.synth import SynthConfig


def _rows(base: float, f1: float, psnr: float = 31.0, surfels: int = 1000, mb: float = 1.0, instant: float = 0.7,
          opacity: float = 0.8, worst: float | None = None) -> dict:
    dytact = {"F1": f1, "vertex F1": f1, "instant F1": instant, "PSNR": psnr, "opacity": opacity,
              "surfels": surfels, "MB": mb}
    low = worst if worst is not None else f1
    seeds = [dict(dytact), dict(dytact, **{"F1": low, "vertex F1": low})]
    baseline = {"F1": base, "vertex F1": base, "instant F1": 0.5}
    return {"MANO baseline": baseline, "MANO baseline (per vertex)": dict(baseline),
            "DyTact full": dict(dytact, seeds=seeds), **{name: dict(dytact) for name in ABLATIONS}}


ABLATIONS = ("w/o contact-guided density", "with refinement MLP")


def _status(lines: list[str]) -> list[str]:
    return [line.rsplit("|", 2)[1].strip() for line in lines if line.startswith("| ") and "target" not in line]


def test_targets_report_each_target_met_or_not():
    # 1 - 0.7 (1 - 0.4) = 0.58 and 1 - 0.7 (1 - 0.6) = 0.72 are the F1s that close 30%.
    good = {"a": _rows(0.4, 0.59), "b": _rows(0.6, 0.73, psnr=28.5)}
    assert _status(targets(good, seconds=60)) == ["met"] * 15
    bad = {"a": _rows(0.4, 0.57, worst=0.39, instant=0.5, opacity=0.4),
           "b": _rows(0.6, 0.71, psnr=27.0, surfels=20_001, mb=14.0, worst=0.5)}
    assert _status(targets(bad, seconds=46 * 60)) == ["not met"] * 15
    text = "\n".join(targets(bad, seconds=46 * 60))
    assert "a 0.570 vs 0.400 (+28%)" in text and "b 27.0 dB" in text and "46.0 min" in text
    assert "worst 0.390" in text
    # Each baseline is a target of its own: beating the face-mean one is not enough.
    mixed = {"a": _rows(0.4, 0.59)}
    mixed["a"]["MANO baseline (per vertex)"] = {"F1": 0.5, "vertex F1": 0.5, "instant F1": 0.8}
    assert _status(targets(mixed, seconds=60)) == ["met"] * 5 + ["not met", "met"] * 2 + ["not met"] + ["met"] * 5
    assert "of the per-vertex baseline's error | a 0.590 vs 0.500 (+18%)" in "\n".join(targets(mixed, seconds=60))


def test_ablation_lines_compare_with_the_full_row_and_its_spread():
    rows = _rows(0.4, 0.6)
    rows["DyTact full"]["F1 spread"] = 0.05
    rows["with refinement MLP"].update({"F1": 0.7, "vertex F1": 0.58, "instant F1": 0.6})
    lines = ablation_lines({"a": rows})
    assert "| a | with refinement MLP | +0.100 | -0.020 | -0.100 | yes (spread 0.050) |" in lines
    assert "| a | w/o contact-guided density | +0.000 | +0.000 | +0.000 | no (spread 0.050) |" in lines


def test_error_closed_by_hand():
    assert error_closed(0.58, 0.4) == pytest.approx(0.3)
    assert error_closed(0.3, 0.4) == pytest.approx(-1 / 6)


def test_tiny_benchmark_end_to_end(tmp_path):
    case = BenchCase("tiny grasp", SynthConfig(frames=5, views=3, heldout_views=1, width=48, height=48, seed=3))
    cfg = preset("tiny", iterations=4)
    results = run_benchmark(tmp_path, cfg, [case], log=lambda s: None, seeds=(0, 1))
    rows = results["tiny grasp"]
    assert row_names(rows) == ["MANO baseline", "MANO baseline (per vertex)", "DyTact full", *ABLATIONS]
    assert 0.0 <= rows["MANO baseline (per vertex)"]["vertex F1"] <= 1.0
    for name in row_names(rows)[2:]:
        assert 0.0 <= rows[name]["F1"] <= 1.0 and rows[name]["surfels"] > 0 and rows[name]["fit s/frame"] > 0
        assert 0.0 <= rows[name]["instant F1"] <= 1.0 and 0.0 < rows[name]["opacity"] < 1.0
    assert [r["seed"] for r in rows["DyTact full"]["seeds"]] == [0, 1]
    assert rows["DyTact full"]["F1"] == pytest.approx(np.median([r["F1"] for r in rows["DyTact full"]["seeds"]]))
    report = (tmp_path / "report.md").read_text()
    assert "no refinement MLP" in report and "contacts read on the corrected hand mesh" in report
    assert "| tiny grasp | with refinement MLP |" in report and "## Targets" in report and "## Ablations" in report
    assert (tmp_path / "tiny_grasp_right_contact.png").stat().st_size > 0
    assert (tmp_path / "tiny_grasp_views.png").stat().st_size > 0
    assert json.loads((tmp_path / "results.json").read_text())["results"]["tiny grasp"]["_meta"]["frames"] == 5
    (tmp_path / "report.md").unlink()
    rewrite_report(tmp_path)
    assert (tmp_path / "report.md").read_text() == report


def test_fits_in_worker_processes_give_the_same_rows_as_one_at_a_time(tmp_path):
    # Every fit is seeded, so running them in two spawned processes, in another order,
    # must change nothing but the timings.
    case = BenchCase("tiny grasp", SynthConfig(frames=5, views=3, heldout_views=1, width=40, height=40, seed=5))
    cfg = preset("tiny", iterations=3)
    one = run_cases([case], cfg, tmp_path / "one", log=lambda s: None, seeds=(0, 1))
    logged: list[str] = []
    two = run_cases([case], cfg, tmp_path / "two", log=logged.append, seeds=(0, 1), workers=2)

    def untimed(rows: dict) -> dict:
        out = {}
        for name, row in rows.items():
            row = {k: v for k, v in row.items() if k != "fit s/frame"}
            if "seeds" in row:
                row["seeds"] = [{k: v for k, v in r.items() if k != "fit s/frame"} for r in row["seeds"]]
            out[name] = row
        return out

    assert untimed(two["tiny grasp"]) == untimed(one["tiny grasp"])
    assert list(two["tiny grasp"]) == list(one["tiny grasp"])
    # One log line per fit and for the baseline, and the synthesis in each process that ran a job.
    assert sum("(seed " in line for line in logged) == 4 and sum("MANO baseline:" in line for line in logged) == 1
    for png in ("tiny_grasp_views.png", "tiny_grasp_right_contact.png"):
        assert (tmp_path / "two" / png).read_bytes() == (tmp_path / "one" / png).read_bytes()
    with pytest.raises(ConfigError, match="workers must be >= 1, got 0"):
        run_cases([case], cfg, tmp_path / "none", seeds=(0,), workers=0)


def test_the_refinement_ablation_switches_the_mlp_against_the_config():
    cpu, paper = preset("cpu"), preset("paper")
    assert not cpu.use_refine and ablations(cpu)["with refinement MLP"].use_refine
    assert paper.use_refine and not ablations(paper)["w/o refinement"].use_refine
    assert ROWS == ("MANO baseline", "MANO baseline (per vertex)", "DyTact full")


def test_heatmap_panel_has_row_titles_and_a_colour_bar_in_the_map_colours():
    from dytact_core.viz.heatmap import BAR_W as _BAR_W, TITLE_H as _TITLE_H, colour_bar, heat as _heat, heatmap_panel
    from dytact_core.evaluate import canonical_hand

    V = canonical_hand("right")[0].shape[0]
    gt, pred = np.zeros(V), np.linspace(0.0, 1.0, V)
    with_f1 = heatmap_panel("right", gt, pred, f1=0.5)
    without = heatmap_panel("right", gt, pred)
    tile = 192
    assert with_f1.shape == (2 * (_TITLE_H + tile), 4 * tile + _BAR_W, 3) and with_f1.dtype == np.uint8
    for y0 in (0, _TITLE_H + tile):  # white strips with dark text
        strip = with_f1[y0:y0 + _TITLE_H, :4 * tile]
        assert (strip == 255).mean() > 0.7 and (strip.astype(int).sum(-1) < 200).any()
    # The F1 is written in the prediction's title only.
    differs = np.any(with_f1 != without, axis=-1)
    in_title = differs[_TITLE_H + tile:2 * _TITLE_H + tile]
    assert in_title.any() and differs.sum() == in_title.sum()
    # The bar runs from the colour of contact 1 at the top to that of 0 at the bottom.
    bar = colour_bar(300)
    top, bottom = _TITLE_H + 8, 300 - 8
    one, zero = (_heat(np.full((1, 1), v), np.ones((1, 1)))[0, 0] for v in (1.0, 0.0))
    np.testing.assert_array_equal(bar[top, 10], one)
    np.testing.assert_array_equal(bar[bottom - 1, 10], zero)
