"""Errors the service answers with a status code, and their one JSON shape (:class:`ErrorResponse`)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from pydantic import ValidationError

__all__ = ["MAX_ERRORS", "DeadlineExceeded", "Overloaded", "ServiceError", "as_service_error", "validation_error"]

#: At most this many problems are listed in one error response.
MAX_ERRORS = 20


class ServiceError(Exception):
    """A request the service refuses: ``status`` (4xx/5xx), a message naming the field and the limit.

    Attributes:
        status: HTTP status code (the gRPC server maps it to a status code).
        detail: the message.
        field: the offending field or parameter, dotted (``None`` when not about one).
        errors: every problem, ``[{"field": ..., "message": ...}]``.
        headers: extra response headers (``Retry-After``, ``WWW-Authenticate``).
    """

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        field: str | None = None,
        errors: Sequence[Mapping[str, Any]] | None = None,
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.field = field
        self.errors = list(errors) if errors is not None else None
        self.headers = dict(headers or {})

    def body(self, request_id: str | None) -> dict[str, Any]:
        return {"detail": self.detail, "field": self.field, "errors": self.errors, "request_id": request_id}


class Overloaded(ServiceError):
    """The predictor's queue is full: 503 with ``Retry-After``."""

    def __init__(self, queue_size: int, retry_after_s: int) -> None:
        super().__init__(
            503,
            f"the service is at its limit of {queue_size} queued requests (queue_size); retry after {retry_after_s} s",
            headers={"Retry-After": str(retry_after_s)},
        )
        self.retry_after_s = retry_after_s


class DeadlineExceeded(ServiceError):
    """A request that did not finish within its deadline: 503 with ``Retry-After``.

    ``source`` names what set the deadline: the service's ``request_timeout_s`` or the
    caller's (the ``X-Request-Timeout`` header, the gRPC deadline).
    """

    def __init__(self, seconds: float, source: str, retry_after_s: int) -> None:
        super().__init__(
            503,
            f"the request did not finish within its deadline of {seconds:g} s ({source}); "
            "ask for less work (num_centers, orbit_samples) or allow more time",
            field=None if source == "request_timeout_s" else source,
            headers={"Retry-After": str(retry_after_s)},
        )
        self.seconds = seconds
        self.source = source


def _dotted(loc: Iterable[Any]) -> str:
    return ".".join(str(x) for x in loc)


def validation_error(
    exc: ValidationError, *, rename: Any = None, prefix: tuple[str, ...] = ()
) -> ServiceError:
    """A 422 from pydantic errors; ``rename(loc) -> name`` maps locations (query parameters).

    Each message names the field and, pydantic's wording, the limit ("Input should be
    less than or equal to 64"). At most :data:`MAX_ERRORS` are listed.
    """
    raw = exc.errors(include_url=False, include_input=False)
    items = []
    for e in raw[:MAX_ERRORS]:
        loc = tuple(prefix) + tuple(e.get("loc", ()))
        name = rename(loc) if rename is not None else _dotted(loc)
        if not name and e.get("type") == "json_invalid":
            name = "body"
        items.append({"field": name or None, "message": f"{name}: {e['msg']}" if name else e["msg"]})
    more = f" (and {len(raw) - MAX_ERRORS} more)" if len(raw) > MAX_ERRORS else ""
    detail = "; ".join(i["message"] for i in items[:3]) + (f"; ... {len(raw)} problems" if len(raw) > 3 else "") + more
    return ServiceError(422, detail or "invalid request", field=items[0]["field"] if items else None, errors=items)


def as_service_error(exc: BaseException) -> ServiceError | None:
    """The answer to an exception raised while serving: a ServiceError as it is, pydantic's
    validation errors and the model's input errors
    (:class:`~orbitgrasp.model.errors.OrbitGraspError`) as 422; ``None`` for anything
    else, a ``ValueError`` from deep in the model included: that is a bug, answered with
    a 500 and logged with its traceback."""
    from orbitgrasp.model.errors import OrbitGraspError

    if isinstance(exc, ServiceError):
        return exc
    if isinstance(exc, ValidationError):
        return validation_error(exc)
    if isinstance(exc, OrbitGraspError):
        return ServiceError(422, f"{exc.field}: {exc}", field=exc.field, errors=[{"field": exc.field, "message": str(exc)}])
    return None
