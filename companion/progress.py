"""Progress of a long command on a terminal: one status line on stderr, redrawn with a carriage return.

Every `uam` command that runs longer than a few seconds shows it the same way. It is drawn only where a person
watches: stdout and stderr both terminals, no `--json`, and logging at INFO or more verbose (`--quiet` sets
WARNING and hides it too). Anywhere else nothing is written, so a pipe or a `--json` reader sees only the result.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from types import TracebackType
from typing import TextIO

SHOW_AFTER_S = 1.0  # a status line appears only once a command has run this long (a quick one stays silent)
REDRAW_S = 0.1  # at most ten redraws a second


def on_terminal(json_output: bool) -> bool:
    """Whether a command should draw progress: a person at a terminal, not a `--json` or `--quiet` run."""
    return (
        not json_output
        and sys.stdout.isatty()
        and sys.stderr.isatty()
        and logging.getLogger().getEffectiveLevel() <= logging.INFO
    )


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120.0 else f"{s // 60:.0f} min {s % 60:02.0f} s"


class Progress:
    """A status line `label [####------]  42 %  12 s, about 16 s left  note` (the bar and the estimate only when
    a fraction is known), plus permanent lines printed above it. Use as a context manager: it ends with a newline
    once anything was drawn. Disabled, every method does nothing."""

    def __init__(self, label: str, enabled: bool, stream: TextIO | None = None, width: int = 20) -> None:
        self._label = label
        self._enabled = enabled
        self._stream = stream if stream is not None else sys.stderr
        self._bar_width = width
        self._start = time.monotonic()
        self._last_draw = -1.0
        self._drawn = 0  # characters of the status line on screen (0: none)
        self._fraction: float | None = None
        self._note = ""

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None and self._fraction is not None:
            self._fraction = 1.0  # the job finished: the last line says so
        self.close()

    def update(self, fraction: float | None = None, note: str | None = None) -> None:
        """Set the fraction done (0..1; None: not known) and the note (None: keep it) and redraw when due."""
        if not self._enabled:
            return
        if fraction is not None:
            self._fraction = min(max(fraction, 0.0), 1.0)
        if note is not None:
            self._note = note
        now = time.monotonic()
        if now - self._start >= SHOW_AFTER_S and now - self._last_draw >= REDRAW_S:
            self._draw(now)

    def line(self, text: str) -> None:
        """Print `text` as a permanent line above the status line (at once, without waiting for SHOW_AFTER_S);
        the status line comes back with the next update."""
        if not self._enabled:
            return
        self._clear()
        self._stream.write(text + "\n")
        self._stream.flush()
        self._last_draw = -1.0  # the next update draws at once

    def close(self) -> None:
        """Draw the last state and end the status line with a newline (only if one was drawn)."""
        if self._enabled and self._drawn:
            self._draw(time.monotonic())
            self._stream.write("\n")
            self._stream.flush()
            self._drawn = 0
        self._enabled = False

    def _status(self, elapsed_s: float) -> str:
        parts = [self._label]
        f = self._fraction
        if f is not None:
            filled = round(f * self._bar_width)
            parts.append(f"[{'#' * filled}{'-' * (self._bar_width - filled)}] {100.0 * f:3.0f} %")
        timing = _duration(elapsed_s)
        if f is not None and 0.02 <= f < 1.0 and elapsed_s >= 2.0 and (left_s := elapsed_s * (1.0 - f) / f) >= 1.0:
            timing += f", about {_duration(left_s)} left"  # assumes the rest goes as fast as what is done
        parts.append(timing)
        if self._note:
            parts.append(self._note)  # last, where a narrow terminal cuts it
        return "  ".join(parts)

    def _columns(self) -> int:
        try:
            columns = os.get_terminal_size(self._stream.fileno()).columns
        except (AttributeError, OSError, ValueError):
            columns = 0
        return columns or 100  # a terminal of unknown size (0 columns) gets the usual width

    def _draw(self, now: float) -> None:
        text = self._status(now - self._start)[: max(10, self._columns() - 1)]  # a wrapped line cannot be redrawn
        pad = " " * max(0, self._drawn - len(text))
        self._stream.write("\r" + text + pad)
        self._stream.flush()
        self._drawn = len(text)
        self._last_draw = now

    def _clear(self) -> None:
        if self._drawn:
            self._stream.write("\r" + " " * self._drawn + "\r")
            self._drawn = 0
