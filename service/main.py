"""Builds the FastAPI application. The model is loaded in the lifespan hook, never at import."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from orbitgrasp import __version__
from orbitgrasp.model.errors import OrbitGraspError

from .codec import BodyBudget
from .errors import MAX_ERRORS, ServiceError, as_service_error
from .metrics import Metrics
from .middleware import RequestContextMiddleware
from .routes import grasps, health
from .schemas import GraspRequest
from .settings import Settings

__all__ = ["Lifecycle", "create_app"]

log = logging.getLogger("orbitgrasp.service")


def _request_id(request: Request) -> str | None:
    return request.scope.get("state", {}).get("request_id")


def _error(request: Request, status: int, detail: str, *, field: str | None = None,
           errors: list[dict[str, Any]] | None = None, headers: dict[str, str] | None = None) -> JSONResponse:
    body = {"detail": detail, "field": field, "errors": errors, "request_id": _request_id(request)}
    return JSONResponse(body, status_code=status, headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    @app.exception_handler(OrbitGraspError)
    async def _refused(request: Request, exc: Exception) -> JSONResponse:
        err = as_service_error(exc)
        assert err is not None  # both kinds map to an answer
        if err.status >= 500 and err.status != 503:
            log.error("%s", err.detail)
        return _error(request, err.status, err.detail, field=err.field, errors=err.errors, headers=err.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        items = []
        for e in exc.errors()[:MAX_ERRORS]:
            name = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            items.append({"field": name or None, "message": f"{name}: {e.get('msg', '')}" if name else str(e.get("msg"))})
        return _error(request, 422, "; ".join(i["message"] for i in items[:3]) or "invalid request",
                      field=items[0]["field"] if items else None, errors=items)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _error(request, exc.status_code, str(exc.detail), headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("internal error: %r", exc, exc_info=exc)
        rid = _request_id(request)
        return _error(request, 500, f"internal error (request id {rid}); the traceback is in the service's log")


def _install_docs(app: FastAPI) -> None:
    """``/openapi.json``, ``/docs`` and ``/redoc``, behind the token like every API route."""
    from fastapi import Depends
    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html

    from .deps import require_token

    guard = [Depends(require_token)]

    @app.get("/openapi.json", include_in_schema=False, dependencies=guard)
    def openapi_document() -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False, dependencies=guard)
    def swagger() -> Any:
        return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{app.title} - API")

    @app.get("/redoc", include_in_schema=False, dependencies=guard)
    def redoc() -> Any:
        return get_redoc_html(openapi_url="/openapi.json", title=f"{app.title} - API")


class Lifecycle:
    """Shutdown's one deadline, shared by uvicorn, the predictor and the gRPC server.

    :meth:`begin_shutdown` (called by :func:`orbitgrasp.service.server.serve` when a
    signal arrives, before uvicorn waits for the requests in flight) makes ``/readyz``
    fail, refuses new requests and gives the running ones ``graceful_shutdown_s`` less a
    margin to finish; at that drain deadline they are answered with a JSON 503 and
    ``Retry-After``. Closing the predictor afterwards takes what is left of the setting.
    """

    def __init__(self, graceful_shutdown_s: float) -> None:
        self.graceful_shutdown_s = graceful_shutdown_s
        self.deadline: float | None = None  # time.monotonic() by which the process should be gone
        self.predictor: Any = None
        self.grpc_server: Any = None
        self._grpc_stop: asyncio.Task | None = None

    @property
    def margin_s(self) -> float:
        """Time kept back from the drain for the 503s to be sent and the threads to stop."""
        return min(1.0, self.graceful_shutdown_s / 4.0)

    def begin_shutdown(self) -> None:
        if self.deadline is not None:
            return
        self.deadline = time.monotonic() + self.graceful_shutdown_s
        drain = self.graceful_shutdown_s - self.margin_s
        log.info("shutting down: in-flight requests have %.1f s", drain)
        if self.predictor is not None:
            self.predictor.begin_shutdown(drain)
        if self.grpc_server is not None:
            self._grpc_stop = asyncio.ensure_future(self.grpc_server.stop(drain + self.margin_s / 2))

    def remaining(self) -> float:
        """Seconds left of the shutdown deadline (the whole setting before shutdown began)."""
        if self.deadline is None:
            return self.graceful_shutdown_s
        return max(self.deadline - time.monotonic(), 0.0)

    async def stop_grpc(self) -> None:
        if self._grpc_stop is not None:
            await self._grpc_stop
        elif self.grpc_server is not None:
            await self.grpc_server.stop(self.remaining())


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document plus the JSON request body's schemas (the route reads its body itself)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = FastAPI.openapi(app)
    request_schema = GraspRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, definition in request_schema.pop("$defs", {}).items():
        components.setdefault(name, definition)
    components["GraspRequest"] = request_schema
    app.openapi_schema = schema
    return schema


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new application for ``settings`` (default: from the environment)."""
    settings = settings or Settings()
    metrics = Metrics()
    lifecycle = Lifecycle(settings.graceful_shutdown_s)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from orbitgrasp.model.default import load_detector

        from .predictor import Predictor

        app.state.ready = False
        detector, card = await asyncio.to_thread(load_detector, settings.model_path, model=settings.model, device=settings.device, precision=settings.precision)
        card = {**card, "device": settings.device}
        predictor = Predictor.from_settings(detector, card, settings, metrics=metrics)
        app.state.predictor = predictor
        lifecycle.predictor = predictor
        card = app.state.model_card = predictor.card
        metrics.model.info({k: str(card.get(k)) for k in ("name", "version", "trained", "device")})
        grpc_server = None
        try:
            if settings.warm_up:
                await asyncio.to_thread(predictor.warm_up)
            if settings.grpc_port is not None:
                from .grpc_server import start_grpc_server

                grpc_server = await start_grpc_server(predictor, settings, metrics)
                lifecycle.grpc_server = grpc_server
            app.state.ready = True
            log.info("model %s ready (trained=%s, device=%s)", card["name"], card["trained"], settings.device)
            yield
        finally:
            app.state.ready = False
            lifecycle.begin_shutdown()  # a no-op when the server began it on the signal
            await lifecycle.stop_grpc()
            # Keep back half the margin for the interpreter to exit within the setting.
            await asyncio.to_thread(predictor.close, max(lifecycle.remaining() - lifecycle.margin_s / 2, 0.0))
            log.info("predictor closed")

    app = FastAPI(
        title="OrbitGrasp",
        version=__version__,
        description="SE(3)-equivariant grasp detection: POST a point cloud, get ranked 6-DoF grasps.",
        lifespan=lifespan,
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.lifecycle = lifecycle
    app.state.body_budget = BodyBudget(settings.max_inflight_body_bytes, settings.retry_after_s)
    app.state.ready = False
    _install_error_handlers(app)
    _install_docs(app)
    app.include_router(health.router)
    app.include_router(health.protected)
    app.include_router(grasps.router)
    if settings.viewer:
        from .routes import viewer

        viewer.install(app)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "X-Request-ID"],
            expose_headers=["X-Request-ID", "Server-Timing", "Retry-After"],
        )
    app.add_middleware(RequestContextMiddleware, metrics=metrics)
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
