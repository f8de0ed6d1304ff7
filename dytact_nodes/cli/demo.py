"""`dytact demo` (`make demo`): the sample bag through the ROS nodes, scored against its ground truth.

1. Takes ``bags/sample.mcap`` (8 cameras, 16 frames, a right hand grasping
   a sphere, ground truth attached), or synthesizes the same capture when
   the file is missing.
2. Replays it through the player, fitting, contact and recorder nodes over
   DDS on this machine (one process, multi-threaded executor), printing a
   line per fitted window.
3. Prints the contact points of every frame and the accumulated contact F1
   and IoU (MANUS protocol) against the ground truth, and writes
   ``demo_out/contacts.mcap``, ``demo_out/heatmap.png`` (ground truth top,
   DyTact bottom) and ``demo_out/summary.json``.

The configuration (:data:`DEMO_CONFIG`) is sized to finish well within
five minutes on two CPU cores: the "cpu" preset at full resolution, two
windows of 8 frames, 250 steps of one camera each.
"""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample.mcap"
# The sample bag's synthesis (bags/make_sample_bags.py), for when the file is missing.
SAMPLE_SYNTH = dict(views=8, heldout_views=2, frames=16, width=192, height=192, object="sphere",
                    scenario="grasp", seed=0)
DEMO_CONFIG = dict(iterations=250, window=8, stride=8)


def synthetic_bag(path: str | Path, **synth) -> Path:
    """Write the capture ``dytact_core.synth.generate_capture(SynthConfig(**synth))`` as a bag
    (contract topics plus the ground truth as attachments)."""
    from dytact_core.capture import save_capture
    from dytact_core.synth import SynthConfig, generate_capture

    from ..bag.capture import capture_dir_to_bag

    capture = generate_capture(SynthConfig(**synth))
    with tempfile.TemporaryDirectory() as tmp:
        folder = save_capture(capture, Path(tmp) / "capture")
        return capture_dir_to_bag(folder, path)


def ground_truth_capture(bag: str | Path, scratch: Path):
    """The bag's capture with its attached ground truth (None when the bag has none)."""
    from ..bag.capture import bag_to_capture_dir

    result = bag_to_capture_dir(bag, scratch / "capture")
    return result.capture if result.capture.gt is not None else None


def run(bag: Path | None = None, out_dir: Path = Path("demo_out"), offline: bool = False) -> int:
    import cv2

    from dytact_core.viz.heatmap import heatmap_panel
    from dytact_core.evaluate import contact_metrics
    from dytact_core.fit import preset

    from ..bag.mcap import BagReader
    from ..msg.outputs import CONTACT_ACCUMULATED, accumulated_from_msg
    from ..nodes.replay import replay
    from ..stages.process import process

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bag = Path(bag) if bag is not None else SAMPLE
    if not bag.exists():
        if bag != SAMPLE:
            from dytact_core.errors import BagError

            raise BagError(f"{bag}: bag does not exist")
        bag = out_dir / "sample.mcap"
        if not bag.exists():
            print(f"{SAMPLE} is missing: synthesizing the same capture into {bag}")
            synthetic_bag(bag, **SAMPLE_SYNTH)
    out = out_dir / "contacts.mcap"
    # The folder is the demo's own scratch space: a run replaces every output of the last
    # one first, so a run stopped half way never leaves an old summary beside a new bag.
    for old in (out, out_dir / "heatmap.png", out_dir / "summary.json"):
        old.unlink(missing_ok=True)
    config = preset("cpu", **DEMO_CONFIG)
    run_fn = process if offline else replay
    summary = run_fn(bag, out, config)

    print("contact points per frame:")
    for j, (stamp, n) in enumerate(zip(summary.stamps_ns, summary.contact_points)):
        print(f"  frame {j:2d}  stamp {stamp}  {n:5d}")
    with BagReader(out) as reader:
        last = None
        for m in reader.decoded([CONTACT_ACCUMULATED]):
            last = m.msg
    accumulated = accumulated_from_msg(last)
    predicted = {side: a["value"] for side, a in accumulated.items()}

    record = {"bag": str(bag), "out": str(out), "mode": "process" if offline else "replay",
              "config": DEMO_CONFIG, "frames": summary.frames, "contact_points": summary.contact_points,
              "window_fit_seconds": [float(w["seconds"]) for w in summary.windows],
              "health": summary.health, "warnings": summary.warnings}
    with tempfile.TemporaryDirectory() as tmp:
        capture = ground_truth_capture(bag, Path(tmp))
        if capture is None:
            print(f"{bag} carries no ground truth: no F1")
        else:
            metrics = contact_metrics(predicted, capture)
            panels = []
            for side, m in metrics.items():
                print(f"accumulated contact ({side} hand): F1 {m['f1']:.3f}  IoU {m['iou']:.3f}  "
                      f"(per vertex F1 {m['vertex_f1']:.3f})")
                panels.append(heatmap_panel(side, capture.gt.accumulated[side], predicted[side], f1=m["f1"]))
                record[f"{side}_f1"], record[f"{side}_iou"] = float(m["f1"]), float(m["iou"])
                record[f"{side}_vertex_f1"] = float(m["vertex_f1"])
            heat = np.concatenate(panels, axis=0)
            cv2.imwrite(str(out_dir / "heatmap.png"), np.ascontiguousarray(heat[..., ::-1]))
            print(f"heatmap (ground truth top, DyTact bottom): {out_dir / 'heatmap.png'}")
    record["wall_seconds"] = time.perf_counter() - t_start
    (out_dir / "summary.json").write_text(json.dumps(record, indent=1))
    fit = record["window_fit_seconds"]
    print(f"demo took {record['wall_seconds']:.0f} s ({len(fit)} windows, "
          f"{np.mean(fit) if fit else 0:.0f} s fit per window); output bag {out}")
    return 0
