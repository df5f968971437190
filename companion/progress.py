"""A one-line terminal progress bar that appears only on a terminal, once a job has run 1 s."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    def __init__(self, label: str, stream: TextIO | None = None, delay_s: float = 1.0, width: int = 30) -> None:
        self._label = label
        self._stream = stream if stream is not None else sys.stderr
        self._delay_s = delay_s
        self._width = width
        self._start = time.monotonic()
        self._shown = False
        self._last_draw = 0.0
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())

    def update(self, fraction: float, note: str = "") -> None:
        if not self._tty:
            return
        now = time.monotonic()
        elapsed = now - self._start
        if elapsed < self._delay_s or (now - self._last_draw < 0.1 and fraction < 1.0):
            return
        self._last_draw = now
        fraction = min(max(fraction, 0.0), 1.0)
        filled = round(fraction * self._width)
        bar = "#" * filled + "-" * (self._width - filled)
        self._stream.write(f"\r{self._label} [{bar}] {fraction * 100:5.1f}% {elapsed:6.1f} s {note}")
        self._stream.flush()
        self._shown = True

    def close(self) -> None:
        if self._shown:
            self._stream.write("\n")
            self._stream.flush()
