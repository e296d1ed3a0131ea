"""The embedded job backend: jobs run in low-priority threads of the API process, one thread per
kind, so that a registration never waits behind another scene's learning.

It is what `make run` uses (the memory store, one process, nothing else to start). Jobs live in
this process: they do not survive its restart, which is what the queue backend is for.
"""
from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from service.errors import Saturated
from service.jobs.base import (
    KINDS,
    TERMINAL,
    Cancelled,
    Failure,
    JobFinished,
    JobNotFound,
    JobQueue,
    Tracker,
    job_record,
    shown,
)
from service.jobs.stats import LocalStats, queue_lines
from service.jobs.work import Registrar, claim_of, perform
from service.store.base import CANCELLED, COMMITTED

log = logging.getLogger("reloc.jobs")


def lower_priority(nice: int) -> None:
    """Add `nice` to the calling thread's niceness (Linux schedules threads one by one; threads
    it starts inherit it). Jobs run in such a thread: under load, a registration then delays
    localisations less. Where the OS refuses, the thread keeps its priority."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError as exc:
        log.warning("job thread priority unchanged", extra={"error": str(exc)})


@dataclass
class _Job:
    record: dict[str, Any]
    params: dict[str, Any]
    blob: bytes | None
    created: float = field(default_factory=time.monotonic)
    started: float | None = None
    ended: float | None = None
    failure: Failure | None = None
    cancelled: bool = False


class InlineJobs(JobQueue):
    """registrar: the work's context; nice: added to the job thread's niceness; on_done(job)
    runs in the job thread after a job ends (the runtime warms its cache with it)."""

    poll_s = 0.02

    def __init__(self, registrar: Registrar, nice: int = 10, ttl_s: int = 86400, max_queued: int = 100,
                 on_done: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.registrar, self.ttl_s, self.max_queued = registrar, ttl_s, max_queued
        self.on_done = on_done
        self.stats = LocalStats()
        self._lock = threading.Lock()
        self._jobs: dict[str, _Job] = {}
        self._learning: dict[str, str] = {}
        self._pools = {kind: ThreadPoolExecutor(1, thread_name_prefix=f"job-{kind}", initializer=lower_priority,
                                                initargs=(nice,)) for kind in KINDS}

    def submit(self, kind: str, scene_id: str, params: dict[str, Any], blob: bytes | None = None) -> dict[str, Any]:
        job_id = uuid.uuid4().hex
        with self._lock:
            self._expire()
            if sum(1 for j in self._jobs.values() if j.record["status"] == "queued" and j.record["kind"] == kind) \
                    >= self.max_queued:
                raise Saturated(f"{kind} jobs", 5)
            job = _Job(job_record(job_id, kind, scene_id, "queued", **shown(params)), params, blob)
            self._jobs[job_id] = job
            if kind == "learn":
                self._learning[scene_id] = job_id
        self._pools[kind].submit(self._run, job_id)
        return dict(job.record)

    def _run(self, job_id: str) -> None:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or job.record["status"] != "queued":
                return
            job.record["status"], job.started = "running", time.monotonic()
            job.record["attempts"] = 1
        rec = job.record

        def save(progress: float, eta_s: float | None) -> None:
            with self._lock:
                rec["progress"], rec["eta_s"] = round(progress, 4), None if eta_s is None else round(eta_s, 1)

        def check() -> None:
            if job.cancelled:  # the claim is the store's guard; this stops the work early
                raise Cancelled(f"job {job_id} was cancelled")

        outcome: dict[str, Any] = {}
        try:
            outcome = perform(self.registrar, self, rec["kind"], job_id, rec["scene_id"], job.params, job.blob,
                              Tracker(save, check))
            status = "failed" if "failure" in outcome else "done"
        except Cancelled:
            status = "cancelled"
        except Exception:  # a crash of the work is the job's failure, not the thread's
            log.exception("job crashed", extra={"job_id": job_id})
            said = f"internal error; the log has it under job_id {job_id}"
            outcome = {"failure": {"error": said, "status_code": 500}}
            status = "failed"
        with self._lock:
            job.ended = time.monotonic()
            job.blob = None
            rec["status"] = status
            if status == "done":
                rec["progress"], rec["eta_s"], rec["result"] = 1.0, 0.0, outcome["result"]
            elif "failure" in outcome:
                job.failure = Failure(**outcome["failure"])
                rec["error"] = job.failure.error
            else:
                rec["error"] = "cancelled"
        self.stats.record(rec["kind"], status, job.ended - (job.started or job.ended))
        if self.on_done is not None:
            try:
                self.on_done(dict(rec))
            except Exception:
                log.exception("after-job hook failed", extra={"job_id": job_id})

    def get(self, job_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise JobNotFound(job_id)
            return dict(job.record)

    def failure(self, job_id: str) -> Failure | None:
        with self._lock:
            job = self._jobs.get(job_id)
            return None if job is None else job.failure

    def cancel(self, job_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise JobNotFound(job_id)
            if job.record["status"] in TERMINAL:
                raise JobFinished(f"job {job_id} has ended ({job.record['status']})")
        if self.registrar.store.claim(claim_of(job_id), CANCELLED, self.ttl_s) == COMMITTED:
            raise JobFinished(f"job {job_id} has committed its result")
        with self._lock:
            job.cancelled = True
            if job.record["status"] == "queued":  # never started: it ends here
                job.record["status"], job.record["error"], job.blob = "cancelled", "cancelled", None
                self.stats.record(job.record["kind"], "cancelled", None)
            return dict(job.record)

    def learning(self, scene_id: str) -> str | None:
        with self._lock:
            return self._learning.get(scene_id)

    def counts(self) -> dict[str, dict[str, int]]:
        out = {k: {"queued": 0, "running": 0} for k in KINDS}
        with self._lock:
            for job in self._jobs.values():
                if job.record["status"] in ("queued", "running"):
                    out[job.record["kind"]][job.record["status"]] += 1
        return out

    def metrics_lines(self) -> list[str]:
        return queue_lines(self.counts()) + self.stats.lines()

    def _expire(self) -> None:
        """Under the lock: drop the records of jobs that ended more than ttl_s ago."""
        now = time.monotonic()
        for job_id in [i for i, j in self._jobs.items() if j.ended is not None and now - j.ended > self.ttl_s]:
            del self._jobs[job_id]
        live = set(self._jobs)
        self._learning = {s: j for s, j in self._learning.items() if j in live}

    def close(self) -> None:
        for pool in self._pools.values():
            pool.shutdown(wait=True, cancel_futures=True)

