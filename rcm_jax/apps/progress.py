"""A text progress bar, a sink for `rcm_jax.loop.progress.set_reporter`."""

from __future__ import annotations

import sys
import time


class TextBar:
    """`label [######......]  45%  ETA 12 s` on stderr, redrawn in place; `bar(fraction)`."""

    def __init__(self, label: str = "", width: int = 30, stream=None):
        self.label, self.width = label, width
        self.stream = stream or sys.stderr
        self.first = None  # (time, fraction) of the first update: compile time stays out of ETA

    def __call__(self, fraction: float):
        fraction = float(min(max(fraction, 0.0), 1.0))
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, fraction)
        t0, f0 = self.first
        rate = (fraction - f0) / (now - t0) if now > t0 else 0.0
        eta = (1 - fraction) / rate if rate > 0 else float("nan")
        n = int(round(self.width * fraction))
        bar = "#" * n + "." * (self.width - n)
        end = "\n" if fraction >= 1.0 else ""
        self.stream.write(f"\r{self.label} [{bar}] {100 * fraction:5.1f}%  ETA {eta:5.0f} s{end}")
        self.stream.flush()
