"""The job queue: RQ over the Redis the store uses, drained by `reloc worker` processes.

RQ (python-rq) keeps the queues, the jobs' records and their results in Redis, forks one work
horse per job and keeps a heartbeat while it runs; a job whose worker dies is moved out of the
started registry when its heartbeat expires, and retried or failed (`Retry`). This module adds
what the service needs on top: the upload beside the job, progress and ETA in the job's meta,
claims so that a cancelled job writes nothing, and the deployment's job metrics.

Keys under the configured prefix P, besides RQ's own `rq:*` (queues named P register and
P learn):

    P job:<id>:upload        the registration's upload, until the job's record expires
    P job:<id>:error         what the job's last failed attempt died of
    P job:<id>:attempts      the runs of the job started so far
    P learning:<scene id>    the id of the scene's latest learn job
    P jobstats               outcome counters and duration histograms per kind
"""
from __future__ import annotations

import ctypes
import functools
import logging
import signal
import time
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any, TypeVar

import redis
from rq import Queue, Retry, Worker, get_current_job
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry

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
from service.jobs.stats import RedisStats, queue_lines
from service.jobs.work import Registrar, claim_of, perform
from service.settings import Settings
from service.store.base import CANCELLED, COMMITTED, SceneStore
from service.store.redis import glob_escape, unavailable_as_error

log = logging.getLogger("reloc.jobs")

F = TypeVar("F", bound=Callable[..., Any])


def _reachable(fn: F) -> F:
    """Redis connection errors and timeouts of a queue call as StoreUnavailable (503)."""
    @functools.wraps(fn)
    def call(*args: Any, **kwargs: Any) -> Any:
        with unavailable_as_error():
            return fn(*args, **kwargs)
    return call  # type: ignore[return-value]


_STATUS = {JobStatus.QUEUED: "queued", JobStatus.DEFERRED: "queued", JobStatus.SCHEDULED: "queued",
           JobStatus.STARTED: "running", JobStatus.FINISHED: "done", JobStatus.FAILED: "failed",
           JobStatus.STOPPED: "cancelled", JobStatus.CANCELED: "cancelled"}


