"""The service's configuration: one pydantic-settings class read from `RELOC_*` variables.

Every field is optional; the defaults are the embedded setup of `make run` (in-memory store,
one worker, the default method, the sample scene registered at start). `reloc config` writes
the reference table of these variables that the README carries.
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from methods import add_plugins, parse_presets, with_requirements

REPO_ROOT = Path(__file__).resolve().parent.parent
MiB = 1024 * 1024


class Settings(BaseSettings):
    """The operational settings of the service. Environment: RELOC_<FIELD NAME IN CAPITALS>.
    Algorithm knobs are not here: they are the methods' presets (`preset`)."""

    model_config = SettingsConfigDict(env_prefix="RELOC_", extra="ignore")

    host: str = Field("127.0.0.1", description="listen address")
    port: int = Field(8000, ge=0, le=65535, description="listen port")
    workers: int = Field(1, ge=1, le=64, description="worker processes; more than one needs store=redis")

    store: Literal["memory", "redis"] = Field("memory", description="where scenes live: this process, or Redis")
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="the shared store")
    redis_prefix: str = Field("reloc:", description="namespace of every key this service writes")
    redis_timeout_s: float = Field(3.0, gt=0, description="socket timeout of every Redis call")

    admin_token: str | None = Field(None, description="bearer token of /admin; unset: admin answers 503")
    api_keys: str | None = Field(None, description="comma list; when set, localize needs X-API-Key")

    max_body_bytes: int = Field(32 * MiB, ge=1024, description="body limit (413) of any request but mesh uploads")
    max_mesh_body_bytes: int = Field(256 * MiB, ge=1024, description="body limit of PUT /admin/scenes/*")
    max_vertices: int = Field(500_000, ge=3, description="largest mesh accepted")
    max_image_pixels: int = Field(40_000_000, ge=1, description="decompression-bomb guard per uploaded image")
    max_depth_m: float = Field(10.0, gt=0, description="depth beyond this is no measurement")

    queue_size: int = Field(8, ge=1, description="localisations pending + running per worker before 429")
    localize_threads: int = Field(1, ge=1, description="localisations running at once per worker")
    ort_threads: int = Field(0, ge=0, description="onnxruntime intra-op threads; 0: cores / workers")
    cache_scenes: int = Field(8, ge=1, description="prepared scenes each worker keeps (LRU)")

    method: str = Field("views", description="the method a localisation uses when it names none")
    methods: str = Field("", description="comma list of the methods registration prepares and workers run "
                         "(each with what it requires); empty: the default method's")
    preset: str = Field("", description="the methods' algorithm presets: a name (for every method that has it), "
                        "or method=preset,...; empty: each method's default")

    plugins: str = Field("", description="methods from outside this package: name=module:Class,...")

    jobs: Literal["auto", "inline", "queue"] = Field(
        "auto", description="where registrations and learning run: inline (a thread of the API process), queue "
        "(`reloc worker` processes over Redis); auto: inline with store=memory, queue with store=redis")
    job_ttl_s: int = Field(86400, ge=60, description="how long a job's record, result and upload are kept")
    job_retries: int = Field(2, ge=0, le=10, description="runs of a job after a crash or lost worker")
    job_timeout_s: int = Field(1800, ge=10, description="longest a job may run before its worker stops it")
    job_heartbeat_s: int = Field(5, ge=1, description="a worker's heartbeat interval; a dead worker's job is "
                                 "retried or failed about 60 s after it")
    max_queued_jobs: int = Field(20, ge=1, description="jobs waiting per kind before a registration gets 429 "
                                 "(each waiting registration keeps its upload in Redis, or in memory when inline)")
    register_wait_s: float = Field(600.0, gt=0, description="longest PUT with wait=true waits; then it answers 202")
    worker_nice: int = Field(10, ge=0, le=19, description="niceness added to job threads and `reloc worker`")

    models_dir: Path = Field(REPO_ROOT / "models", description="installed models, one folder each")
    sample_scene: bool = Field(True, description="register scenes/sample as 'sample' at start when absent")

    log_level: str = Field("INFO", description="logging level")
    log_json: bool = Field(True, description="JSON log lines on stderr")
    shutdown_timeout_s: int = Field(20, ge=1, description="grace for in-flight requests on SIGTERM")

    @field_validator("admin_token", "api_keys", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if isinstance(v, str) and not v.strip() else v

    @model_validator(mode="after")
    def _methods_known(self) -> Settings:
        add_plugins(self.plugins)
        _ = self.presets  # read for its check only: raises ValueError for an unknown method or preset
        if self.jobs == "queue" and self.store != "redis":
            raise ValueError("jobs=queue needs store=redis: workers and the API share the queue and the scenes there")
        return self

    @property
    def job_backend(self) -> Literal["inline", "queue"]:
        if self.jobs == "auto":
            return "queue" if self.store == "redis" else "inline"
        return self.jobs

    @property
    def api_key_list(self) -> list[str]:
        return [k.strip() for k in (self.api_keys or "").split(",") if k.strip()]

    @property
    def method_names(self) -> list[str]:
        """The methods this deployment runs, each after what it requires."""
        named = [m.strip() for m in self.methods.split(",") if m.strip()] or [self.method]
        if self.method not in named:
            named.append(self.method)
        return with_requirements(named)

    @property
    def presets(self) -> dict[str, str]:
        return parse_presets(self.preset, self.method_names)

    @property
    def onnx_threads(self) -> int:
        """Intra-op threads per worker: the machine's cores shared by the workers."""
        if self.ort_threads:
            return self.ort_threads
        try:
            cores = len(os.sched_getaffinity(0))  # honours CPU pinning (containers, taskset)
        except AttributeError:
            cores = os.cpu_count() or 1
        return max(1, cores // self.workers)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
