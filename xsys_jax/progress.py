"""A small progress bar for the Python loops around compiled chunks: rate, ETA and live metrics.

On a terminal it redraws one line; in a log (not a TTY) it prints a line every ``log_every`` fraction.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "--:--"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``with Progress(total, "training", unit="ep") as bar: bar.update(n, rate=..., cvar=...)``."""

    def __init__(self, total: float, desc: str = "", unit: str = "it", stream: TextIO | None = None,
                 width: int = 24, log_every: float = 0.1):
        self.total = float(total)
        self.desc = desc
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.log_every = log_every
        self.done = 0.0
        self.start = time.perf_counter()
        self._next_log = 0.0
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.metrics: dict[str, float] = {}

    def line(self) -> str:
        elapsed = time.perf_counter() - self.start
        frac = min(self.done / self.total, 1.0) if self.total > 0 else 1.0
        rate = self.done / elapsed if elapsed > 0 else float("nan")
        eta = (self.total - self.done) / rate if rate and rate > 0 else float("inf")
        filled = int(round(frac * self.width))
        bar = "#" * filled + "-" * (self.width - filled)
        extra = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.metrics.items())
        return (f"{self.desc} {frac * 100:5.1f}% |{bar}| {self.done:g}/{self.total:g} {self.unit} "
                f"[{format_duration(elapsed)}<{format_duration(eta)}, {rate:.3g} {self.unit}/s] {extra}").rstrip()

    def update(self, n: float = 1, **metrics) -> None:
        self.done += n
        self.metrics.update(metrics)
        frac = self.done / self.total if self.total > 0 else 1.0
        if self._tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
        elif frac >= self._next_log or self.done >= self.total:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._next_log = frac + self.log_every

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
