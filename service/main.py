"""Builds the FastAPI application. The model is loaded in the lifespan hook, never at import."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from orbitgrasp import __version__
from orbitgrasp.model.default import describe_default_model

from .routes import health
from .settings import Settings

__all__ = ["create_app"]


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new application for ``settings`` (default: from the environment)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.settings = settings
        app.state.model_card = describe_default_model(settings.model_path)
        app.state.ready = True
        yield
        app.state.ready = False

    app = FastAPI(
        title="OrbitGrasp",
        version=__version__,
        description="SE(3)-equivariant grasp detection: POST a point cloud, get ranked 6-DoF grasps.",
        lifespan=lifespan,
    )
    app.include_router(health.router)
    return app
