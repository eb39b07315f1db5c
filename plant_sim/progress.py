"""A terminal progress bar for runs that take more than a moment.

Shown only when the stream is a terminal, and only once a run has taken longer than
``delay`` seconds, so scripted runs and short runs print nothing.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """Progress over ``total`` units, drawn at most every ``interval`` seconds."""

    def __init__(
        self,
        total: float,
        label: str = "",
        stream: TextIO | None = None,
        delay: float = 0.5,  # [s]
        interval: float = 0.1,  # [s]
    ) -> None:
        self.total = max(total, 1e-12)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.monotonic()
        self.delay = delay
        self.interval = interval
        self._last = 0.0
        self._drawn = False

    def update(self, done: float) -> None:
        """Report ``done`` units out of ``total``."""
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.start < self.delay or now - self._last < self.interval:
            return
        self._last = now
        frac = min(1.0, max(0.0, done / self.total))
        width = 30
        filled = round(frac * width)
        bar = "#" * filled + "-" * (width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {100.0 * frac:5.1f}% {now - self.start:6.1f} s")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """End the bar's line (if one was drawn)."""
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
