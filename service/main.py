"""Builds the FastAPI application. The model is loaded in the lifespan hook, never at import."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from orbitgrasp import __version__
from orbitgrasp.model.errors import OrbitGraspError

from .routes import grasps, health
from .settings import Settings

__all__ = ["create_app"]

log = logging.getLogger("orbitgrasp.service")


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new application for ``settings`` (default: from the environment)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from orbitgrasp.model.default import load_detector

        from .predictor import Predictor

        app.state.settings = settings
        app.state.ready = False
        detector, card = load_detector(settings.model_path, device=settings.device)
        app.state.model_card = card
        app.state.predictor = Predictor(detector, card)
        if settings.warm_up:
            app.state.predictor.warm_up()
        app.state.ready = True
        log.info("model %s ready (trained=%s)", card["name"], card["trained"])
        yield
        app.state.ready = False

    app = FastAPI(
        title="OrbitGrasp",
        version=__version__,
        description="SE(3)-equivariant grasp detection: POST a point cloud, get ranked 6-DoF grasps.",
        lifespan=lifespan,
    )

    @app.exception_handler(OrbitGraspError)
    async def _bad_input(request: Request, exc: OrbitGraspError) -> JSONResponse:
        return JSONResponse({"detail": str(exc), "field": exc.field}, status_code=422)

    app.include_router(health.router)
    app.include_router(grasps.router)
    return app