class QueueJobs(JobQueue):
    """Jobs on RQ queues in the Redis at settings.redis_url; store: the scene store (claims)."""

    poll_s = 0.1

    def __init__(self, settings: Settings, store: SceneStore, client: redis.Redis | None = None) -> None:
        self.settings, self.store = settings, store
        self.r = client or redis.Redis.from_url(settings.redis_url, socket_timeout=settings.redis_timeout_s,
                                                socket_connect_timeout=settings.redis_timeout_s)
        self.prefix = settings.redis_prefix
        self.queues = {kind: Queue(f"{self.prefix}{kind}", connection=self.r) for kind in KINDS}
        self.stats = RedisStats(self.r, f"{self.prefix}jobstats")

    # ------------------------------------------------------------------ keys
    def _key(self, job_id: str, what: str) -> str:
        return f"{self.prefix}job:{job_id}:{what}"

    def _learning_key(self, scene_id: str) -> str:
        return f"{self.prefix}learning:{scene_id}"

    # ------------------------------------------------------------------ API side
    @_reachable
    def submit(self, kind: str, scene_id: str, params: dict[str, Any], blob: bytes | None = None) -> dict[str, Any]:
        queue = self.queues[kind]
        if queue.count >= self.settings.max_queued_jobs:
            raise Saturated(f"{kind} jobs", 5)
        job_id = uuid.uuid4().hex
        ttl = self.settings.job_ttl_s
        if blob is not None:
            self.r.set(self._key(job_id, "upload"), blob, ex=ttl)
        retries = self.settings.job_retries
        queue.enqueue(run, kind, scene_id, params, job_id=job_id, job_timeout=self.settings.job_timeout_s,
                      result_ttl=ttl, failure_ttl=ttl, ttl=ttl, retry=Retry(max=retries) if retries else None,
                      description=f"{kind} {scene_id}", meta={"kind": kind, "scene_id": scene_id, **params})
        if kind == "learn":
            self.r.set(self._learning_key(scene_id), job_id, ex=ttl)
        return job_record(job_id, kind, scene_id, "queued", **shown(params))

    def _fetch(self, job_id: str) -> Job:
        try:
            return Job.fetch(job_id, connection=self.r)
        except NoSuchJobError:
            raise JobNotFound(job_id) from None

    @_reachable
    def get(self, job_id: str) -> dict[str, Any]:
        job = self._fetch(job_id)
        status = job.get_status()
        if status == JobStatus.STARTED and self.reap():
            job = self._fetch(job_id)
            status = job.get_status()
        meta = job.get_meta()
        kind, scene_id = meta.get("kind", ""), meta.get("scene_id", "")
        ours = _STATUS.get(status, "queued") if status is not None else "queued"
        result, error = None, None
        value = job.return_value() if status == JobStatus.FINISHED else None
        if isinstance(value, dict) and "failure" in value:
            ours, error = "failed", value["failure"]["error"]
        elif isinstance(value, dict) and value.get("cancelled"):
            ours = "cancelled"
        elif isinstance(value, dict):
            result = value.get("result")
        if ours != "done" and self.store.claimed(claim_of(job_id)) == CANCELLED:
            ours = "cancelled"
        if ours in ("failed", "queued", "running") and error is None:
            last = self.r.get(self._key(job_id, "error"))
            error = None if last is None else last.decode()
        if ours == "cancelled":
            error = error or "cancelled"
        progress = 1.0 if ours == "done" else float(meta.get("progress", 0.0))
        eta = 0.0 if ours == "done" else (meta.get("eta_s") if ours == "running" else None)
        attempts = self.r.get(self._key(job_id, "attempts"))
        return job_record(job_id, kind, scene_id, ours, progress, eta, error, result,
                          attempts=int(attempts or 0), created_at=_iso(job.created_at),
                          started_at=_iso(job.started_at), ended_at=_iso(job.ended_at), worker=job.worker_name,
                          **shown(meta))

    @_reachable
    def failure(self, job_id: str) -> Failure | None:
        job = self._fetch(job_id)
        value = job.return_value() if job.get_status() == JobStatus.FINISHED else None
        if isinstance(value, dict) and "failure" in value:
            return Failure(**value["failure"])
        record = self.get(job_id)
        return Failure(record["error"] or "the job failed", 500) if record["status"] == "failed" else None

    @_reachable
    def cancel(self, job_id: str) -> dict[str, Any]:
        record = self.get(job_id)
        if record["status"] in TERMINAL:
            raise JobFinished(f"job {job_id} has ended ({record['status']})")
        if self.store.claim(claim_of(job_id), CANCELLED, self.settings.job_ttl_s) == COMMITTED:
            raise JobFinished(f"job {job_id} has committed its result")
        job = self._fetch(job_id)
        status = job.get_status()
        if status == JobStatus.STARTED:
            try:
                send_stop_job_command(self.r, job_id)
            except InvalidJobOperation:  # it ended meanwhile: the claim kept it from writing
                pass
        elif status not in (JobStatus.FINISHED, JobStatus.FAILED, JobStatus.STOPPED, JobStatus.CANCELED):
            job.cancel()
            self.stats.record(record["kind"], "cancelled", None)
        self.r.delete(self._key(job_id, "upload"))
        return self.get(job_id)

    @_reachable
    def learning(self, scene_id: str) -> str | None:
        got = self.r.get(self._learning_key(scene_id))
        return None if got is None else got.decode()

    @_reachable
    def counts(self) -> dict[str, dict[str, int]]:
        return {kind: {"queued": q.count, "running": StartedJobRegistry(queue=q).count}
                for kind, q in self.queues.items()}

    def metrics_lines(self) -> list[str]:
        return queue_lines(self.counts()) + self.stats.lines()

    def reap(self) -> int:
        """Move jobs whose worker stopped beating out of the started registries (RQ retries
        or fails them) and note why; how many there were."""
        n = 0
        for kind, queue in self.queues.items():
            registry = StartedJobRegistry(queue=queue)
            expired = registry.get_expired_job_ids()
            if not expired:
                continue
            for job_id in expired:
                self.r.set(self._key(job_id, "error"), "its worker stopped answering (killed, or its machine "
                           "went down)", ex=self.settings.job_ttl_s)
                self.stats.record(kind, "abandoned", None)
            registry.cleanup()
            n += len(expired)
        return n

    def close(self) -> None:
        self.r.close()


def purge_queues(client: redis.Redis, prefix: str) -> int:
    """Delete RQ's keys of the queues named under `prefix` (the queues, their registries, their
    jobs and results: tests and benches on a shared Redis); how many keys went."""
    from rq.registry import (
        CanceledJobRegistry,
        DeferredJobRegistry,
        FailedJobRegistry,
        FinishedJobRegistry,
        ScheduledJobRegistry,
    )

    n = 0
    for key in {m.decode() for m in client.smembers("rq:queues")}:
        name = key.removeprefix(Queue.redis_queue_namespace_prefix)
        if not name.startswith(prefix):
            continue
        queue = Queue(name, connection=client)
        ids = set(queue.get_job_ids())
        for registry in (StartedJobRegistry, FinishedJobRegistry, FailedJobRegistry, DeferredJobRegistry,
                         ScheduledJobRegistry, CanceledJobRegistry):
            ids.update(registry(queue=queue).get_job_ids())
        for job_id in ids:
            try:
                Job.fetch(job_id, connection=client).delete(remove_from_queue=False, delete_dependents=True)
                n += 1
            except NoSuchJobError:  # expired meanwhile
                pass
        queue.delete(delete_jobs=True)
    for key in client.scan_iter(match=f"rq:*{glob_escape(prefix)}*", count=500):
        n += int(client.delete(key))
    return n


