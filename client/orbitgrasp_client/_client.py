"""The clients: :class:`OrbitGraspClient` (sync) and :class:`AsyncOrbitGraspClient`.

Both are thin: the request bodies and the reading of answers live in :mod:`._wire`, when
to retry in :mod:`._retry`; a client only sends, waits and sends again.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import warnings
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import httpx

from ._constants import DEFAULT_BASE_URL, DEFAULT_TIMEOUT_S, ENV_BASE_URL, ENV_TOKEN, TIMEOUT_HEADER
from ._retry import RetryPolicy
from ._types import DetectResponse
from ._wire import (
    DETECT_PATH,
    DetectOptions,
    WireFormat,
    cloud_arrays,
    connection_error,
    detect_body,
    normals_facing_away,
    parse_detect,
    parse_json,
    resolve_wire_format,
)

if TYPE_CHECKING:
    from typing_extensions import Self, Unpack

__all__ = ["AsyncOrbitGraspClient", "NormalsWarning", "OrbitGraspClient"]

_NO_RETRY = RetryPolicy(max_retries=0)
Timeout = float | httpx.Timeout | None

#: Given normals are called unoriented when more than this fraction points away from the camera.
NORMALS_AWAY_LIMIT = 0.5


class NormalsWarning(UserWarning):
    """Given normals disagree with the camera position (most point away from it)."""


def read_timeout(timeout: Timeout) -> float | None:
    """Seconds the client waits for an answer (the read timeout), or ``None`` for no limit."""
    if isinstance(timeout, httpx.Timeout):
        return timeout.read
    return None if timeout is None else float(timeout)


def _normals_notes(points: Any, normals: Any, options: Mapping[str, Any]) -> tuple[str, ...]:
    camera = options.get("camera_position")
    away = normals_facing_away(points, normals, camera)
    if away is None or away <= NORMALS_AWAY_LIMIT:
        return ()
    cam = ", ".join(f"{float(v):g}" for v in camera)
    return (
        f"{away:.0%} of the given normals point away from the camera at ({cam}): they look unoriented or "
        "inward, which costs grasps; orient them towards the camera, or leave them out so that the service "
        "estimates them (orbitgrasp-client detect --ignore-normals)",
    )


class _BaseClient:
    """Settings and request building common to both clients (see :class:`OrbitGraspClient`)."""

    _http_class: ClassVar[type[httpx.Client] | type[httpx.AsyncClient]]

    def __init__(
        self,
        *,
        base_url: str | None = None,
        token: str | None = None,
        timeout: Timeout = DEFAULT_TIMEOUT_S,
        max_retries: int | None = None,
        retry_policy: RetryPolicy | None = None,
        wire_format: WireFormat = "auto",
        transport: httpx.BaseTransport | httpx.AsyncBaseTransport | None = None,
    ) -> None:
        resolve_wire_format(wire_format, 0)  # validates it
        self.base_url = (base_url or os.environ.get(ENV_BASE_URL) or DEFAULT_BASE_URL).rstrip("/")
        token = token if token is not None else os.environ.get(ENV_TOKEN)
        policy = retry_policy or RetryPolicy()
        if max_retries is not None:
            policy = dataclasses.replace(policy, max_retries=max_retries)
        self.retry_policy = policy
        self.wire_format = wire_format
        self.timeout = timeout
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http: Any = self._http_class(
            base_url=self.base_url, timeout=timeout, headers=headers, transport=transport
        )

    @property
    def max_retries(self) -> int:
        return self.retry_policy.max_retries

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(base_url={self.base_url!r}, wire_format={self.wire_format!r}, "
            f"timeout={self.timeout!r}, max_retries={self.max_retries})"
        )

    def _build(
        self,
        method: str,
        path: str,
        *,
        timeout: Timeout | None = None,
        content: bytes | None = None,
        headers: Mapping[str, str] | None = None,
        params: Mapping[str, str] | None = None,
    ) -> httpx.Request:
        return self._http.build_request(
            method,
            path,
            content=content,
            headers=headers,
            params=params,
            timeout=httpx.USE_CLIENT_DEFAULT if timeout is None else timeout,
        )

    def _detect_request(
        self, points: Any, normals: Any, wire_format: str | None, timeout: Timeout,
        options: Mapping[str, Any],
    ) -> tuple[httpx.Request, tuple[str, ...]]:
        """The request, and the notes for the answer (also issued as :class:`NormalsWarning`).

        ``X-Request-Timeout`` carries the read timeout, so the service stops working on a
        request once its client has given up on it.
        """
        points, normals = cloud_arrays(points, normals)
        body = detect_body(points, normals, options, wire_format or self.wire_format)
        notes = _normals_notes(points, normals, options)
        for note in notes:
            warnings.warn(note, NormalsWarning, stacklevel=3)
        headers = dict(body.headers)
        seconds = read_timeout(self.timeout if timeout is None else timeout)
        if seconds is not None:
            headers[TIMEOUT_HEADER] = f"{seconds:g}"
        request = self._build(
            "POST", DETECT_PATH, timeout=timeout, content=body.content, headers=headers, params=body.params,
        )
        return request, notes

    @staticmethod
    def _detect_answer(response: httpx.Response, notes: tuple[str, ...]) -> DetectResponse:
        out = parse_detect(response)
        return out.model_copy(update={"warnings": notes}) if notes else out

    @staticmethod
    def _final(request: httpx.Request, outcome: httpx.Response | Exception) -> httpx.Response:
        """The answer of the last try, or the client's error for its transport failure."""
        if isinstance(outcome, Exception):
            raise connection_error(outcome, request) from outcome
        return outcome


