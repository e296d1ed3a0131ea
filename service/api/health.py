"""Liveness, readiness and metrics."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse

from service.api.deps import RuntimeDep
from service.api.errors import error_responses
from service.schemas import Health, Readiness

router = APIRouter(tags=["operations"])


@router.get("/healthz", operation_id="healthz", response_model=Health, summary="liveness")
async def healthz() -> Health:
    return Health()


@router.get("/readyz", operation_id="readyz", response_model=Readiness, summary="models loaded and store reachable",
            responses=error_responses(503))
def readyz(runtime: RuntimeDep) -> Readiness | JSONResponse:
    problem = runtime.readiness_problem()
    if problem is not None:
        return JSONResponse({"detail": problem}, status_code=503, headers={"Retry-After": "5"})
    return Readiness(models=sorted(runtime.bundles), default_model=runtime.default_model,
                     methods=[runtime.settings.method, *(m for m in runtime.methods if m != runtime.settings.method)],
                     store=runtime.settings.store, scenes_cached=len(runtime.cache))


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics of the worker that answers",
            response_class=PlainTextResponse,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format 0.0.4"}})
async def metrics(runtime: RuntimeDep) -> PlainTextResponse:
    return PlainTextResponse(runtime.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
