"""Progress with an ETA for long-running commands (synth, train, eval, bench)."""
from __future__ import annotations

import sys
import time


class Progress:
    """Prints `label i/n (pct) elapsed, ETA` to stderr at most every `every` seconds."""

    def __init__(self, total: int, label: str = "", every: float = 2.0, start: int = 0) -> None:
        self.total, self.label, self.every = max(int(total), 1), label, every
        self.done = start
        self._start_done = start
        self._t0 = time.monotonic()
        self._last = 0.0

    def update(self, n: int = 1, extra: str = "") -> None:
        self.done += n
        now = time.monotonic()
        if now - self._last >= self.every or self.done >= self.total:
            self._last = now
            sys.stderr.write(self.line(extra) + "\n")
            sys.stderr.flush()

    def line(self, extra: str = "") -> str:
        elapsed = time.monotonic() - self._t0
        rate = (self.done - self._start_done) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        return (f"{self.label} {self.done}/{self.total} ({100.0 * self.done / self.total:.0f}%) "
                f"{_fmt(elapsed)} elapsed, ETA {_fmt(left)} {extra}").strip()


def _fmt(seconds: float) -> str:
    if seconds != seconds:  # nan
        return "?"
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else f"{m}m{s:02d}s"
