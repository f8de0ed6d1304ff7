"""The realism ladder: DyTact against both MANO baselines on captures that differ
from a clean synthetic one the ways a real rig does, one way at a time.

A rung is a set of :class:`~dytact_core.synth.SynthConfig` options (textured
background, masks off by a few pixels, no masks, ...) applied to a capture;
the ground truth stays exact, so every rung is scored against the same truth.
Captures come in two sets: "dev" (the contact benchmark's three, the only ones
settings may be chosen on) and "test" (scored, never used to choose).

Each fit is scored every way the diagnosis reads contacts: the rendered (MANUS)
F1, the per-vertex F1 and the per-frame ("instant") F1 of DyTact's readout with
a vertex's value taken over its faces and at the vertex itself, against the
tracked mesh read both ways (the two baselines); plus held-out and
training-view PSNR and the object's worst per-frame pose error.
`bench/realism.py` runs it.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from dytact_core.benchmark import BenchCase, default_cases, error_closed
from dytact_core.capture import Capture
from dytact_core.diagnose import BASELINES, baseline_maps, object_pose_errors, oracle_maps, score_maps_by_side
from dytact_core.errors import ConfigError
from dytact_core.evaluate import heldout_metrics
from dytact_core.fit import FitConfig
from dytact_core.fit.config import VERTEX_VALUES
from dytact_core.pipeline import estimate_contacts
from dytact_core.synth import SynthConfig, generate_capture
from dytact_core.synth.generate import REALISM

# Rung name -> the SynthConfig options it sets (on top of the capture's own): each way a
# real rig differs alone, then all of them together ("rig", masks up to 3 px off), and the
# rig without masks, with and without a background plate.
_TEXTURE = {"background": "texture"}
RUNGS: dict[str, dict] = {
    "clean": {},
    "noise and JPEG": {"read_noise": 3.0, "jpeg_quality": 85},
    "exposure and white balance": {"exposure_jitter": 0.15, "white_balance_jitter": 0.15},
    "calibration error": {"calib_rot_deg": 0.1, "calib_transl_mm": 0.5},
    "textured background": _TEXTURE,
    "masks 3 px off": {**_TEXTURE, "mask_error_px": 3},
    "masks with holes and blobs": {**_TEXTURE, "mask_error_px": 2, "mask_holes": 2, "mask_blobs": 2},
    "tracker drift": {"tracker_model": "drift"},
    "tracker drops and swaps": {"tracker_drop_frames": 0.1, "tracker_swap_frames": 0.1},
    "plain object": {"object_texture": "plain"},
    "rig": REALISM["rig"],
    "rig, no masks, plate": {**REALISM["rig"], "masks": False, "background_plate": True},
    "no masks, plate": {**_TEXTURE, "masks": False, "background_plate": True},
    "no masks": {**_TEXTURE, "masks": False},
}


def test_cases(frames: int = 16) -> list[BenchCase]:
    """Captures that are scored and never used to choose a setting: new seeds, the
    cylinder, a second handover, 16 frames (one of them longer)."""
    common = dict(views=8, heldout_views=2)
    return [
        BenchCase("cylinder grasp", SynthConfig(object="cylinder", scenario="grasp", seed=0, frames=frames, **common)),
        BenchCase("mug grasp 4747", SynthConfig(object="mug", scenario="grasp", seed=4747, frames=frames, **common)),
        BenchCase("cylinder handover", SynthConfig(object="cylinder", scenario="handover", seed=5, frames=frames,
                                                   **common)),
        BenchCase("box grasp 24", SynthConfig(object="box", scenario="grasp", seed=9, frames=frames + 8, **common)),
    ]


# dev: the contact benchmark's three captures, the only ones settings are chosen on.
CASE_SETS = {"dev": default_cases, "test": test_cases}


def rung_case(case: BenchCase, rung: str) -> BenchCase:
    """`case` with the options of `rung` (a name of RUNGS)."""
    if rung not in RUNGS:
        raise ConfigError(f"ladder: unknown rung {rung!r}, expected one of {list(RUNGS)}")
    return BenchCase(f"{case.name} / {rung}", replace(case.synth, **RUNGS[rung]))


def score_fit(capture: Capture, result, config: FitConfig) -> dict:
    """Every score of one fit (a :class:`~dytact_core.pipeline.ContactResult` of `capture`)."""
    model = result.state.model
    row: dict = {}
    def scores(name: str, maps: dict[str, np.ndarray]) -> None:  # pooled over hands, and per hand
        sides = score_maps_by_side(capture, maps, config.hand_model, config.mano_dir)
        first = next(iter(sides.values()))
        row[name] = {k: float(np.mean([r[k] for r in sides.values()])) for k in first}
        row[f"{name} by hand"] = sides

    for name, reduce in BASELINES.items():
        scores(name, baseline_maps(capture, config.tau, config.hand_model, config.mano_dir, reduce))
    for values in VERTEX_VALUES:
        cfg = config.override(vertex_values=values)
        scores(f"DyTact ({values})", oracle_maps(capture, model, cfg, hand_model=config.hand_model,
                                                 mano_dir=config.mano_dir, readouts=("DyTact",))["DyTact"])
    views = heldout_metrics(model, capture, backend=config.backend, convention=config.convention)
    pose = object_pose_errors(capture, model)
    row["PSNR"] = views["psnr"]
    row["training PSNR"] = result.health["training_psnr"]
    row["object pose error mm max"] = float(max(pose))
    row["object pose error mm per frame"] = pose
    return row


def run_one(case: BenchCase, config: FitConfig) -> dict:
    """Synthesize `case`, fit it with `config` and score it (:func:`score_fit`)."""
    capture = generate_capture(case.synth)
    t0 = time.perf_counter()
    result = estimate_contacts(capture, config, progress=False)
    row = score_fit(capture, result, config)
    row["fit s"] = time.perf_counter() - t0
    row["case"], row["seed"] = case.name, config.seed
    return row


def summary_lines(rows: list[dict], readout: str) -> list[str]:
    """Markdown: per capture (rung), the medians over seeds of DyTact's `readout`
    ("DyTact (faces)" or "DyTact (corners)") against both baselines. "worst
    closed" is the least share of a baseline's error closed, over both
    baselines, F1 and vertex F1, and each hand on its own as well as pooled."""
    cols = ("F1", "vertex F1", "instant F1")
    out = ["| capture / rung | seeds | " + " | ".join(f"{c} (base / per-vertex base / DyTact)" for c in cols)
           + " | worst closed | PSNR | pose max mm |", "|---|---|" + "---|" * (len(cols) + 3)]
    by_case: dict[str, list[dict]] = {}
    for r in rows:
        by_case.setdefault(r["case"], []).append(r)
    for name, rs in by_case.items():
        cells, closed = [], []
        for c in cols:
            base = rs[0]["MANO baseline"][c]
            vbase = rs[0]["MANO baseline (per vertex)"][c]
            ours = [r[readout][c] for r in rs]
            med = float(np.median(ours))
            cells.append(f"{base:.3f} / {vbase:.3f} / {med:.3f}")
            if c != "instant F1":
                closed += [error_closed(med, base), error_closed(med, vbase)]
                closed += _closed_by_hand(rs, readout, c)
        psnr = float(np.median([r["PSNR"] for r in rs]))
        pose = float(np.median([r["object pose error mm max"] for r in rs]))
        out.append(f"| {name} | {len(rs)} | " + " | ".join(cells) + f" | {min(closed):+.0%} | {psnr:.2f} | "
                   f"{pose:.1f} |")
    return out


def _closed_by_hand(rows: list[dict], readout: str, col: str) -> list[float]:
    """Per hand, the error DyTact's median `col` closes of each baseline's (rows
    written before the per-hand scores have none)."""
    if any(f"{readout} by hand" not in r for r in rows):
        return []
    out = []
    for side in rows[0][f"{readout} by hand"]:
        med = float(np.median([r[f"{readout} by hand"][side][col] for r in rows]))
        out += [error_closed(med, rows[0][f"{b} by hand"][side][col]) for b in BASELINES]
    return out


def run_ladder(cases: list[BenchCase], rungs: list[str], config: FitConfig, seeds: tuple[int, ...],
               out: Path, workers: int = 1, log=print) -> list[dict]:
    """Every rung of every case at every fitting seed; each row is appended to
    `out`/rows.jsonl as soon as its fit is scored (a stopped run keeps what it did)."""
    jobs = [(rung_case(case, rung), config.override(seed=seed)) for case in cases for rung in rungs for seed in seeds]
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []

    def collect(row: dict) -> None:
        rows.append(row)
        with open(out / "rows.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        best = row[f"DyTact ({config.vertex_values})"]
        log(f"[{row['case']}] seed {row['seed']}: F1 {best['F1']:.3f} vertex F1 {best['vertex F1']:.3f} "
            f"instant F1 {best['instant F1']:.3f} (baseline {row['MANO baseline']['F1']:.3f} / "
            f"{row['MANO baseline (per vertex)']['vertex F1']:.3f}), PSNR {row['PSNR']:.2f} dB, "
            f"pose max {row['object pose error mm max']:.1f} mm, {row['fit s']:.0f} s")

    if workers == 1:
        for job in jobs:
            collect(run_one(*job))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(run_one, *job) for job in jobs]
            try:
                for future in as_completed(futures):
                    collect(future.result())
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    return rows


__all__ = ["CASE_SETS", "RUNGS", "run_ladder", "run_one", "rung_case", "score_fit", "summary_lines",
           "test_cases"]
