"""The contact benchmark: DyTact against the MANO-only baseline and its ablations.

For each synthetic capture (sphere grasp, mug grasp, two-hand handover) it
fits the full method and two ablations (no contact-guided density control;
the refinement MLP switched against the preset: added to "cpu", removed
from "paper"), evaluates every row under the MANUS protocol and on
held-out views, and writes a Markdown report with heatmaps and renders.
`bench/contact_benchmark.py` and `dytact eval` both run it.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dytact_core.capture import Capture
from dytact_core.evaluate import (
    contact_metrics,
    heldout_metrics,
    mano_baseline,
    mean_over_sides,
)
from dytact_core.errors import ConfigError
from dytact_core.diagnose import BASELINES, TrueDepths, baseline_maps, instant_f1, oracle_maps, surfel_statistics
from dytact_core.fit import FitConfig, preset
from dytact_core.paths import read_json_object
from dytact_core.pipeline import estimate_contacts
from dytact_core.synth import SynthConfig, generate_capture
from dytact_core.viz.heatmap import heatmap_panel, view_panel, write_png

# The tracked mesh read the way DyTact's readout was (a vertex's value the mean of its faces) and at
# its own vertices, where the truth is defined (dytact_core.diagnose.BASELINES).
BASELINE_ROWS = ("MANO baseline", "MANO baseline (per vertex)")
ROWS = (*BASELINE_ROWS, "DyTact full")  # every capture's first rows; the ablations follow
COLUMNS = ("mIoU", "F1", "F1 spread", "vertex F1", "vertex F1 spread", "instant F1", "PSNR", "SSIM", "opacity",
           "hand mm", "object mm", "surfels", "MB", "fit s/frame")


@dataclass(frozen=True)
class BenchCase:
    name: str
    synth: SynthConfig


def default_cases(frames: int = 12, views: int = 8, heldout: int = 2) -> list[BenchCase]:
    """The three captures of the benchmark, at the synthesizer's automatic resolution
    (the smallest with at most 1.4 mm per pixel at the hand)."""
    common = dict(frames=frames, views=views, heldout_views=heldout, width=None, height=None)
    return [
        BenchCase("sphere grasp", SynthConfig(object="sphere", scenario="grasp", seed=0, **common)),
        BenchCase("mug grasp", SynthConfig(object="mug", scenario="grasp", seed=1, **common)),
        BenchCase("handover", SynthConfig(object="box", scenario="handover", seed=2, **common)),
    ]


def ablations(config: FitConfig) -> dict[str, FitConfig]:
    """The full method and each ablation: one component switched against `config`
    (the refinement MLP is off in the cpu preset, so its row adds it)."""
    refine = "w/o refinement" if config.use_refine else "with refinement MLP"
    return {
        "DyTact full": config,
        "w/o contact-guided density": config.override(**{"density.contact_guided": False}),
        refine: config.override(use_refine=not config.use_refine),
    }


def row_names(rows: dict) -> list[str]:
    """A capture's rows in table order: ROWS (those it has), then its ablations."""
    return [n for n in ROWS if n in rows] + [n for n in rows if n not in ROWS and not n.startswith("_")]


def fit_rows(rows: dict) -> list[str]:
    """A capture's rows that are fits (every row but the baselines), in table order."""
    return [n for n in row_names(rows) if n not in BASELINE_ROWS]


SEEDS = (0, 1, 2)
# Two fits at a time: a fit keeps about one core busy between its parallel
# rasterizer calls, and on this 2-core machine two sharing the cores finished
# in 1.2x the time of one alone (1.7x the throughput).
DEFAULT_WORKERS = 2


def run_case(case: BenchCase, config: FitConfig, out: Path, log=print, seeds: tuple[int, ...] = SEEDS
             ) -> dict[str, dict]:
    """Every row of one capture; writes its PNGs into `out`.

    The full method is fitted once per fitting seed in `seeds` and its row holds
    the medians (each seed's row under "seeds"); each ablation is fitted once,
    with the first seed.
    """
    return run_cases([case], config, out, log, seeds)[case.name]


