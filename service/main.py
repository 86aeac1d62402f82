"""Builds the FastAPI application. The model is loaded in the lifespan hook, never at import."""

from __future__ import annotations

import asyncio
import logging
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

from .errors import MAX_ERRORS, ServiceError, as_service_error
from .metrics import Metrics
from .middleware import RequestContextMiddleware
from .routes import grasps, health
from .schemas import GraspRequest
from .settings import Settings

__all__ = ["create_app"]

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
    @app.exception_handler(ValueError)
    async def _refused(request: Request, exc: Exception) -> JSONResponse:
        err = as_service_error(exc)
        if not isinstance(exc, ServiceError | OrbitGraspError):
            log.warning("invalid request value: %s", exc)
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
        log.exception("unhandled error")
        return _error(request, 500, "internal error; the request id is in the log")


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

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from orbitgrasp.model.default import load_detector

        from .predictor import Predictor

        if settings.torch_threads is not None:
            import torch

            torch.set_num_threads(settings.torch_threads)
        app.state.ready = False
        detector, card = await asyncio.to_thread(load_detector, settings.model_path, device=settings.device)
        card = {**card, "device": settings.device}
        predictor = Predictor(
            detector,
            card,
            metrics=metrics,
            batch_max_size=settings.batch_max_size,
            batch_max_neighbourhoods=settings.batch_max_neighbourhoods,
            batch_max_delay_s=settings.batch_max_delay_ms / 1000.0,
            queue_size=settings.queue_size,
            retry_after_s=settings.retry_after_s,
            workers=settings.prepare_workers,
        )
        app.state.predictor = predictor
        app.state.model_card = card
        metrics.model.info({k: str(card.get(k)) for k in ("name", "version", "trained", "device")})
        grpc_server = None
        try:
            if settings.warm_up:
                await asyncio.to_thread(predictor.warm_up)
            if settings.grpc_port is not None:
                from .grpc_server import start_grpc_server

                grpc_server = await start_grpc_server(predictor, settings, metrics)
            app.state.ready = True
            log.info("model %s ready (trained=%s, device=%s)", card["name"], card["trained"], settings.device)
            yield
        finally:
            app.state.ready = False
            if grpc_server is not None:
                await grpc_server.stop(settings.graceful_shutdown_s)
            await asyncio.to_thread(predictor.close, settings.graceful_shutdown_s)
            log.info("predictor closed")

    app = FastAPI(
        title="OrbitGrasp",
        version=__version__,
        description="SE(3)-equivariant grasp detection: POST a point cloud, get ranked 6-DoF grasps.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = metrics
    app.state.ready = False
    _install_error_handlers(app)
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
