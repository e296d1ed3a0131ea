"""Registration and per-scene learning as jobs: the backends, the work, the job metrics."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

from service.jobs.base import (
    TERMINAL,
    Cancelled,
    Failure,
    JobFinished,
    JobNotFound,
    JobQueue,
    Tracker,
    job_record,
)
from service.jobs.work import Registrar, Upload, submit_learning
from service.settings import Settings
from service.store.base import SceneStore

__all__ = ["TERMINAL", "Cancelled", "Failure", "JobFinished", "JobNotFound", "JobQueue", "Tracker", "job_record",
           "Registrar", "Upload", "submit_learning", "open_jobs", "accepted"]


def open_jobs(settings: Settings, store: SceneStore, registrar: Registrar,
              on_done: Callable[[dict[str, Any]], None] | None = None) -> JobQueue:
    """The backend the settings name: the queue (workers over Redis) or inline (this process)."""
    if settings.job_backend == "queue":
        from service.jobs.queue import QueueJobs

        return QueueJobs(settings, store)
    from service.jobs.inline import InlineJobs

    return InlineJobs(registrar, settings.worker_nice, settings.job_ttl_s, settings.max_queued_jobs, on_done)


def accepted(job: dict[str, Any]) -> dict[str, Any]:
    """The 202 body of a registration submitted without waiting."""
    return {"job_id": job["job_id"], "status_url": f"/admin/jobs/{job['job_id']}", "scene_id": job["scene_id"],
            "job": job}
