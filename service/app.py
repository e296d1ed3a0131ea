"""The FastAPI application: factory and lifespan.

The lifespan opens the store, loads every installed model's ONNX sessions once (when a method
it runs reads them), and registers the sample scene when configured (the default of `make run`),
before the first request.
"""
from __future__ import annotations

import hmac
import logging
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from methods import load_models, method_class
from service.api import admin, health, scenes, ui
from service.api.errors import install_error_handlers
from service.api.middleware import BodyLimitMiddleware, RequestContextMiddleware
from service.metrics import Metrics
from service.runtime import RETRY_AFTER_S, Runtime
from service.settings import Settings, get_settings
from service.store import SceneStore, open_store

log = logging.getLogger("reloc.app")
API_VERSION = "1.0.0"
_ADMIN_PUT = re.compile(r"^/admin/scenes/[^/]+$")

DESCRIPTION = """Camera relocalisation (GATs-Loc) against registered scene meshes.

Register a textured or vertex-coloured triangle mesh (admin), then send one RGB-D frame with its
pinhole intrinsics and get back the 4x4 camera-to-world pose, a confidence in [0, 1] and a status.
Every error body is `{"detail": "..."}`."""


def _has_admin_token(headers: dict[bytes, bytes], token: str | None) -> bool:
    """Whether the raw headers carry `Authorization: Bearer <token>` (constant-time compare)."""
    scheme, _, given = headers.get(b"authorization", b"").decode("latin-1").partition(" ")
    return bool(token) and scheme.lower() == "bearer" and hmac.compare_digest(
        given.strip().encode("utf-8"), token.encode("utf-8"))


def create_app(settings: Settings | None = None, *, store: SceneStore | None = None,
               bundles: dict[str, Any] | None = None) -> FastAPI:
    """The app. Arguments left out come from the settings (environment) in the lifespan;
    tests pass their own store or models."""
    settings = settings or get_settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if bundles is None:
            # models cost memory and start-up time: loaded only when a method run here reads them
            wanted = any(method_class(name).needs_models for name in settings.method_names)
            loaded = load_models(settings.models_dir, settings.onnx_threads) if wanted else {}
        else:
            loaded = bundles
        runtime = Runtime(settings, store if store is not None else open_store(settings), loaded, metrics)
        app.state.runtime = runtime
        log.info("starting", extra={"store": settings.store, "models": sorted(runtime.bundles),
                                    "onnx_threads": settings.onnx_threads, "queue_size": settings.queue_size})
        runtime.autoload_sample()
        try:
            yield
        finally:
            log.info("shutting down")
            runtime.close()

    app = FastAPI(title="reloc", version=API_VERSION, description=DESCRIPTION, lifespan=lifespan)
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(scenes.router)
    app.include_router(admin.router)
    app.include_router(ui.router)

    def body_limit(method: str, path: str, headers: dict[bytes, bytes]) -> int:
        # The mesh limit only with the admin token: without it nobody can make a worker buffer
        # a mesh-sized body just to be answered 401.
        if method == "PUT" and _ADMIN_PUT.match(path) and _has_admin_token(headers, settings.admin_token):
            return settings.max_mesh_body_bytes
        return settings.max_body_bytes

    def saturated() -> bool:
        runtime = getattr(app.state, "runtime", None)
        return runtime is not None and runtime.localize_queue.full

    app.add_middleware(BodyLimitMiddleware, limit=body_limit, saturated=saturated,
                       retry_after_s=RETRY_AFTER_S, on_reject=metrics.rejected.inc)
    app.add_middleware(RequestContextMiddleware, metrics=metrics, templates=lambda: list(app.openapi()["paths"]))
    return app