def fit_jobs(config: FitConfig, seeds: tuple[int, ...] = SEEDS) -> list[tuple[str, FitConfig]]:
    """One capture's fits in table order: the full method per seed, then each ablation
    with the first seed."""
    jobs = [("DyTact full", config.override(seed=s)) for s in seeds]
    return jobs + [(name, cfg.override(seed=seeds[0])) for name, cfg in ablations(config).items()
                   if name != "DyTact full"]


def run_cases(cases: list[BenchCase], config: FitConfig, out: Path, log=print, seeds: tuple[int, ...] = SEEDS,
              workers: int = 1) -> dict[str, dict[str, dict]]:
    """Every row of every case, `workers` fits at a time.

    Each fit is independent and seeded, so the rows do not depend on `workers`
    (only the timings do: fits that share the machine's cores each take
    longer). With workers > 1 the fits run in that many fresh processes, each
    synthesizing the captures it needs once; the log lines arrive as fits
    finish.
    """
    if workers < 1:
        raise ConfigError(f"run_cases: workers must be >= 1, got {workers}")
    out.mkdir(parents=True, exist_ok=True)
    # (index in the capture's fits, -1 for the baseline; the job's arguments)
    baselines: list[tuple[int, tuple]] = [(-1, (case, "MANO baseline", config, out, False)) for case in cases]
    per_case = {case.name: fit_jobs(config, seeds) for case in cases}
    # Interleaved over the cases: on this 2-core machine a large capture's fit shares
    # the cores better with a small one's than with another large one's (two handover
    # fits side by side took 471 s each, one beside a sphere or mug fit 360-379 s).
    fits: list[tuple[int, tuple]] = []
    for i in range(max(len(j) for j in per_case.values())):
        for case in cases:
            if i < len(per_case[case.name]):
                name, cfg = per_case[case.name][i]
                fits.append((i, (case, name, cfg, out, i == 0)))
    results: dict[str, dict[int, dict]] = {case.name: {} for case in cases}

    def collect(job: tuple[int, tuple], done: tuple[dict, list[str]]) -> None:
        for line in done[1]:
            log(line)
        results[job[1][0].name][job[0]] = done[0]

    if workers == 1:
        try:
            for job in baselines + fits:
                collect(job, _run_job(*job[1]))
        finally:
            _CAPTURES.clear()
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: a forked child inherits the parent's numba and torch thread pools.
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            try:
                futures = {pool.submit(_run_job, *job[1]): job for job in baselines + fits}
                for future in as_completed(futures):
                    collect(futures[future], future.result())
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    return {case.name: _assemble(results[case.name], per_case[case.name]) for case in cases}


def _assemble(done: dict[int, dict], jobs: list[tuple[str, FitConfig]]) -> dict[str, dict]:
    """One capture's rows in table order from its finished jobs (by index in `jobs`, -1: the baseline)."""
    rows = {"MANO baseline": dict(done[-1])}
    meta = rows["MANO baseline"].pop("_meta")
    rows["MANO baseline (per vertex)"] = rows["MANO baseline"].pop("_per_vertex")
    rows["DyTact full"] = _median_row([done[i] for i, (name, _) in enumerate(jobs) if name == "DyTact full"])
    for i, (name, _) in enumerate(jobs):
        if name != "DyTact full":
            rows[name] = done[i]
    rows["_meta"] = meta
    return rows


# Per process: captures and their true depth maps, synthesized once for all of a
# capture's fits (deterministic, so every process gets the same capture).
_CAPTURES: dict[BenchCase, tuple[Capture, TrueDepths]] = {}


def _case_capture(case: BenchCase) -> tuple[Capture, TrueDepths, list[str]]:
    lines = []
    if case not in _CAPTURES:
        t0 = time.perf_counter()
        capture = generate_capture(case.synth)
        _CAPTURES[case] = (capture, TrueDepths(capture))
        lines.append(f"[{case.name}] synthesized {capture.num_frames} frames x {capture.num_cameras} views at "
                     f"{capture.cameras[0].width}x{capture.cameras[0].height} in {time.perf_counter() - t0:.1f} s")
    return (*_CAPTURES[case], lines)


