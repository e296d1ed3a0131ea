"""`reloc worker`: run registrations and per-scene learning from the job queue.

Start any number, on this machine or others that reach the same Redis (`RELOC_REDIS_URL`,
`RELOC_REDIS_PREFIX`); each takes one job at a time, registrations before learning, in a forked
work horse at lower priority than the localisations it shares the cores with. SIGTERM lets the
running job finish; a second SIGTERM (or SIGKILL) stops it, and the job is retried elsewhere.
"""
from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import uuid
from pathlib import Path

from methods import build, load_models
from methods.base import Resources
from service.api.logs import setup_logging
from service.jobs.base import KINDS
from service.jobs.queue import QueueJobs, RelocWorker, set_context
from service.jobs.work import Registrar, default_model
from service.settings import Settings
from service.store import open_store

log = logging.getLogger("reloc.worker")

# how often a worker moves jobs of dead workers out (RQ's registry maintenance)
MAINTENANCE_S = 30


def yield_under_autogroup(nice: int) -> None:
    """Where Linux schedules sessions as groups (autogroup), niceness orders processes within a
    session only: a worker in a session of its own would take a full share of the cores from
    the API whatever its niceness. A worker that leads its session (setsid, a service unit)
    gives its session the niceness; one that shares a session with the API needs nothing more;
    otherwise it says so."""
    try:
        enabled = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return
    if not enabled:
        return
    if os.getsid(0) == os.getpid():
        try:
            Path("/proc/self/autogroup").write_text(str(nice))
            return
        except OSError as exc:
            log.warning("autogroup niceness unchanged", extra={"error": str(exc)})
    log.info("autogroup scheduling is on: this worker's niceness orders it only against processes of its "
             "session; start it in a session of its own (setsid) to give that session the niceness, or "
             "give it a lower CPU weight (cgroups, docker cpu_shares)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kinds", default=",".join(KINDS),
                   help="job kinds to take, in order of priority (default: register,learn)")
    p.add_argument("--nice", type=int, default=None, help="niceness to add (default RELOC_WORKER_NICE)")
    p.add_argument("--burst", action="store_true", help="stop when the queues are empty")
    p.add_argument("--name", default=None, help="worker name (default host-pid-random)")


def run(args: argparse.Namespace) -> int:
    try:
        settings = Settings()
    except Exception as exc:
        print(f"reloc worker: invalid configuration: {exc}", file=sys.stderr)
        return 2
    setup_logging(settings.log_level, settings.log_json)
    if settings.store != "redis":
        log.error("reloc worker needs RELOC_STORE=redis: it takes jobs from the queue in Redis and writes scenes "
                  "there; with the memory store the API runs jobs itself")
        return 2
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown or not kinds:
        log.error("unknown job kinds", extra={"kinds": unknown, "known": list(KINDS)})
        return 2
    nice = settings.worker_nice if args.nice is None else args.nice
    if nice > 0 and hasattr(os, "nice"):
        os.nice(nice)
        yield_under_autogroup(nice)
    store = open_store(settings)
    names = settings.method_names
    needs = any(build(n, settings.presets).needs_models for n in names)
    # a worker has the machine's cores to itself but for the localisations it yields to
    bundles = load_models(settings.models_dir, max(1, len(os.sched_getaffinity(0)))) if needs else {}
    resources = Resources(bundles, default_model(bundles), models_dir=str(settings.models_dir))
    methods = {n: build(n, settings.presets, resources) for n in names}
    registrar = Registrar(settings, store, methods, bundles)
    jobs = QueueJobs(settings, store)
    set_context(registrar, jobs)
    name = args.name or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    worker = RelocWorker([jobs.queues[k] for k in kinds], connection=jobs.r, name=name,
                         job_monitoring_interval=settings.job_heartbeat_s, maintenance_interval=MAINTENANCE_S)
    worker.jobs = jobs
    log.info("worker starting", extra={"worker": name, "kinds": kinds, "methods": names, "learned": registrar.learned,
                                       "models": sorted(bundles), "nice": nice})
    worker.work(burst=args.burst, logging_level=settings.log_level.upper(), with_scheduler=False)
    return 0