# ---------------------------------------------------------------------- worker side
# The worker process's context, set by `reloc worker` before it works; its horses inherit it.
_CONTEXT: dict[str, Any] = {}


def set_context(registrar: Registrar, jobs: QueueJobs) -> None:
    _CONTEXT.update(registrar=registrar, jobs=jobs)


def run(kind: str, scene_id: str, params: dict[str, Any]) -> dict[str, Any]:
    """The function RQ runs in the work horse: one attempt at one job."""
    job = get_current_job()
    if job is None or not _CONTEXT:
        raise RuntimeError("run() is the job function of `reloc worker`")
    registrar: Registrar = _CONTEXT["registrar"]
    jobs: QueueJobs = _CONTEXT["jobs"]
    # counted beside the job: RQ saves its own copy of the meta when it retries a job
    attempts = jobs.r.incr(jobs._key(job.id, "attempts"))
    jobs.r.expire(jobs._key(job.id, "attempts"), jobs.settings.job_ttl_s)
    job.meta.update(progress=0.0, eta_s=None, attempt=int(attempts))
    job.save_meta()

    def save(progress: float, eta_s: float | None) -> None:
        job.meta.update(progress=round(progress, 4), eta_s=None if eta_s is None else round(eta_s, 1))
        job.save_meta()

    blob = jobs.r.get(jobs._key(job.id, "upload")) if kind == "register" else None
    t0 = time.monotonic()
    try:
        outcome = perform(registrar, jobs, kind, job.id, scene_id, params, blob, Tracker(save))
    except Cancelled:
        jobs.stats.record(kind, "cancelled", time.monotonic() - t0)
        return {"cancelled": True}
    # a crash propagates: the worker counts it (RelocWorker.handle_job_failure)
    jobs.stats.record(kind, "done" if "result" in outcome else "failed", time.monotonic() - t0)
    if "result" in outcome:
        jobs.r.delete(jobs._key(job.id, "upload"), jobs._key(job.id, "error"))
    return outcome


class RelocWorker(Worker):
    """RQ's forking worker with what the service adds: a horse dies with its worker (so a
    killed worker cannot leave a horse that writes later), and the attempts that crash are
    counted in the deployment's job metrics (`run` counts the others)."""

    jobs: QueueJobs | None = None

    def main_work_horse(self, job: Job, queue: Queue) -> None:
        _die_with_parent()
        super().main_work_horse(job, queue)

    def handle_job_failure(self, job: Job, queue: Queue, started_job_registry: StartedJobRegistry | None = None,
                           exc_string: str = "", execution: Any = None) -> None:
        stopped = self._stopped_job_id == job.id
        if self.jobs is not None and exc_string:
            # RQ's own sentence (a horse that died, a stop) is shown; a traceback stays in the log
            said = exc_string.strip().splitlines()[0] if not exc_string.startswith("Traceback") else \
                f"internal error; the worker's log has it under job_id {job.id}"
            self.jobs.r.set(self.jobs._key(job.id, "error"), said, ex=self.jobs.settings.job_ttl_s)
        self._count(job, "cancelled" if stopped else "retried" if job.should_retry else "failed")
        super().handle_job_failure(job, queue, started_job_registry, exc_string, execution)

    def clean_registries(self) -> None:
        if self.jobs is not None:
            self.jobs.reap()
        super().clean_registries()

    def _count(self, job: Job, outcome: str) -> None:
        if self.jobs is None:
            return
        seconds = None
        if job.started_at is not None:
            end = job.ended_at or datetime.now(UTC)
            seconds = max(0.0, (end - job.started_at).total_seconds())
        try:
            self.jobs.stats.record(str(job.meta.get("kind", "")), outcome, seconds)
        except redis.RedisError as exc:
            log.warning("job metrics not recorded", extra={"error": str(exc)})


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent (the worker) dies."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _iso(t: datetime | None) -> str | None:
    if t is None:
        return None
    return (t if t.tzinfo is None else t.astimezone(UTC)).strftime("%Y-%m-%dT%H:%M:%S.%fZ")

