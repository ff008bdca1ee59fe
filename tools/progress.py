"""A small progress bar on stderr for long runs (a line every 10 % when stderr is not a terminal)."""
from __future__ import annotations

import sys
import time


class Progress:
    """Call with (done, total); prints nothing for runs shorter than ``min_seconds``."""

    def __init__(self, label: str, min_seconds: float = 2.0, stream=None, enabled: bool = True):
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.min_seconds = min_seconds
        self.started = time.monotonic()
        self.last_decile = -1
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        elapsed = time.monotonic() - self.started
        if elapsed < self.min_seconds and done < total and not self.shown:
            return
        fraction = done / total
        eta = elapsed / fraction - elapsed if fraction > 0 else float("nan")
        if self.tty:
            width = 30
            bar = "#" * int(width * fraction) + "-" * (width - int(width * fraction))
            self.stream.write(f"\r{self.label} [{bar}] {100 * fraction:5.1f}%  eta {eta:5.1f} s")
            if done >= total:
                self.stream.write("\n")
            self.stream.flush()
            self.shown = True
        else:
            decile = int(10 * fraction)
            if decile != self.last_decile and (self.shown or elapsed >= self.min_seconds):
                self.last_decile = decile
                self.stream.write(f"{self.label}: {100 * fraction:.0f}% ({elapsed:.1f} s)\n")
                self.stream.flush()
                self.shown = True
