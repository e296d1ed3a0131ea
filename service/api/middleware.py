"""ASGI middleware: request id, access log and metrics, body limit, early 429.

Pure ASGI (not BaseHTTPMiddleware) so that the body is counted as it streams in: a body over
the limit is refused with 413 as soon as the limit is crossed, whatever Content-Length said.
"""
from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Callable

from service.api.logs import request_id_var
from service.metrics import Metrics

log = logging.getLogger("reloc.access")
INTERNAL_ERROR = "internal error; quote the X-Request-ID when reporting it"
_REQUEST_ID_RE = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_LOCALIZE_RE = re.compile(r"^/scenes/[^/]+/localize$")


def template_regex(template: str) -> re.Pattern:
    """`/scenes/{scene_id}` -> a regex matching the concrete paths of that route template."""
    return re.compile("^" + re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)) + "$")


async def send_json(send, status: int, detail: str, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


class RequestContextMiddleware:
    """Assigns the request id (the client's X-Request-ID when sane, else a new one), echoes it,
    logs one JSON access line, counts the request in the metrics, and turns an unhandled error
    into a 500 `{"detail": ...}` without a stack trace."""

    def __init__(self, app, metrics: Metrics, templates: Callable[[], list[str]] | None = None) -> None:
        self.app, self.metrics, self.templates = app, metrics, templates
        self._patterns: list[tuple[re.Pattern, str]] | None = None

    def _template(self, path: str) -> str:
        """Route template of a path the router never saw (refused by the body limit or the
        queue before routing), so that its metrics still land on the right route."""
        if self._patterns is None:
            self._patterns = [(template_regex(t), t) for t in (self.templates() if self.templates else [])]
        return next((t for p, t in self._patterns if p.match(path)), "unmatched")

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        given = headers.get(b"x-request-id", b"").decode("latin-1")
        rid = given if _REQUEST_ID_RE.match(given) else uuid.uuid4().hex
        token = request_id_var.set(rid)
        scope.setdefault("state", {})["request_id"] = rid
        status = {"code": 500, "started": False}
        t0 = time.perf_counter()

        async def send_wrapper(message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                message = {**message, "headers": [*message.get("headers", []), (b"x-request-id", rid.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except Exception:
            log.exception("unhandled error", extra={"path": scope.get("path")})
            if not status["started"]:
                await send_json(send_wrapper, 500, INTERNAL_ERROR)
        finally:
            elapsed = time.perf_counter() - t0
            route = scope.get("route")
            route_path = getattr(route, "path", None) or self._template(scope.get("path", ""))
            method = scope.get("method", "")
            self.metrics.requests.inc(method, route_path, str(status["code"]))
            self.metrics.latency.observe(elapsed, method, route_path)
            log.info("request", extra={"method": method, "path": scope.get("path"), "route": route_path,
                                       "status": status["code"], "duration_ms": round(elapsed * 1000.0, 2),
                                       "client": (scope.get("client") or ("", 0))[0]})
            request_id_var.reset(token)


class BodyLimitMiddleware:
    """Reads the whole request body, refusing it with 413 once it exceeds the limit of its route
    and headers (mesh uploads that carry the admin token have their own, larger limit), then
    replays it to the app. A localize call is refused with 429 before its body is read when the
    worker's queue is already full."""

    def __init__(self, app, limit: Callable[[str, str, dict[bytes, bytes]], int], saturated: Callable[[], bool],
                 retry_after_s: int, on_reject: Callable[[], None]) -> None:
        self.app, self.limit, self.saturated = app, limit, saturated
        self.retry_after = str(int(retry_after_s)).encode()
        self.on_reject = on_reject

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method, path = scope.get("method", "GET"), scope.get("path", "")
        if method == "POST" and _LOCALIZE_RE.match(path) and self.saturated():
            self.on_reject()
            await send_json(send, 429, "too many localisations pending; retry later",
                            [(b"retry-after", self.retry_after)])
            return
        headers = dict(scope.get("headers") or [])
        limit = self.limit(method, path, headers)
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > limit
            except ValueError:
                await send_json(send, 400, "invalid Content-Length header")
                return
            if too_big:
                await send_json(send, 413, f"request body larger than the {limit} bytes allowed",
                                [(b"connection", b"close")])
                return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            size += len(body)
            if size > limit:
                await send_json(send, 413, f"request body larger than the {limit} bytes allowed",
                                [(b"connection", b"close")])
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)
