"""A one-line progress bar with rate and ETA on stderr (no dependency; a new line every 10 s
when stderr is not a terminal, so logs stay readable)."""
from __future__ import annotations

import sys
import time


def hms(seconds: float) -> str:
    """``mm:ss`` or ``h:mm:ss``."""
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class ProgressBar:
    """``bar = ProgressBar(total, "train"); bar.update(1, "loss 0.31"); bar.close()``.

    Args:
        total: number of units (steps, meshes).
        label: text before the bar.
        enabled: draw at all (False on non-zero ranks).
        unit: name of a unit in the rate ("step/s").
        start: units already done (a resumed run), left out of the rate.
    """

    def __init__(self, total: int, label: str = "", *, enabled: bool = True, unit: str = "it",
                 start: int = 0, stream=None):
        self.total, self.label, self.enabled, self.unit = int(total), label, enabled, unit
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = self.start = int(start)
        self.t0 = time.perf_counter()
        self._last = 0.0
        self.note = ""

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        if note:
            self.note = note
        self._draw(final=False)

    def close(self) -> None:
        self._draw(final=True)

    def _draw(self, final: bool) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not final and now - self._last < (0.2 if self.tty else 10.0):
            return
        self._last = now
        elapsed = now - self.t0
        frac = self.done / self.total if self.total else 1.0
        fill = int(round(min(frac, 1.0) * 24))
        rate = (self.done - self.start) / elapsed if elapsed > 0 else 0.0
        eta = hms((self.total - self.done) / rate) if rate > 0 else "--:--"
        line = (f"{self.label} {self.done}/{self.total} [{'#' * fill}{'-' * (24 - fill)}] {100 * frac:3.0f}% "
                f"{rate:.2f} {self.unit}/s elapsed {hms(elapsed)} ETA {eta} {self.note}")
        self.stream.write(("\r" + line + ("\n" if final else "")) if self.tty else line + "\n")
        self.stream.flush()