def _run_job(case: BenchCase, name: str, cfg: FitConfig, out: Path, panels: bool) -> tuple[dict, list[str]]:
    """One row of one capture: the MANO baseline, or one fit scored every way.
    With `panels`, also writes the capture's heatmap and held-out view PNGs."""
    capture, depths, lines = _case_capture(case)
    slug = case.name.replace(" ", "_")
    if name == "MANO baseline":
        rows = {}
        for row_name, reduce in BASELINES.items():
            base = mano_baseline(capture, cfg.hand_model, cfg.mano_dir, reduce)
            m = contact_metrics(base, capture, hand_model=cfg.hand_model, mano_dir=cfg.mano_dir)
            maps = baseline_maps(capture, cfg.tau, cfg.hand_model, cfg.mano_dir, reduce)
            rows[row_name] = _row(m, instant=instant_f1(capture, maps))
        row = rows["MANO baseline"]
        row["_per_vertex"] = rows["MANO baseline (per vertex)"]
        row["_meta"] = {"frames": capture.num_frames, "views": capture.num_cameras,
                        "resolution": f"{capture.cameras[0].width}x{capture.cameras[0].height}",
                        "mm_per_pixel": capture.meta.get("mm_per_pixel_at_hand", {}).get("max", float("nan")),
                        "slug": slug}
        lines.append(f"[{case.name}] MANO baseline: F1 {row['F1']:.3f}, instant F1 {row['instant F1']:.3f}; "
                     f"per vertex: F1 {row['_per_vertex']['F1']:.3f}, vertex F1 {row['_per_vertex']['vertex F1']:.3f}")
        return row, lines
    t0 = time.perf_counter()
    result = estimate_contacts(capture, cfg, progress=False)
    seconds = time.perf_counter() - t0
    pred = {s: a.per_vertex for s, a in result.accumulated.items()}
    m = contact_metrics(pred, capture, hand_model=cfg.hand_model, mano_dir=cfg.mano_dir)
    views = heldout_metrics(result.state.model, capture, backend=cfg.backend, convention=cfg.convention)
    model = result.state.model
    maps = oracle_maps(capture, model, cfg, readouts=("DyTact",))["DyTact"]
    stats = surfel_statistics(capture, model, frames=list(range(0, capture.num_frames, STATS_EVERY)),
                              depths=depths)
    row = _row(m, views, model.num_surfels(), model.size_bytes() / 2**20, seconds / capture.num_frames,
               instant=instant_f1(capture, maps), stats=stats)
    row["seed"] = cfg.seed
    lines.append(f"[{case.name}] {name} (seed {cfg.seed}): F1 {row['F1']:.3f}, vertex F1 {row['vertex F1']:.3f}, "
                 f"instant F1 {row['instant F1']:.3f}, PSNR {views['psnr']:.2f} dB, opacity {row['opacity']:.2f}, "
                 f"{seconds:.0f} s ({seconds / capture.num_frames:.1f} s/frame)")
    if panels:
        for side in pred:
            panel = heatmap_panel(side, capture.gt.accumulated[side], pred[side], cfg.hand_model, f1=m[side]["f1"])
            write_png(out / f"{slug}_{side}_contact.png", panel)
        grasp = int(np.argmax([c.sum() for c in capture.gt.contact["right" if "right" in pred else "left"]]))
        write_png(out / f"{slug}_views.png", view_panel(result.state, capture, grasp))
    return row, lines


# Surfel statistics are measured on every n-th frame: their visibility test
# renders the true scene from every training camera.
STATS_EVERY = 4


