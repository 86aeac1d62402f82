"""Runs the service with uvicorn (``orbitgrasp serve``)."""

from __future__ import annotations

import uvicorn

from .main import create_app
from .settings import Settings

__all__ = ["serve"]


def serve(settings: Settings) -> None:
    """Serve until interrupted; uvicorn finishes in-flight requests on SIGINT/SIGTERM."""
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=30,
    )
