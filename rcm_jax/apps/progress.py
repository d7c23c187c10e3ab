"""A text progress bar, a sink for `rcm_jax.loop.progress.set_reporter`; `end_line` ends a bar's
line left open (redrawn in place with `\r`), so that a message printed next starts a line."""

from __future__ import annotations

import sys
import time

_OPEN: dict[int, object] = {}  # streams whose last write was a bar without its newline


def drew(stream, text: str) -> None:
    """Write `text` (a bar, redrawn in place) to `stream` and remember whether its line is
    still open."""
    stream.write(text)
    stream.flush()
    if text.endswith("\n"):
        _OPEN.pop(id(stream), None)
    else:
        _OPEN[id(stream)] = stream


def end_line() -> None:
    """End every bar line left open (a newline), e.g. before an error message."""
    for stream in list(_OPEN.values()):
        stream.write("\n")
        stream.flush()
    _OPEN.clear()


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
        drew(self.stream, f"\r{self.label} [{bar}] {100 * fraction:5.1f}%  ETA {eta:5.0f} s{end}")
