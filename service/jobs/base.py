"""What every job backend shares: the public Job record, the interface, progress with an ETA.

A job is a registration (`register`) or a scene version's per-scene learning (`learn`). The API
submits and reads jobs; the work itself (`service.jobs.work`) runs in `reloc worker` processes
(`service.jobs.queue`, RQ over the store's Redis) or, in the embedded setup, in a thread of the
API process (`service.jobs.inline`).
"""
from __future__ import annotations

import abc
import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

KINDS = ("register", "learn")
STATUSES = ("queued", "running", "done", "failed", "cancelled")
TERMINAL = frozenset({"done", "failed", "cancelled"})


class JobNotFound(LookupError):
    def __init__(self, job_id: str) -> None:
        super().__init__(f"job {job_id!r} is not known (never submitted, or its record expired)")


class JobFinished(RuntimeError):
    """A cancellation came after the job ended or committed its result (409)."""


class Cancelled(RuntimeError):
    """Raised inside a job's work when the job was cancelled: it stops without writing."""


@dataclass
class Failure:
    """What a job that ends in failure reports: a sentence for a person and the HTTP status a
    waiting registration answers with (4xx for what was wrong with the upload, 5xx else)."""

    error: str
    status_code: int = 500


def job_record(job_id: str, kind: str, scene_id: str, status: str, progress: float = 0.0,
               eta_s: float | None = None, error: str | None = None, result: dict[str, Any] | None = None,
               **extra: Any) -> dict[str, Any]:
    """The public Job (API.md): extra fields (version, attempts, times) follow the contract's."""
    return {"job_id": job_id, "kind": kind, "scene_id": scene_id, "status": status,
            "progress": round(float(min(max(progress, 0.0), 1.0)), 4),
            "eta_s": None if eta_s is None else round(float(eta_s), 1), "error": error, "result": result, **extra}


def shown(params: dict[str, Any]) -> dict[str, Any]:
    """What of a job's params its record shows: a learn job's version."""
    return {"version": params["version"]} if "version" in params else {}


class Tracker:
    """Progress of one running job with its ETA, from the fraction of its work done.

    save: called with (progress, eta_s) at most every `every` seconds and at 1.0; check:
    called at every update (a cancelled job raises Cancelled there)."""

    def __init__(self, save: Callable[[float, float | None], None], check: Callable[[], None] = lambda: None,
                 every: float = 0.5) -> None:
        self.save, self.check, self.every = save, check, every
        self.t0 = time.monotonic()
        self._last = 0.0
        self.fraction = 0.0

    def __call__(self, fraction: float) -> None:
        self.check()
        self.fraction = min(max(float(fraction), self.fraction), 1.0)
        now = time.monotonic()
        if now - self._last >= self.every or self.fraction >= 1.0:
            self._last = now
            self.save(self.fraction, self.eta_s())

    def eta_s(self) -> float | None:
        """Seconds left at the rate so far; None before any progress."""
        if self.fraction <= 0.0:
            return None
        elapsed = time.monotonic() - self.t0
        return elapsed * (1.0 - self.fraction) / self.fraction

    def part(self, start: float, end: float) -> Callable[[float], None]:
        """A progress callback of one step that spans [start, end] of the job."""
        return lambda f: self(start + (end - start) * min(max(float(f), 0.0), 1.0))


class JobQueue(abc.ABC):
    """Submit, read and cancel jobs. Methods block (Redis I/O); call them off the event loop,
    but for `wait`."""

    # seconds between reads while a caller waits for a job
    poll_s: float = 0.05

    @abc.abstractmethod
    def submit(self, kind: str, scene_id: str, params: dict[str, Any], blob: bytes | None = None) -> dict[str, Any]:
        """Queue a job; its Job record. blob: the upload a registration reads (kept until the
        job's record expires). Saturated when too many jobs wait already."""

    @abc.abstractmethod
    def get(self, job_id: str) -> dict[str, Any]:
        """The Job record; JobNotFound."""

    @abc.abstractmethod
    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel a queued or running job (the scene keeps what it had); the Job record after.
        JobNotFound; JobFinished when it ended or committed its result already."""

    @abc.abstractmethod
    def failure(self, job_id: str) -> Failure | None:
        """How a failed job failed (None unless it failed)."""

    @abc.abstractmethod
    def learning(self, scene_id: str) -> str | None:
        """The id of the latest learn job of the scene, if one was submitted and not expired."""

    @abc.abstractmethod
    def counts(self) -> dict[str, dict[str, int]]:
        """kind -> {'queued': n, 'running': n}."""

    @abc.abstractmethod
    def metrics_lines(self) -> list[str]:
        """Prometheus lines of job outcomes and durations per kind, and the queue lengths."""

    async def wait(self, job_id: str, timeout_s: float) -> dict[str, Any]:
        """The Job record once it has ended, or as it is when timeout_s has passed."""
        loop = asyncio.get_running_loop()
        deadline = time.monotonic() + timeout_s
        delay = self.poll_s
        while True:
            job = await loop.run_in_executor(None, self.get, job_id)
            if job["status"] in TERMINAL or time.monotonic() >= deadline:
                return job
            await asyncio.sleep(min(delay, max(0.0, deadline - time.monotonic())))
            delay = min(delay * 1.5, 0.5)

    def close(self) -> None:
        return None
