"""Runs the service with uvicorn (``orbitgrasp serve``)."""

from __future__ import annotations

import uvicorn

from .logs import configure_logging
from .main import create_app
from .settings import Settings

__all__ = ["serve"]


def serve(settings: Settings) -> None:
    """Serve until SIGINT/SIGTERM; then stop accepting, let in-flight requests finish
    (at most ``graceful_shutdown_s``), and close the predictor (and the gRPC server)."""
    configure_logging(settings.log_level, settings.log_format)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=None,
        access_log=False,
        timeout_graceful_shutdown=int(max(1, round(settings.graceful_shutdown_s))),
    )