class OrbitGraspClient(_BaseClient):
    """A connection to one OrbitGrasp service (synchronous).

    Args (keyword-only):
        base_url: service root; default ``$ORBITGRASP_URL`` or ``http://127.0.0.1:8000``.
        token: bearer token; default ``$ORBITGRASP_TOKEN`` (none if unset).
        timeout: seconds per request (float or :class:`httpx.Timeout`); default 120, enough
            for a full 640 x 480 frame on a CPU. Detections send the read timeout as
            ``X-Request-Timeout``, so the service gives up when the client does.
        max_retries: retries after the first try on connect errors and 503 (default 2;
            0 disables). What is retried and how long it waits: :mod:`orbitgrasp_client._retry`.
        retry_policy: a full :class:`RetryPolicy` (backoff, jitter, sleep function).
        wire_format: ``"auto"`` (raw float32 for clouds of >= 1000 points, JSON below),
            ``"binary"`` or ``"json"``; :meth:`detect` can override it per call.
        transport: an httpx transport (tests inject :class:`httpx.MockTransport`).

    Use as a context manager, or call :meth:`close`. Every method raises the errors of
    :mod:`orbitgrasp_client._errors` (``APIError`` and its subclasses).
    """

    _http_class = httpx.Client

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _attempt(self, request: httpx.Request) -> httpx.Response | Exception:
        try:
            return self._http.send(request)
        except httpx.TransportError as e:
            return e

    def _send(self, request: httpx.Request, policy: RetryPolicy | None = None) -> httpx.Response:
        policy = policy or self.retry_policy
        for retries_taken in itertools.count():
            outcome = self._attempt(request)
            delay = policy.next_delay(retries_taken, outcome)
            if delay is None:
                return self._final(request, outcome)
            policy.sleep(delay)
        raise AssertionError("unreachable")

    def _get(self, path: str, policy: RetryPolicy | None = None) -> Any:
        return parse_json(self._send(self._build("GET", path), policy))

    def health(self) -> dict[str, Any]:
        """``GET /healthz``: the service process is alive (``{"status": "ok"}``)."""
        return self._get("/healthz")

    def ready(self) -> dict[str, Any]:
        """``GET /readyz``: the model is loaded and warm. A probe of the present state: not
        retried; raises :class:`ServiceUnavailableError` (503) while the model loads."""
        return self._get("/readyz", _NO_RETRY)

    def model_info(self) -> dict[str, Any]:
        """``GET /v1/model``: name, version, config and weights checksum of the served model."""
        return self._get("/v1/model")

    def detect(
        self,
        points: Any,
        *,
        normals: Any = None,
        wire_format: WireFormat | None = None,
        timeout: Timeout = None,
        **options: Unpack[DetectOptions],
    ) -> DetectResponse:
        """``POST /v1/grasps``: ranked grasps for one point cloud.

        Args:
            points: ``(N, 3)`` points in a z-up frame (robot base or world), metres, or
                a point-cloud object with ``.points`` (and ``.normals``), such as an
                ``open3d.geometry.PointCloud`` or :class:`orbitgrasp_client.io.PointCloud`.
            normals: optional ``(N, 3)`` outward unit normals; estimated by the service
                when absent. With ``camera_position``, normals mostly pointing away from
                the camera are reported (:class:`NormalsWarning`, ``warnings`` of the
                answer).
            wire_format: ``"auto"``, ``"binary"`` or ``"json"`` for this call (default: the
                client's). Either format gives the same grasps (see :mod:`._wire`).
            timeout: seconds for this request (default: the client's timeout).
            options: detection options (:class:`DetectOptions`: ``camera_position``,
                ``num_centers``, ``min_quality``, ``top_k``, ``table_height``, ...); absent
                or ``None``: the service's default (10 centres, 36 approaches, quality >=
                0.5, 20 grasps, table fitted). An unknown name is sent, and the service
                answers 422 naming it.

        Returns:
            :class:`DetectResponse`, grasps best first, in the frame of ``points``; when
            there are none, :meth:`DetectResponse.why_empty` says which stage left nothing.

        Retried on connect errors and 503 (``POST /v1/grasps`` has no side effect, so a
        repeat is harmless). NaN or infinite values are sent as they are; the service
        answers 422 naming the field.

        Raises:
            ValueError: ``points`` or ``normals`` not ``(N, 3)`` (checked before sending).
            UnprocessableEntityError: the service refused the input (``field`` names it).
            APIStatusError: any other error status.
            APIConnectionError, APITimeoutError: no answer.
        """
        request, notes = self._detect_request(points, normals, wire_format, timeout, options)
        return self._detect_answer(self._send(request), notes)


