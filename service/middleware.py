"""The request middleware (plain ASGI): request id, access log, request metrics.

Every HTTP response carries ``X-Request-ID``: the caller's, when it sent a usable one
(1-128 of ``A-Za-z0-9._:-``), else a new one. One structured log line per request
(``method``, ``path``, ``status``, ``duration_ms``) and the request counters and latency
histogram of :class:`~orbitgrasp.service.metrics.Metrics`, labelled by route template.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .logs import new_request_id, request_id_var, valid_request_id
from .metrics import Metrics

__all__ = ["RequestContextMiddleware"]

log = logging.getLogger("orbitgrasp.service.access")

#: Routes not logged at info level (probes and scrapes would drown the log).
_QUIET = {"/healthz", "/readyz", "/metrics"}


class RequestContextMiddleware:
    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        incoming = headers.get(b"x-request-id", b"").decode("latin-1") or None
        rid = valid_request_id(incoming) or new_request_id()
        scope.setdefault("state", {})["request_id"] = rid
        token = request_id_var.set(rid)
        status = 500
        start = time.perf_counter()
        scope["state"]["received"] = start
        self.metrics.in_flight.labels("http").inc()

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            seconds = time.perf_counter() - start
            self.metrics.in_flight.labels("http").dec()
            route = _route_template(scope)
            self.metrics.requests.labels("http", route, str(status)).inc()
            self.metrics.latency.labels("http", route).observe(seconds)
            level = logging.DEBUG if scope.get("path") in _QUIET and status < 400 else logging.INFO
            log.log(
                level,
                "%s %s %d",
                scope.get("method"),
                scope.get("path"),
                status,
                extra={
                    "method": scope.get("method"),
                    "path": scope.get("path"),
                    "status": status,
                    "duration_ms": round(seconds * 1000.0, 3),
                    "client": (scope.get("client") or ("-",))[0],
                },
            )
            request_id_var.reset(token)


def _route_template(scope: dict[str, Any]) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    return path if path else "unmatched"
