"""The synchronous client."""

from __future__ import annotations

import os
from typing import Any

import httpx

from ._constants import DEFAULT_BASE_URL, DEFAULT_TIMEOUT_S, ENV_BASE_URL, ENV_TOKEN
from ._errors import APIConnectionError, APIStatusError, APITimeoutError

__all__ = ["OrbitGraspClient"]


class OrbitGraspClient:
    """A connection to one OrbitGrasp service.

    Args:
        base_url: service root; default ``$ORBITGRASP_URL`` or ``http://127.0.0.1:8000``.
        token: bearer token; default ``$ORBITGRASP_TOKEN`` (none if unset).
        timeout: seconds per request.
        transport: an httpx transport (tests inject ``httpx.MockTransport``).

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        *,
        base_url: str | None = None,
        token: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = base_url or os.environ.get(ENV_BASE_URL, DEFAULT_BASE_URL)
        token = token if token is not None else os.environ.get(ENV_TOKEN)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=self.base_url, timeout=timeout, headers=headers, transport=transport
        )

    def __enter__(self) -> "OrbitGraspClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _get(self, path: str) -> Any:
        try:
            response = self._http.get(path)
        except httpx.TimeoutException as e:
            raise APITimeoutError(f"GET {path}: no answer within the timeout") from e
        except httpx.TransportError as e:
            raise APIConnectionError(f"GET {path}: cannot reach {self.base_url}: {e}") from e
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise APIStatusError(
                str(detail),
                status_code=response.status_code,
                request_id=response.headers.get("x-request-id"),
            )
        return response.json()

    def health(self) -> dict[str, Any]:
        """``GET /healthz``: the service process is alive."""
        return self._get("/healthz")

    def ready(self) -> dict[str, Any]:
        """``GET /readyz``: the model is loaded and warm (raises APIStatusError 503 if not)."""
        return self._get("/readyz")

    def model_info(self) -> dict[str, Any]:
        """``GET /v1/model``: name, version, config and weights checksum of the served model."""
        return self._get("/v1/model")
