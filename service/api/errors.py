"""Mapping of every failure to an HTTP status and a `{"detail": "..."}` body for a person."""
from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.api.middleware import INTERNAL_ERROR, template_regex
from service.decode import DecodeError
from service.errors import JobFailed, MethodNotAvailable, NotReady, Saturated, SceneNotFound, UnknownModel
from service.jobs import JobFinished, JobNotFound
from service.scene.load import MeshError
from service.store.base import StoreUnavailable, VersionConflict

log = logging.getLogger("reloc.errors")

SCENE_ID_RULE = "scene_id must be 1 to 64 characters of A-Z a-z 0-9 _ . - and must not start with '.'"


def _detail(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = [str(x) for x in err.get("loc", ()) if x not in ("body", "path", "query", "header", "form")]
        field = ".".join(loc) or "request"
        if field == "scene_id":
            parts.append(SCENE_ID_RULE)
        elif err.get("type") == "missing":
            parts.append(f"field '{field}' is required")
        else:
            parts.append(f"{field}: {err.get('msg', 'invalid')}")
    return "; ".join(dict.fromkeys(parts)) or "invalid request"


def _allowed_methods(request: Request) -> str:
    """Every documented method on this path (Starlette names only the first matching route's)."""
    methods: set[str] = set()
    for template, ops in request.app.openapi()["paths"].items():
        if template_regex(template).match(request.url.path):
            methods |= {m.upper() for m in ops}
    return ", ".join(sorted(methods))


def _plain_handler(status: int):
    async def handler(_request: Request, exc: Exception) -> JSONResponse:
        return _detail(status, str(exc))
    return handler


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            headers["Allow"] = _allowed_methods(request)
        return _detail(exc.status_code, str(exc.detail), headers or None)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        return _detail(422, _validation_message(exc))

    # errors whose message is the whole answer
    for exc_type, status in ((DecodeError, 422), (MeshError, 422), (UnknownModel, 422), (MethodNotAvailable, 422),
                             (SceneNotFound, 404), (VersionConflict, 409)):
        app.add_exception_handler(exc_type, _plain_handler(status))

    for exc_type, status in ((JobNotFound, 404), (JobFinished, 409)):
        app.add_exception_handler(exc_type, _plain_handler(status))

    @app.exception_handler(JobFailed)
    async def job_failed(_request: Request, exc: JobFailed) -> JSONResponse:
        if exc.status_code == 500:  # a crash: its message stays in the log
            return _detail(500, INTERNAL_ERROR)
        return _detail(exc.status_code, str(exc), {"Retry-After": "5"} if exc.status_code == 503 else None)

    @app.exception_handler(Saturated)
    async def saturated(_request: Request, exc: Saturated) -> JSONResponse:
        return _detail(429, str(exc), {"Retry-After": str(exc.retry_after_s)})

    @app.exception_handler(StoreUnavailable)
    async def store_down(_request: Request, exc: StoreUnavailable) -> JSONResponse:
        log.warning("store unavailable", extra={"error": str(exc)})
        return _detail(503, f"scene store unavailable: {exc}", {"Retry-After": "2"})

    @app.exception_handler(NotReady)
    async def not_ready(_request: Request, exc: NotReady) -> JSONResponse:
        return _detail(503, str(exc), {"Retry-After": "5"})


def error_responses(*codes: int) -> dict[int | str, dict]:
    """OpenAPI `responses` entries with the ErrorResponse body for the given status codes."""
    from service.schemas import ErrorResponse

    text = {
        400: "malformed request body (e.g. broken multipart framing)",
        401: "missing or wrong credentials (admin bearer token or X-API-Key)",
        404: "unknown scene",
        409: "a newer registration of the same scene finished first",
        413: "request body over the configured limit",
        422: "invalid input: unreadable image or mesh, wrong bit depth, bad intrinsics, bad scene_id, "
             "missing field",
        429: "too many pending calls on this worker; retry after the Retry-After seconds",
        503: "not ready: no model loaded, scene store unreachable, or admin disabled "
             "(RELOC_ADMIN_TOKEN unset)",
    }
    return {c: {"model": ErrorResponse, "description": text[c]} for c in codes}
