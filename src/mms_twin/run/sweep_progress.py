"""Progress over the runs of a sweep, with an ETA, on stderr.

On a terminal one line is redrawn per finished run::

    [##########          ] 12/24 runs  1 failed  elapsed 0:42  ETA 0:42

Elsewhere (CI logs, pipes) a plain line is printed at every tenth of the runs. The ETA is the
mean time per finished run of this session times the runs left; no dependency.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["SweepProgress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``3725`` -> ``1:02:05``, ``42`` -> ``0:42``."""
    seconds = max(0, int(round(seconds)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class SweepProgress:
    """``update(status)`` after each finished run; ``note(text)`` prints a line above the bar.

    With ``bar=False`` (``--quiet``) only the notes are written (a run that diverged or failed
    still says so), no progress line."""

    def __init__(self, total: int, *, stream: TextIO | None = None, width: int = 20,
                 clock=time.perf_counter, bar: bool = True) -> None:
        self._stream = stream if stream is not None else sys.stderr
        self._bar = bar
        self._tty = bar and bool(getattr(self._stream, "isatty", lambda: False)())
        self._total, self._width, self._clock = total, width, clock
        self._start = clock()
        self.done = 0
        self.failed = 0
        self._next_plain = 0.1

    def line(self) -> str:
        """The current progress line (without carriage return)."""
        elapsed = self._clock() - self._start
        frac = self.done / self._total if self._total else 1.0
        filled = int(round(frac * self._width))
        eta = (format_duration(elapsed / self.done * (self._total - self.done))
               if self.done else "?")
        failed = f"  {self.failed} failed" if self.failed else ""
        return (f"[{'#' * filled}{' ' * (self._width - filled)}] {self.done}/{self._total} runs"
                f"{failed}  elapsed {format_duration(elapsed)}  ETA {eta}")

    def update(self, status: str) -> None:
        self.done += 1
        self.failed += status != "ok"
        if not self._bar:
            return
        if self._tty:
            self._stream.write("\r" + self.line() + "\x1b[K")
        elif self._total and self.done / self._total >= self._next_plain - 1e-12:
            self._stream.write(self.line() + "\n")
            while self._next_plain <= self.done / self._total + 1e-12:
                self._next_plain += 0.1
        self._stream.flush()

    def note(self, text: str) -> None:
        if self._tty:
            self._stream.write("\r\x1b[K" + text + "\n" + self.line() + "\x1b[K")
        else:
            self._stream.write(text + "\n")
        self._stream.flush()

    def close(self) -> None:
        if self._tty and self.done:
            self._stream.write("\n")
            self._stream.flush()