def _row(metrics: dict, views: dict | None = None, surfels: int | None = None, mb: float | None = None,
         sec: float | None = None, instant: float | None = None, stats: dict | None = None) -> dict:
    return {
        "mIoU": mean_over_sides(metrics, "iou"), "F1": mean_over_sides(metrics, "f1"),
        "vertex IoU": mean_over_sides(metrics, "vertex_iou"), "vertex F1": mean_over_sides(metrics, "vertex_f1"),
        "instant F1": instant,
        "PSNR": views["psnr"] if views else None, "SSIM": views["ssim"] if views else None,
        "opacity": stats["visible hand opacity median"] if stats else None,
        "hand mm": stats["visible hand surfel to true hand mm median"] if stats else None,
        "object mm": stats["object surfel to true object mm median"] if stats else None,
        "surfels": surfels, "MB": mb, "fit s/frame": sec,
    }


def _median_row(rows: list[dict]) -> dict:
    """Medians over seeds, the F1 spreads (max - min) and every seed's row."""
    out: dict = {}
    for key in rows[0]:
        if key == "seed":
            continue
        values = [r[key] for r in rows]
        if any(v is None for v in values):
            out[key] = None
            continue
        med = float(np.median(values))
        out[key] = int(round(med)) if isinstance(values[0], int) else med
    out["F1 spread"] = float(np.ptp([r["F1"] for r in rows]))
    out["vertex F1 spread"] = float(np.ptp([r["vertex F1"] for r in rows]))
    out["seeds"] = rows
    return out


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, int):
        return str(value)
    return f"{value:.3f}" if abs(value) < 10 else f"{value:.2f}"


