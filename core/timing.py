"""Stage timing: the milliseconds of consecutive stages, as localisation, view retrieval and
registration report them (`timing_ms` in answers, logs and benchmarks)."""
from __future__ import annotations

import time


class StageClock:
    """times[stage] = milliseconds (3 decimals) from the previous lap, or from the clock's
    creation, to this one; a stage lapped twice adds up. `times` may be a dict of the caller's,
    filled in place."""

    def __init__(self, times: dict[str, float] | None = None) -> None:
        self.times: dict[str, float] = times if times is not None else {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.times[stage] = round(self.times.get(stage, 0.0) + (now - self._t) * 1000.0, 3)
        self._t = now

    def merge(self, times: dict[str, float]) -> None:
        """Stages timed elsewhere (up to now)."""
        self.times.update(times)
        self._t = time.perf_counter()
