"""Request and response models of the HTTP API; the OpenAPI file is generated from these."""
from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class ErrorResponse(BaseModel):
    """Body of every 4xx and 5xx answer."""

    detail: str = Field(..., description="what is wrong, for a person")


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    status: Literal["ready"] = "ready"
    models: list[str] = Field(..., description="installed model names")
    default_model: str
    methods: list[str] = Field(default_factory=list, description="methods this service runs; the first answers "
                                                                 "when a localisation names none")
    store: Literal["memory", "redis"]
    scenes_cached: int = Field(..., description="prepared scenes held by the worker that answered")


class Job(BaseModel):
    """A background job: a registration or a scene version's per-scene learning."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"example": {
        "job_id": "5f0c7e1d2b3a4c5d6e7f8a9b0c1d2e3f", "kind": "learn", "scene_id": "office", "status": "running",
        "progress": 0.42, "eta_s": 31.5, "error": None, "result": None, "version": 3, "attempts": 1}})

    job_id: str
    kind: Literal["register", "learn"]
    scene_id: str
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: float = Field(..., ge=0.0, le=1.0, description="share of the job's work done")
    eta_s: float | None = Field(None, description="seconds left at the rate so far; null before it runs")
    error: str | None = Field(None, description="why it failed or was cancelled; while it is retried, why the last "
                                                "attempt failed")
    result: dict[str, Any] | None = Field(None, description="SceneInfo once done")
    version: int | None = Field(None, description="the scene version a learn job learns for")
    attempts: int | None = Field(None, description="runs started so far (a crashed run is retried)")
    worker: str | None = Field(None, description="the worker that runs or ran it (queue backend)")


class JobAccepted(BaseModel):
    """The answer of a registration submitted with wait=false (202)."""

    job_id: str
    status_url: str = Field(..., description="GET it for the job's state")
    scene_id: str
    job: Job | None = None


class SceneInfo(BaseModel):
    model_config = ConfigDict(json_schema_extra={"example": {
        "scene_id": "office", "version": 3, "vertices": 61234, "faces": 120003, "static_vertices": 55012,
        "registered_at": "2026-12-12T09:00:00Z", "model": "gatsloc-cpu",
        "methods": ["views"], "learning": None}})

    scene_id: str
    version: int = Field(..., ge=1, description="grows with every replacement of the scene")
    vertices: int = Field(..., ge=0)
    faces: int = Field(..., ge=0)
    static_vertices: int = Field(..., ge=0, description="vertices that may vote for a pose")
    registered_at: str = Field(..., description="ISO 8601 UTC time of this version's registration")
    model: str = Field(..., description="name of the installed model the scene was registered with (read by "
                                        "the methods that run networks)")
    up: list[float] | None = Field(None, min_length=3, max_length=3, description="the mesh's up direction")
    methods: list[str] = Field(default_factory=list, description="localisation methods this version can answer "
                                                                 "with now")
    learning: Job | None = Field(None, description="the Job of this version's per-scene learning, or null when "
                                                  "none runs for it")


class SceneList(BaseModel):
    scenes: list[SceneInfo]


class LocalizeResult(BaseModel):
    model_config = ConfigDict(json_schema_extra={"example": {
        "scene_id": "office", "scene_version": 3,
        "pose": [[1, 0, 0, 0.5], [0, 1, 0, 1.2], [0, 0, 1, -0.3], [0, 0, 0, 1]],
        "nan": False, "status": "ok", "reason": None, "confidence": 0.93, "inliers": 412,
        "method": "views", "timing_ms": {"decode": 3.1, "encode": 21.0}}})

    scene_id: str
    scene_version: int = Field(..., description="version of the scene that answered")
    pose: list[list[float]] | None = Field(
        ..., description="4x4 world_from_camera (OpenCV camera: x right, y down, z forward; metres); "
                         "null exactly when nan is true")
    nan: bool = Field(..., description="true exactly when no pose could be estimated")
    status: Literal["ok", "limited", "failed"] = Field(
        ..., description="ok: pose trusted; limited: pose with confidence below the threshold; failed: no pose")
    reason: str | None = Field(
        ..., description="machine-readable cause for limited and failed, e.g. too_few_correspondences, "
                         "no_hypothesis, low_inliers, depth_mostly_missing, low_confidence, ambiguous (another place "
                         "in the scene fits the frame about as well), poor_fit (the pose explains too little of "
                         "the frame), underconstrained (the surfaces seen leave the pose free to slide or turn: "
                         "one or two planes), gravity_mismatch, not_near_prior")
    confidence: float = Field(..., ge=0.0, le=1.0)
    inliers: int = Field(..., ge=0)
    timing_ms: dict[str, float] = Field(..., description="milliseconds per stage, and total")
    method: str | None = Field(None, description="the method that answered")
    correspondences: int | None = Field(None, description="3D-3D matches the pose solver received")
    scene_vertices: int | None = Field(None, description="vertices of the scene version that answered")
    model: str | None = Field(None, description="model that answered")
    from_prior: bool = Field(False, description="true: the pose was found near the request's prior, without a "
                                                "search of the whole scene")
    request_id: str | None = Field(None, description="the X-Request-ID of this call")
    served_from_cache: bool = Field(False, description="true when the store was unreachable and this "
                                                       "worker answered from its cached scene")
