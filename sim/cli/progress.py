"""A one-line progress bar on stderr: sim time and residual."""

from __future__ import annotations

import sys
from typing import TextIO


class Progress:
    """Redraws ``[#####.....] t = 0.12 / 3.00 s  residual 1.2e-03 m`` in place.

    On a terminal the line is redrawn at most every ``every`` updates; elsewhere (logs,
    CI) a line is written after the first update, so a log shows at once that the run
    is stepping, and then each time another tenth of the duration has passed.
    """

    def __init__(
        self, duration: float, width: int = 30, stream: TextIO | None = None, every: int = 5
    ) -> None:
        self.duration = duration
        self.width = width
        self.stream = stream or sys.stderr
        self.every = every
        self.tty = self.stream.isatty()
        self._count = 0
        self._last = ""
        self._tenths = 0

    def update(self, t: float, residual: float) -> None:
        """t [s] sim time, residual [m]."""
        frac = min(max(t / self.duration, 0.0), 1.0) if self.duration > 0 else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        self._last = f"[{bar}] t = {t:.2f} / {self.duration:.2f} s  residual {residual:.2e} m"
        self._count += 1
        if self.tty and self._count % self.every == 0:
            self.stream.write("\r" + self._last)
            self.stream.flush()
        elif not self.tty and (self._count == 1 or int(frac * 10) > self._tenths):
            self._tenths = int(frac * 10)
            self.stream.write(self._last + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self._last:
            self.stream.write(("\r" if self.tty else "") + self._last + "\n")
            self.stream.flush()
