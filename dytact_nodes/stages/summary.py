"""A run's output bag (`dytact process`, `dytact replay`): never replaced, and read back into a summary."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dytact_core.errors import BagError

from ..bag.capture import mano_topic
from ..bag.mcap import BagReader
from ..msg.outputs import CONTACT_INSTANT, DIAGNOSTICS, diagnostics_values, instant_from_msg, window_health
from .inputs import bag_inputs


@dataclass
class RunSummary:
    """What a run produced, read back from its output bag.

    `windows` holds each fitted window's ``/diagnostics`` values (strings,
    :data:`~dytact_nodes.msg.outputs.WINDOW_KEYS`); :attr:`health` and
    :attr:`warnings` read the fit health out of them.
    """

    out: Path
    frames: int
    stamps_ns: list[int]
    contact_points: list[int]
    windows: list[dict[str, str]]
    dropped_frames: int
    seconds: float
    node_reports: dict[str, str] = field(default_factory=dict)  # node -> what it reported as lost (replay)

    @property
    def health(self) -> list[dict[str, Any]]:
        """Per window, its fit health (:func:`~dytact_nodes.msg.outputs.window_health`): training_psnr,
        hand_offset_mm (side -> mm), foreground, background, warnings."""
        return [window_health(w, f"{self.out}: {DIAGNOSTICS} window {w.get('window', '?')}") for w in self.windows]

    @property
    def warnings(self) -> list[str]:
        """Every health warning of the run, once per sentence, prefixed with the windows that gave it."""
        windows: dict[str, list[str]] = {}
        for w, health in zip(self.windows, self.health):
            for sentence in health["warnings"]:
                windows.setdefault(sentence, []).append(w.get("window", "?"))
        return [f"window{'s' if len(ws) > 1 else ''} {', '.join(ws)}: {sentence}" for sentence, ws in windows.items()]

    def lines(self) -> list[str]:
        fit = [float(w["seconds"]) for w in self.windows]
        mean = f"{np.mean(fit):.1f}" if fit else "-"
        out = [f"{self.frames} frames, {len(self.windows)} windows (mean fit {mean} s per window), "
               f"{sum(self.contact_points)} contact points, {self.dropped_frames} frames dropped, "
               f"{self.seconds:.1f} s -> {self.out}"]
        out += health_lines(self.health, len(self.warnings))
        out += [f"{node} reported {what}" for node, what in sorted(self.node_reports.items())]
        return out


def health_lines(health: list[dict[str, Any]], warnings: int) -> list[str]:
    """One line on the fit health over the windows: the worst training-view PSNR, the farthest
    corrected hand, what gave the foreground; none without windows."""
    if not health:
        return []
    psnr = min((h["training_psnr"] for h in health if not np.isnan(h["training_psnr"])), default=float("nan"))
    sides = sorted({side for h in health for side in h["hand_offset_mm"]})
    offsets = ", ".join(f"{side} {max(h['hand_offset_mm'].get(side, 0.0) for h in health):.1f} mm" for side in sides)
    foreground = ", ".join(sorted({h["foreground"] for h in health if h["foreground"]})) or "-"
    return [f"fit health: training-view PSNR {psnr:.2f} dB (worst window), corrected hands from the tracker "
            f"{offsets or '-'} (farthest window), foreground from {foreground}"
            + (f"; {warnings} WARNING line(s)" if warnings else "")]


def input_frames(bag: str | Path) -> int:
    """Frames the bag offers: the most messages on any one tracked hand's MANO topic
    (every frame carries one per hand)."""
    with BagReader(bag) as reader:
        inputs = bag_inputs(reader)
        counts = {t: 0 for t in (mano_topic(side) for side in inputs.sides)}
        for m in reader.messages(list(counts)):
            counts[m.topic] += 1
    return max(counts.values(), default=0)


def summarize(out: str | Path, seconds: float, expected_frames: int | None = None) -> RunSummary:
    """Read a run's output bag back: frames, contact counts, window diagnostics.

    Frames dropped are the most any window reported, or, when more, the input
    frames (`expected_frames`) that never reached the output: a fitting node
    that got no complete frame reports no window at all."""
    stamps, counts, windows = [], [], []
    with BagReader(out) as reader:
        for m in reader.decoded([CONTACT_INSTANT, DIAGNOSTICS]):
            if m.topic == CONTACT_INSTANT:
                stamps.append(m.log_time_ns)
                counts.append(len(instant_from_msg(m.msg)))
            else:
                windows += diagnostics_values(m.msg)
    dropped = max([int(w["dropped_frames"]) for w in windows] + [0])
    if expected_frames is not None:
        dropped = max(dropped, expected_frames - len(stamps))
    return RunSummary(Path(out), len(stamps), stamps, counts, windows, dropped, seconds)


def refuse_output(out: Path) -> None:
    """`process` and `replay` never replace an output (they have no --overwrite)."""
    if out.exists() or out.is_symlink():
        raise BagError(f"{out}: output exists already, not overwriting (remove it first)")
