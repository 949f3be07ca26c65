"""A one-line progress bar with the real-time factor, for terminals only.

Quiet when the stream is not a TTY (CI logs, pipes) or when asked; no dependency, one write per
chunk of ticks, so it costs nothing in the hot loop.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``update(sim_time)`` redraws ``[####      ] 42%  t=4.2/10.0 s  2.3x real time``."""

    def __init__(self, total_sim_time: float, *, label: str = "", quiet: bool = False,
                 stream: TextIO | None = None, width: int = 28) -> None:
        self._stream = stream if stream is not None else sys.stderr
        self.enabled = not quiet and getattr(self._stream, "isatty", lambda: False)()
        self._total = total_sim_time
        self._label = label
        self._width = width
        self._start = time.perf_counter()

    def update(self, sim_time: float) -> None:
        if not self.enabled:
            return
        frac = min(1.0, sim_time / self._total) if self._total > 0 else 1.0
        wall = max(time.perf_counter() - self._start, 1e-9)
        filled = int(round(frac * self._width))
        bar = "#" * filled + " " * (self._width - filled)
        self._stream.write(
            f"\r{self._label} [{bar}] {frac:4.0%}  t={sim_time:.1f}/{self._total:.1f} s"
            f"  {sim_time / wall:.2f}x real time"
        )
        self._stream.flush()

    def close(self) -> None:
        if self.enabled:
            self._stream.write("\n")
            self._stream.flush()
