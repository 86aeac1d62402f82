"""The synchronous client."""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np

from ._constants import DEFAULT_BASE_URL, DEFAULT_TIMEOUT_S, ENV_BASE_URL, ENV_TOKEN
from ._errors import APIConnectionError, APIStatusError, APITimeoutError
from ._types import DetectResponse

if TYPE_CHECKING:
    from typing_extensions import Self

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

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _request(
        self, method: str, path: str, *, content: bytes | None = None, timeout: Any = None
    ) -> Any:
        """Send one request; map transport failures and error statuses to the client's errors."""
        headers = {"content-type": "application/json"} if content is not None else None
        try:
            response = self._http.request(
                method,
                path,
                content=content,
                headers=headers,
                timeout=httpx.USE_CLIENT_DEFAULT if timeout is None else timeout,
            )
        except httpx.TimeoutException as e:
            raise APITimeoutError(f"{method} {path}: no answer within the timeout") from e
        except httpx.TransportError as e:
            raise APIConnectionError(f"{method} {path}: cannot reach {self.base_url}: {e}") from e
        if response.status_code >= 400:
            raise APIStatusError(
                _error_message(response),
                status_code=response.status_code,
                request_id=response.headers.get("x-request-id"),
            )
        return response.json()

    def _get(self, path: str) -> Any:
        return self._request("GET", path)

    def health(self) -> dict[str, Any]:
        """``GET /healthz``: the service process is alive."""
        return self._get("/healthz")

    def ready(self) -> dict[str, Any]:
        """``GET /readyz``: the model is loaded and warm (raises APIStatusError 503 if not)."""
        return self._get("/readyz")

    def model_info(self) -> dict[str, Any]:
        """``GET /v1/model``: name, version, config and weights checksum of the served model."""
        return self._get("/v1/model")

    def detect(
        self,
        points: Any,
        *,
        normals: Any = None,
        camera_position: Any = None,
        num_centers: int | None = None,
        orbit_samples: int | None = None,
        min_quality: float | None = None,
        top_k: int | None = None,
        table_height: float | None = None,
        return_coefficients: bool = False,
        return_point_quality: bool = False,
        timeout: float | None = None,
        **options: Any,
    ) -> DetectResponse:
        """``POST /v1/grasps``: ranked grasps for one point cloud.

        Args:
            points: ``(N, 3)`` points in a z-up frame (robot base or world), metres.
            normals: optional ``(N, 3)`` outward normals; the service estimates them when absent.
            camera_position: ``(3,)`` camera position in the same frame; orients the
                estimated normals towards the camera (recommended with a single view).
            num_centers, orbit_samples, min_quality, top_k, table_height: detection
                options; ``None`` leaves the service's default (10 centres, 36
                approaches, quality >= 0.5, 20 grasps, table at the lowest point).
            return_coefficients: also return the SH coefficients per preprocessed point.
            return_point_quality: also return the best quality per preprocessed point.
            timeout: seconds for this request (default: the client's timeout).
            options: further request fields, sent verbatim (the service rejects unknown ones).

        Values are sent as JSON numbers with full precision (float32 input round-trips
        exactly). Non-finite values are sent as they are and the service answers 422.

        Raises:
            APIStatusError: the service refused the request (422 names the field at fault).
            APIConnectionError, APITimeoutError: no answer.
        """
        body: dict[str, Any] = {"points": _rows(points)}
        if normals is not None:
            body["normals"] = _rows(normals)
        if camera_position is not None:
            body["camera_position"] = np.asarray(camera_position, dtype=np.float64).tolist()
        for name, value in (
            ("num_centers", num_centers),
            ("orbit_samples", orbit_samples),
            ("min_quality", min_quality),
            ("top_k", top_k),
            ("table_height", table_height),
        ):
            if value is not None:
                body[name] = value
        if return_coefficients:
            body["return_coefficients"] = True
        if return_point_quality:
            body["return_point_quality"] = True
        body.update(options)
        content = json.dumps(body, allow_nan=True, separators=(",", ":")).encode()
        return DetectResponse.model_validate(
            self._request("POST", "/v1/grasps", content=content, timeout=timeout)
        )


def _rows(values: Any) -> list:
    """An array-like of numbers as nested lists of Python floats (exact for float32/64)."""
    return np.asarray(values, dtype=np.float64).tolist()


def _error_message(response: httpx.Response) -> str:
    """The readable part of an error body: ``detail`` (and ``field``), else the raw text."""
    try:
        payload = response.json()
    except ValueError:
        return response.text
    if not isinstance(payload, dict) or "detail" not in payload:
        return response.text
    detail = payload["detail"]
    if isinstance(detail, list):  # request validation: one entry per offending field
        parts = []
        for item in detail:
            if isinstance(item, dict):
                loc = ".".join(str(x) for x in item.get("loc", ()) if x != "body")
                parts.append(f"{loc}: {item.get('msg', '')}" if loc else str(item.get("msg", "")))
            else:
                parts.append(str(item))
        return "; ".join(parts)
    field = payload.get("field")
    return f"{detail} (field: {field})" if field else str(detail)
