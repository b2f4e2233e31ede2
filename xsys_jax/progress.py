"""A small progress bar for the Python loops around compiled chunks: rate, ETA and live metrics.

On a terminal it redraws one line; in a log (not a TTY) it prints a line every ``log_every`` fraction.
Until the first step is done (XLA compiles it) the line says ``compiling and running the first step``
with the seconds elapsed (on a terminal counted every second; in a log a new line every ``heartbeat_s``),
so that a long compile is never silent; rate and ETA are measured from the end of the first step on, so
that the compilation does not skew them.
"""

from __future__ import annotations

import sys
import threading
import time
import weakref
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
                 width: int = 24, log_every: float = 0.1, heartbeat_s: float = 30.0):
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
        self._first: tuple[float, float] | None = None  # (time, done) at the end of the first step
        self._lock = threading.Lock()
        self._started = threading.Event()  # the first step is done (or the bar closed): the ticker stops
        self._write(self.compiling_line(), final=not self._tty)
        threading.Thread(target=Progress._tick, args=(weakref.ref(self), self._started,
                                                      1.0 if self._tty else float(heartbeat_s)), daemon=True).start()

    def compiling_line(self) -> str:
        return f"{self.desc}: compiling and running the first step ... {time.perf_counter() - self.start:.0f} s"

    @staticmethod
    def _tick(ref: "weakref.ref[Progress]", started: threading.Event, period: float) -> None:
        """The compiling line every ``period`` s until the first step (or until the bar is gone)."""
        while not started.wait(period):
            bar = ref()
            if bar is None:
                return
            with bar._lock:
                if not started.is_set():
                    line = bar.compiling_line()
                    bar.stream.write(("\r" + line + "\x1b[K") if bar._tty else line + "\n")
                    bar.stream.flush()
            del bar

    def _write(self, text: str, final: bool) -> None:
        with self._lock:
            self.stream.write(("\r" + text + "\x1b[K") if self._tty and not final else text + "\n")
            self.stream.flush()

    def line(self) -> str:
        now = time.perf_counter()
        elapsed = now - self.start
        frac = min(self.done / self.total, 1.0) if self.total > 0 else 1.0
        rate = float("nan")
        if self._first is not None and now > self._first[0] and self.done > self._first[1]:
            rate = (self.done - self._first[1]) / (now - self._first[0])
        eta = (self.total - self.done) / rate if rate > 0 else (0.0 if frac >= 1.0 else float("inf"))
        rate_text = f"{rate:.3g}" if rate == rate else "--"
        filled = int(round(frac * self.width))
        bar = "#" * filled + "-" * (self.width - filled)
        extra = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.metrics.items())
        return (f"{self.desc} {frac * 100:5.1f}% |{bar}| {self.done:g}/{self.total:g} {self.unit} "
                f"[{format_duration(elapsed)}<{format_duration(eta)}, {rate_text} {self.unit}/s] {extra}").rstrip()

    def update(self, n: float = 1, **metrics) -> None:
        self._started.set()
        self.done += n
        if self._first is None:
            self._first = (time.perf_counter(), self.done)
        self.metrics.update(metrics)
        frac = self.done / self.total if self.total > 0 else 1.0
        if self._tty:
            self._write(self.line(), final=False)
        elif frac >= self._next_log or self.done >= self.total:
            self._write(self.line(), final=True)
            self._next_log = frac + self.log_every

    def close(self) -> None:
        self._started.set()
        if self._tty:
            with self._lock:
                self.stream.write("\n")
                self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
