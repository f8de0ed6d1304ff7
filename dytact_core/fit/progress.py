"""The fit's progress bar on stderr, and durations for people to read."""
from __future__ import annotations

import math
import sys
import time


def format_seconds(seconds: float) -> str:
    """12 s, 3 min 05 s, 1 h 02 min."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class _Progress:
    """A one-line progress bar with loss and PSNR on stderr (no dependency)."""

    def __init__(self, total: int, label: str, enabled: bool, every: int) -> None:
        self.total, self.label, self.enabled = total, label, enabled
        self.t0 = time.perf_counter()
        self.first: int | None = None  # the step the bar started at (a resumed window starts late)
        self.tty = sys.stderr.isatty()

    def update(self, done: int, record: dict | None) -> None:
        if self.first is None:
            self.first = done
        if not self.enabled or record is None:
            return
        frac = done / self.total
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        rate = (time.perf_counter() - self.t0) / max(done - self.first, 1)
        line = (f"fit {self.label} [{bar}] {done}/{self.total} loss {record['loss']:.4f} "
                f"psnr {record['psnr']:.2f} surfels {record['surfels']} {rate:.2f}s/it "
                f"ETA {format_seconds(rate * (self.total - done))}")
        if self.tty:
            print("\r" + line, end="", file=sys.stderr, flush=True)
        elif done == self.total or done % max(self.total // 10, 1) == 0:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr, flush=True)
