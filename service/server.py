"""Runs the service with uvicorn (``orbitgrasp serve``)."""

from __future__ import annotations

import uvicorn

from .http_protocol import protocol_class
from .logs import configure_logging
from .main import create_app
from .settings import Settings

__all__ = ["serve"]


class _Server(uvicorn.Server):
    """uvicorn's server, telling the application when shutdown begins.

    uvicorn stops accepting, then waits ``timeout_graceful_shutdown`` for the requests in
    flight and cancels what is left (answered with a plain-text 500). The application's
    :class:`~orbitgrasp.service.main.Lifecycle` starts its drain first, so that a request
    still running near the deadline gets the JSON 503 with ``Retry-After`` instead.
    """

    def __init__(self, config: uvicorn.Config, lifecycle: object) -> None:
        super().__init__(config)
        self._lifecycle = lifecycle

    async def shutdown(self, sockets: list | None = None) -> None:
        self._lifecycle.begin_shutdown()  # type: ignore[attr-defined]
        await super().shutdown(sockets)


def serve(settings: Settings) -> None:
    """Serve until SIGINT/SIGTERM; then stop accepting, let in-flight requests finish,
    answer those still running at the drain deadline with a 503, close the predictor
    (and the gRPC server): all within ``graceful_shutdown_s``."""
    configure_logging(settings.log_level, settings.log_format)
    if settings.device == "cpu":
        from orbitgrasp.model.network import configure_cpu_allocator

        configure_cpu_allocator()  # the network's large tensors stay on the heap: no page faults per request
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        log_config=None,
        access_log=False,
        http=protocol_class(settings.header_timeout_s),
        timeout_graceful_shutdown=max(1, int(settings.graceful_shutdown_s)),
    )
    _Server(config, app.state.lifecycle).run()
