"""How the object track is chosen, frame by frame: every pose candidate's error against the truth.

Fits one ladder capture (window 0..T) and prints, at the window's first
choice of each frame's object pose and at every re-tracking step, each
candidate's pose error (mm, the true centroid moved by the fitted pose
against the true pose) next to its image error (what the choice goes by),
the pose chosen, and the image error of the true pose itself. A frame where
the truth renders better than the chosen pose was lost by the choice; a
frame where it renders worse was lost by the images (the model cannot yet
tell). With --first-only it makes only the window's first choice (no
fitting, seconds), both ways: by the training images and by the hands'
geometry alone (the rule used without images).

    .venv/bin/python bench/object_track.py [--set test] [--case "mug grasp 4747"] [--rung clean]
        [--fit KEY=VALUE ...] [--first-only]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from dytact_core.diagnose import object_pose_errors
from dytact_core.errors import DytactError
from dytact_core.fit import FitData, preset
from dytact_core.fit import tracking, window
from dytact_core.fit.state import init_state
from dytact_core.fit.cli import parse_overrides
from dytact_core.ladder import CASE_SETS, RUNGS, rung_case
from dytact_core.synth import generate_capture


def true_pose_score(capture, obj, frame: int, score) -> float:
    """The image error with `frame`'s pose set to the truth (relative to frame 0), then put back."""
    gt = capture.gt
    rel = gt.object_poses[frame] @ np.linalg.inv(gt.object_poses[0])
    q, t = obj.pose_quats[frame].clone(), obj.pose_trans[frame].clone()
    with torch.no_grad():
        obj.pose_quats[frame], obj.pose_trans[frame] = tracking.pose_tensors(obj, rel)
        truth = score()
        obj.pose_quats[frame], obj.pose_trans[frame] = q, t
    return truth


def first_choices(capture, config) -> None:
    for label, data in (("by images", FitData.from_capture(capture, config)), ("by geometry", None)):
        state = init_state(capture, config)
        window._begin_window(state, 0, capture.num_frames, data)
        errors = object_pose_errors(capture, state.model)
        print(f"first choice {label:11s}: max {max(errors):6.1f} mm, per frame " + " ".join(f"{e:.0f}" for e in errors))


def traced_fit(capture, config) -> None:
    state = init_state(capture, config)
    data = FitData.from_capture(capture, config)
    image_error, choose = tracking._image_error, tracking.init_object_pose
    candidates: list[tuple[float, float]] = []

    def traced_error(model, data, frame, cfg):
        score = image_error(model, data, frame, cfg)

        def traced() -> float:
            err = score()
            candidates.append((object_pose_errors(capture, model)[frame], err))
            return err
        return traced

    def traced_choice(model, obj, frame, follow, score=None, keep_current=False, track=None):
        candidates.clear()
        choose(model, obj, frame, follow, score, keep_current, track)
        if score is None:
            return
        listed = list(candidates)
        chosen = object_pose_errors(capture, model)[frame]
        truth = true_pose_score(capture, obj, frame, score)
        lost = " <- the truth renders better" if listed and truth < min(e for _, e in listed) else ""
        shown = ", ".join(f"{mm:.1f} mm {err:.4f}" for mm, err in listed)
        print(f"  step {state.window_step:4d} frame {frame:2d}: chosen {chosen:5.1f} mm | candidates {shown} | "
              f"truth {truth:.4f}{lost}", flush=True)

    # The window's first choice calls them from window, re-tracking from tracking.
    for module in (window, tracking):
        module._image_error, module.init_object_pose = traced_error, traced_choice
    try:
        state = window.fit_window(capture, (0, capture.num_frames), state, config, data=data, progress=False)
    finally:
        for module in (window, tracking):
            module._image_error, module.init_object_pose = image_error, choose
    print("final pose error per frame (mm): " + " ".join(f"{e:.1f}" for e in object_pose_errors(capture, state.model)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--set", default="test", choices=sorted(CASE_SETS))
    p.add_argument("--case", default="mug grasp 4747", help="a capture of the set (its name, or how it starts)")
    p.add_argument("--rung", default="clean", choices=list(RUNGS))
    p.add_argument("--preset", default="cpu")
    p.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE", help="a FitConfig field")
    p.add_argument("--first-only", action="store_true", help="only the window's first choice, both ways")
    args = p.parse_args(argv)
    try:
        config = preset(args.preset, **parse_overrides(args.fit))
        cases = [c for c in CASE_SETS[args.set]() if c.name.startswith(args.case)]
        if not cases:
            names = ", ".join(repr(c.name) for c in CASE_SETS[args.set]())
            raise DytactError(f"--case {args.case!r}: no capture of set {args.set!r} is named so (it has {names})")
        capture = generate_capture(rung_case(cases[0], args.rung).synth)
        print(f"{cases[0].name} / {args.rung}, {capture.num_frames} frames", flush=True)
        (first_choices if args.first_only else traced_fit)(capture, config)
    except (DytactError, ValueError) as exc:
        print(f"object_track: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