def table(results: dict[str, dict]) -> str:
    """Markdown table: one block of rows per capture."""
    lines = ["| capture | method | " + " | ".join(COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]
    for case, rows in results.items():
        for name in row_names(rows):
            lines.append(f"| {case} | {name} | " + " | ".join(_fmt(rows[name].get(c)) for c in COLUMNS) + " |")
    return "\n".join(lines)


def run_benchmark(out: Path, config: FitConfig | None = None, cases: list[BenchCase] | None = None,
                  log=print, seeds: tuple[int, ...] = SEEDS, workers: int = 1) -> dict[str, dict]:
    """Run every case (`workers` fits at a time, :func:`run_cases`), print the table and
    write `out/report.md` with its PNGs."""
    config = config or preset("cpu")
    cases = cases or default_cases()
    t0 = time.perf_counter()
    results = run_cases(cases, config, out, log, seeds, workers)
    total = time.perf_counter() - t0
    text = table(results)
    log(text)
    log(f"benchmark took {total / 60:.1f} min")
    (out / "results.json").write_text(json.dumps({"config": config.to_dict(), "results": results,
                                                  "seconds": total, "workers": workers}, indent=1, default=str))
    (out / "report.md").write_text(_report(results, config, total, text, out, workers))
    return results


# The targets for the default configuration on this machine: close at least
# ERROR_CLOSED of the baseline's contact error, F1 >= 1 - (1 - ERROR_CLOSED) (1 - F1_base).
ERROR_CLOSED = 0.3
TARGET_PSNR_ALL, TARGET_PSNR_ONE, TARGET_OPACITY = 28.0, 30.0, 0.5
TARGET_SURFELS, TARGET_MB, TARGET_MINUTES = 20_000, 13.0, 45.0


def error_closed(f1: float, f1_base: float) -> float:
    """Share of the baseline's error 1 - F1_base that F1 removes (negative: worse than the baseline)."""
    return (f1 - f1_base) / (1.0 - f1_base) if f1_base < 1.0 else 0.0


def targets(results: dict, seconds: float) -> list[str]:
    """Markdown lines: each target, the measured value per capture, met or not."""
    full = {case: rows["DyTact full"] for case, rows in results.items()}

    def line(name: str, values: dict[str, str], ok: bool) -> str:
        measured = "; ".join(f"{case} {v}" for case, v in values.items())
        return f"| {name} | {measured} | {'met' if ok else 'not met'} |"

    out = ["## Targets", "", "| target (DyTact full, median of the seeds) | measured | |", "|---|---|---|"]
    for base_name in BASELINE_ROWS:
        base = {case: rows[base_name] for case, rows in results.items() if base_name in rows}
        if not base:  # results written before the per-vertex baseline existed
            continue
        which = "the baseline's" if base_name == "MANO baseline" else "the per-vertex baseline's"
        for key in ("F1", "vertex F1"):
            closed = {c: error_closed(full[c][key], base[c][key]) for c in base}
            out.append(line(f"{key} closes >= {ERROR_CLOSED:.0%} of {which} error",
                            {c: f"{full[c][key]:.3f} vs {base[c][key]:.3f} ({closed[c]:+.0%})" for c in base},
                            all(v >= ERROR_CLOSED for v in closed.values())))
            worst = {c: min(r[key] for r in full[c].get("seeds", [full[c]])) for c in base}
            out.append(line(f"no seed's {key} below {which}", {c: f"worst {worst[c]:.3f}" for c in base},
                            all(worst[c] >= base[c][key] for c in base)))
        out.append(line(f"instant F1 above {which}",
                        {c: f"{full[c]['instant F1']:.3f} vs {base[c]['instant F1']:.3f}" for c in base},
                        all(full[c]["instant F1"] > base[c]["instant F1"] for c in base)))
    out += [
        line(f"held-out PSNR >= {TARGET_PSNR_ALL:.0f} dB everywhere, >= {TARGET_PSNR_ONE:.0f} dB once",
             {c: f"{r['PSNR']:.1f} dB" for c, r in full.items()},
             all(r["PSNR"] >= TARGET_PSNR_ALL for r in full.values())
             and any(r["PSNR"] >= TARGET_PSNR_ONE for r in full.values())),
        line(f"median opacity of visible hand surfels >= {TARGET_OPACITY}",
             {c: f"{r['opacity']:.2f}" for c, r in full.items()},
             all(r["opacity"] >= TARGET_OPACITY for r in full.values())),
        line(f"<= {TARGET_SURFELS} surfels (every row)",
             {c: str(max(rows[n]["surfels"] for n in fit_rows(rows))) for c, rows in results.items()},
             all(rows[n]["surfels"] <= TARGET_SURFELS for rows in results.values() for n in fit_rows(rows))),
        line(f"<= {TARGET_MB:.0f} MB (every row)",
             {c: f"{max(rows[n]['MB'] for n in fit_rows(rows)):.2f} MB" for c, rows in results.items()},
             all(rows[n]["MB"] <= TARGET_MB for rows in results.values() for n in fit_rows(rows))),
        f"| whole benchmark <= {TARGET_MINUTES:.0f} min | {seconds / 60:.1f} min | "
        f"{'met' if seconds <= TARGET_MINUTES * 60 else 'not met'} |",
    ]
    return out


def ablation_lines(results: dict) -> list[str]:
    """Markdown: each ablation's change against the full row, and whether the F1
    change is larger than the spread of the full row's seeds (one seed per ablation)."""
    out = ["## Ablations", "",
           "Each ablation is one fit (the first seed); a change counts as beyond noise when it is larger "
           "than the max - min spread of the full row's seeds on that capture.", "",
           "| capture | row | F1 change | vertex F1 change | instant F1 change | F1 change beyond the seeds' spread |",
           "|---|---|---|---|---|---|"]
    for case, rows in results.items():
        full = rows["DyTact full"]
        spread = full.get("F1 spread") or 0.0
        for name in fit_rows(rows)[1:]:
            d = {k: rows[name][k] - full[k] for k in ("F1", "vertex F1", "instant F1")}
            beyond = "yes" if abs(d["F1"]) > spread else "no"
            out.append(f"| {case} | {name} | {d['F1']:+.3f} | {d['vertex F1']:+.3f} | {d['instant F1']:+.3f} | "
                       f"{beyond} (spread {spread:.3f}) |")
    return out


def rewrite_report(out: Path) -> None:
    """Write `out/report.md` again from `out/results.json` (no fitting)."""
    saved = read_json_object(out / "results.json", ConfigError)
    config = FitConfig.from_dict(saved["config"])
    results = saved["results"]
    (out / "report.md").write_text(_report(results, config, saved["seconds"], table(results), out,
                                           saved.get("workers", 1)))


def _report(results: dict, config: FitConfig, seconds: float, text: str, out: Path, workers: int = 1) -> str:
    mlp = f"refinement MLP {config.refine.depth}x{config.refine.width}" if config.use_refine else "no refinement MLP"
    readout = "corrected hand mesh" if config.hand_readout == "mesh" else "hand surfels"
    k = config.cameras_per_step
    cameras = "all cameras" if k == 0 else f"{k} camera{'s' if k > 1 else ''}"
    lines = [
        "# DyTact contact benchmark", "",
        f"Preset `{config.preset}`: {config.iterations} steps per window, {cameras} per step, {mlp}, "
        f"{config.surfels_per_face} surfels per face, "
        f"contacts read on the {readout}, tau = {config.tau * 1e3:.1f} mm. "
        f"Total time {seconds / 60:.1f} min on this machine, "
        f"{'one fit' if workers == 1 else f'{workers} fits'} at a time.", "",
    ]
    for case, rows in results.items():
        meta = rows["_meta"]
        lines.append(f"- {case}: {meta['frames']} frames, {meta['views']} training views at "
                     f"{meta['resolution']} ({meta['mm_per_pixel']} mm per pixel at the hand, worst view)")
    lines += ["", text, "",
              "Contact metrics follow the MANUS protocol: accumulated maps clipped to [0, 1], rendered on the "
              "canonical hand from 8 cameras around it, binarised at 0.5; per-vertex metrics need no "
              "rendering. Instant F1 pools every frame and vertex, each frame's per-vertex map binarised at 0.5 "
              "like the accumulated one. PSNR/SSIM are on held-out cameras, background masked to black. "
              "Opacity is the median over hand surfels that some training camera sees (judged against the "
              "true scene's depth); hand mm and object mm are the median distances of the visible hand "
              "surfels and of the object surfels to the true surfaces. The full row is the median over "
              f"fitting seeds {', '.join(str(s['seed']) for s in next(iter(results.values()))['DyTact full'].get('seeds', []))}"
              " (spread: max - min); the ablations use the first seed. Fit s/frame is each fit's wall time"
              + (" while other fits shared the machine's cores, so longer than the same fit alone." if workers > 1
                 else "."), ""]
    lines += targets(results, seconds) + [""] + ablation_lines(results) + [""]
    for case, rows in results.items():
        slug = rows["_meta"]["slug"]
        lines.append(f"## {case}")
        for png in sorted(out.glob(f"{slug}_*_contact.png")):
            lines.append(f"Ground truth (top) and DyTact (bottom) accumulated contact: ![]({png.name})")
        lines.append(f"Held-out views, truth (top) and render (bottom): ![]({slug}_views.png)")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("bench_out/contact"))
    p.add_argument("--preset", default="cpu")
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), help="fitting seeds of the full row")
    p.add_argument("--workers", type=int, default=DEFAULT_WORKERS,
                   help=f"fits run at a time, each in its own process (default {DEFAULT_WORKERS}); the rows do not "
                        "depend on it")
    p.add_argument("--report-only", action="store_true",
                   help="rewrite OUT/report.md from OUT/results.json without fitting")
    args = p.parse_args(argv)
    if args.report_only:
        if not (args.out / "results.json").is_file():
            print(f"{args.out / 'results.json'}: no results to report (run the benchmark first)", file=sys.stderr)
            return 2
        rewrite_report(args.out)
        print(f"wrote {args.out / 'report.md'}")
        return 0
    if args.workers < 1:
        print(f"--workers must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    from dytact_core.fit.cli import parse_overrides

    overrides = parse_overrides(args.set)
    if args.iterations:
        overrides["iterations"] = args.iterations
    cfg = preset(args.preset, **overrides)
    run_benchmark(args.out, cfg, default_cases(args.frames, args.views),
                  log=lambda s: print(s, flush=True, file=sys.stdout), seeds=tuple(args.seeds), workers=args.workers)
    return 0
