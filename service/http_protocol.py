"""uvicorn's HTTP/1.1 protocols with a deadline on request headers.

uvicorn times out idle keep-alive connections but not a request whose headers arrive
slowly or never end (a client that trickles one byte a second holds a connection for
ever). :func:`protocol_class` returns the protocol uvicorn would use, extended so that a
connection that has not sent the complete headers of its next request within
``header_timeout_s`` of its first byte (or of connecting) is closed.
"""

from __future__ import annotations

import asyncio
from typing import Any

__all__ = ["protocol_class"]


class _HeaderDeadline:
    """Mixin for uvicorn's ``HttpToolsProtocol`` and ``H11Protocol``: both keep the request
    being served in ``self.cycle`` (set once its headers are complete)."""

    header_timeout_s: float = 10.0

    def _waiting_for_headers(self) -> bool:
        cycle = getattr(self, "cycle", None)
        return cycle is None or bool(getattr(cycle, "response_complete", False))

    def _arm(self) -> None:
        if getattr(self, "_header_timer", None) is None:
            loop = getattr(self, "loop", None) or asyncio.get_running_loop()
            self._header_timer = loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm(self) -> None:
        timer = getattr(self, "_header_timer", None)
        if timer is not None:
            timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        transport = getattr(self, "transport", None)
        if self._waiting_for_headers() and transport is not None and not transport.is_closing():
            transport.close()

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)  # type: ignore[misc]
        self._header_timer = None
        self._arm()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)  # type: ignore[misc]
        if self._waiting_for_headers():
            self._arm()
        else:
            self._disarm()

    def on_response_complete(self) -> None:
        super().on_response_complete()  # type: ignore[misc]
        self._disarm()  # the keep-alive timeout covers the idle time; the first byte re-arms

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)  # type: ignore[misc]


def protocol_class(header_timeout_s: float) -> type:
    """The HTTP protocol class for ``uvicorn.Config(http=...)`` (httptools if installed, else h11)."""
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as base
    except ImportError:  # pragma: no cover - depends on the installation
        from uvicorn.protocols.http.h11_impl import H11Protocol as base
    return type(f"HeaderDeadline{base.__name__}", (_HeaderDeadline, base), {"header_timeout_s": header_timeout_s})