class AsyncOrbitGraspClient(_BaseClient):
    """The asyncio form of :class:`OrbitGraspClient`: same arguments (``transport`` an
    :class:`httpx.AsyncBaseTransport`), same methods as coroutines, ``async with`` or
    :meth:`aclose`. Retries wait with ``retry_policy.async_sleep``."""

    _http_class = httpx.AsyncClient

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _attempt(self, request: httpx.Request) -> httpx.Response | Exception:
        try:
            return await self._http.send(request)
        except httpx.TransportError as e:
            return e

    async def _send(self, request: httpx.Request, policy: RetryPolicy | None = None) -> httpx.Response:
        policy = policy or self.retry_policy
        for retries_taken in itertools.count():
            outcome = await self._attempt(request)
            delay = policy.next_delay(retries_taken, outcome)
            if delay is None:
                return self._final(request, outcome)
            await policy.async_sleep(delay)
        raise AssertionError("unreachable")

    async def _get(self, path: str, policy: RetryPolicy | None = None) -> Any:
        return parse_json(await self._send(self._build("GET", path), policy))

    async def health(self) -> dict[str, Any]:
        """As :meth:`OrbitGraspClient.health`."""
        return await self._get("/healthz")

    async def ready(self) -> dict[str, Any]:
        """As :meth:`OrbitGraspClient.ready` (not retried)."""
        return await self._get("/readyz", _NO_RETRY)

    async def model_info(self) -> dict[str, Any]:
        """As :meth:`OrbitGraspClient.model_info`."""
        return await self._get("/v1/model")

    async def detect(
        self,
        points: Any,
        *,
        normals: Any = None,
        wire_format: WireFormat | None = None,
        timeout: Timeout = None,
        **options: Unpack[DetectOptions],
    ) -> DetectResponse:
        """As :meth:`OrbitGraspClient.detect`."""
        request, notes = self._detect_request(points, normals, wire_format, timeout, options)
        return self._detect_answer(await self._send(request), notes)
