"""A one-line progress bar for long runs (``hil bench``, ``hil soak``): redrawn in place on a terminal
(stderr), silent otherwise (logs and CI stay clean; the final verdict line is printed either way)."""

from __future__ import annotations

import contextlib
import sys
import time
from typing import TextIO


class ProgressBar:
    def __init__(self, total: int, label: str, *, stream: TextIO | None = None, width: int = 30) -> None:
        self.total = max(1, int(total))
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        try:
            self.enabled = bool(self.stream.isatty())
        except (AttributeError, ValueError, OSError):
            self.enabled = False
        self._last = 0.0
        self._t0 = time.monotonic()
        self._shown = False

    def update(self, done: int, note: str = "", *, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < 0.2 and done < self.total:
            return
        self._last = now
        frac = min(1.0, max(0.0, done / self.total))
        filled = int(round(frac * self.width))
        elapsed = now - self._t0
        eta = f", {elapsed / frac - elapsed:.0f} s left" if 0 < frac < 1 else ""
        line = (
            f"\r{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {100 * frac:3.0f}% "
            f"{done}/{self.total}{eta} {note}"
        )
        with contextlib.suppress(OSError, ValueError):
            self.stream.write(line[:200] + "\x1b[K")
            self.stream.flush()
            self._shown = True

    def close(self) -> None:
        if self.enabled and self._shown:
            with contextlib.suppress(OSError, ValueError):
                self.stream.write("\n")
                self.stream.flush()
