"""`reloc serve`: the HTTP service under uvicorn with RELOC_WORKERS worker processes.

SIGTERM / Ctrl-C shut down gracefully: uvicorn stops accepting, in-flight requests get up to
RELOC_SHUTDOWN_TIMEOUT_S to finish, then the lifespan closes the pools and the store.
"""
from __future__ import annotations

import argparse
import os
import sys

from service.api.logs import setup_logging, uvicorn_log_config
from service.settings import Settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="overrides RELOC_HOST")
    parser.add_argument("--port", type=int, help="overrides RELOC_PORT")
    parser.add_argument("--workers", type=int, help="overrides RELOC_WORKERS")
    parser.add_argument("--store", choices=["memory", "redis"], help="overrides RELOC_STORE")


def run(args: argparse.Namespace) -> int:
    # One BLAS thread per worker (before numpy loads, so uvicorn's workers inherit it): the
    # routing and RANSAC products are small, and BLAS threads on top of onnxruntime's only
    # fight over the cores (`reloc bench http --blas-threads` measures the difference).
    for name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    import uvicorn

    # Worker processes read their settings from the environment, so overrides go there.
    for name in ("host", "port", "workers", "store"):
        value = getattr(args, name, None)
        if value is not None:
            os.environ[f"RELOC_{name.upper()}"] = str(value)
    try:
        settings = Settings()
    except Exception as exc:
        print(f"reloc serve: invalid configuration: {exc}", file=sys.stderr)
        return 2
    if settings.workers > 1 and settings.store == "memory":
        print(f"reloc serve: RELOC_WORKERS={settings.workers} needs a store every worker shares: "
              "set RELOC_STORE=redis (and RELOC_REDIS_URL). With the in-memory store each worker "
              "would see only the scenes registered through itself.", file=sys.stderr)
        return 2
    if settings.workers > 1 and settings.job_backend == "inline":
        print(f"reloc serve: RELOC_WORKERS={settings.workers} with RELOC_JOBS=inline would keep each job's record "
              "in the one worker process that took it, so polling it through another would not find it: "
              "use the job queue (RELOC_JOBS=queue, or auto with RELOC_STORE=redis) and `reloc worker`.",
              file=sys.stderr)
        return 2
    setup_logging(settings.log_level, settings.log_json)
    uvicorn.run("service.app:create_app", factory=True, host=settings.host, port=settings.port,
                workers=settings.workers, log_config=uvicorn_log_config(settings.log_level, settings.log_json),
                access_log=False, timeout_graceful_shutdown=settings.shutdown_timeout_s,
                proxy_headers=True, server_header=False)
    return 0
