"""The bounded queue of one worker: pending + running calls counted, refused at once when full."""
from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from service.errors import Saturated


class Admission:
    """At most `capacity` calls inside at once; the next one gets Saturated (429) immediately
    rather than waiting until its client times out."""

    def __init__(self, capacity: int, what: str, retry_after_s: int = 1) -> None:
        self.capacity, self.what, self.retry_after_s = int(capacity), what, int(retry_after_s)
        self._lock = threading.Lock()
        self.inside = 0

    @property
    def full(self) -> bool:
        return self.inside >= self.capacity

    def acquire(self) -> None:
        """Take a place or raise Saturated at once."""
        with self._lock:
            if self.inside >= self.capacity:
                raise Saturated(self.what, self.retry_after_s)
            self.inside += 1

    def release(self, *_: object) -> None:
        with self._lock:
            self.inside -= 1

    @contextmanager
    def slot(self) -> Iterator[None]:
        self.acquire()
        try:
            yield
        finally:
            self.release()
