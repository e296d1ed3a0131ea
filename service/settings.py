"""The service's configuration: one pydantic-settings class read from `RELOC_*` variables.

Every field is optional; the defaults are the embedded setup of `make run` (in-memory store,
one worker, the models under `models/`, the sample scene registered at start).
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.pipeline.confidence import AMBIGUITY_MARGIN, DEFAULT_THRESHOLD

REPO_ROOT = Path(__file__).resolve().parent.parent
MiB = 1024 * 1024


class Settings(BaseSettings):
    """All knobs of the service. Environment: RELOC_<FIELD NAME IN CAPITALS>."""

    model_config = SettingsConfigDict(env_prefix="RELOC_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes")

    store: Literal["memory", "redis"] = "memory"
    redis_url: str = "redis://127.0.0.1:6379/0"
    redis_prefix: str = Field("reloc:", description="namespace of every key this service writes")
    redis_timeout_s: float = Field(3.0, gt=0, description="socket timeout of every Redis call")
    redis_chunk_bytes: int = Field(8 * MiB, ge=64 * 1024, description="large arrays are split in chunks of this size")
    redis_grace_s: int = Field(60, ge=1, description="replaced versions expire this long after the pointer flips")
    redis_pending_ttl_s: int = Field(900, ge=10, description="keys of an unfinished registration expire after this")

    admin_token: str | None = Field(None, description="bearer token of /admin; unset = admin disabled (503)")
    api_keys: str | None = Field(None, description="comma list; when set, localize needs X-API-Key")

    max_body_bytes: int = Field(32 * MiB, ge=1024, description="limit of any request body except mesh uploads")
    max_mesh_body_bytes: int = Field(256 * MiB, ge=1024, description="limit of the body of PUT /admin/scenes/*")
    max_vertices: int = Field(500_000, ge=3)
    max_image_pixels: int = Field(40_000_000, ge=1, description="decompression-bomb guard per uploaded image")
    max_depth_m: float = Field(10.0, gt=0, description="depth beyond this is treated as no measurement")

    queue_size: int = Field(8, ge=1, description="pending + running localisations per worker before 429")
    localize_threads: int = Field(1, ge=1, description="localisations run in parallel per worker")
    retry_after_s: int = Field(1, ge=1)
    ort_threads: int = Field(0, ge=0, description="onnxruntime intra-op threads; 0 = cores / workers")

    confidence_threshold: float = Field(DEFAULT_THRESHOLD, ge=0.0, le=1.0, description="below it a pose is 'limited'")
    min_valid_depth_fraction: float = Field(0.05, ge=0.0, le=1.0)
    ambiguity_margin: float = Field(AMBIGUITY_MARGIN, ge=0.0, le=1.0,
                                    description="an answer another place scores within this of is 'limited' "
                                                "(reason ambiguous, confidence at most 0.5); 0 = off")
    movable_surfaces: bool = Field(True, description="ICP fits the movable objects' surfaces too (most have not "
                                   "moved since the scan); false: the static surfaces only")
    movable_weight: float = Field(0.0, ge=0.0, le=1.0,
                                  description="weight of the whole mesh's fit, movable objects too, against the "
                                              "static surfaces' when candidate poses are compared")
    cache_scenes: int = Field(8, ge=1, description="prepared scenes each worker keeps (LRU)")
    register_nice: int = Field(10, ge=0, le=19, description="niceness added to the registration thread, so that "
                               "a registration (seconds of CPU) yields the cores to localisations")
    localize_method: Literal["views", "paper", "hybrid"] = Field(
        "views", description="views: view retrieval + ICP; paper: GATs-Loc routing; hybrid: both")
    embeddings: Literal["auto", "always"] = Field(
        "auto", description="auto: registration runs the mesh encoder only when this deployment reads its output "
        "(localize_method paper or hybrid, or no view index); always: for every scene (other workers sharing the "
        "store run another method). Without them a 100k-vertex scene takes 150 MB less in the store")
    view_positions: int = Field(160, ge=0, le=2000, description="camera positions of a scene's view index "
                                "(x 16 yaws x 3 pitches); 0 = no view index")

    models_dir: Path = REPO_ROOT / "models"
    default_model: str | None = Field(None, description="model used when registration names none")
    sample_scene: bool = Field(True, description="register scenes/sample at start when it is absent")
    sample_scene_dir: Path = REPO_ROOT / "scenes" / "sample"
    sample_scene_id: str = "sample"

    log_level: str = "INFO"
    log_json: bool = True
    shutdown_timeout_s: int = Field(20, ge=1, description="grace for in-flight requests on SIGTERM")

    @field_validator("admin_token", "api_keys", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if isinstance(v, str) and not v.strip() else v

    @property
    def api_key_list(self) -> list[str]:
        return [k.strip() for k in (self.api_keys or "").split(",") if k.strip()]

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
