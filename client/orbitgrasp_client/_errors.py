"""The client's exception hierarchy.

::

    APIError
    ├── APIStatusError                 the service answered 4xx/5xx (status_code, request_id, detail, field)
    │   ├── BadRequestError            400
    │   ├── AuthenticationError        401 (missing or wrong token)
    │   ├── NotFoundError              404
    │   ├── PayloadTooLargeError       413 (body over the service's max_body_bytes)
    │   ├── UnprocessableEntityError   422 (invalid input: ``field`` names it)
    │   └── InternalServerError        5xx
    │       └── ServiceUnavailableError  503 (queue full or model loading; retried)
    ├── APIConnectionError             no answer (retried when the connection failed)
    │   └── APITimeoutError            no answer within the timeout
    └── APIResponseValidationError     a 2xx answer that is not what the API documents

Every other status maps to :class:`APIStatusError` itself.
"""

from __future__ import annotations

__all__ = [
    "APIConnectionError",
    "APIError",
    "APIResponseValidationError",
    "APIStatusError",
    "APITimeoutError",
    "AuthenticationError",
    "BadRequestError",
    "InternalServerError",
    "NotFoundError",
    "PayloadTooLargeError",
    "ServiceUnavailableError",
    "UnprocessableEntityError",
    "status_error",
]


class APIError(Exception):
    """Base class of every error the client raises."""


class APIStatusError(APIError):
    """The service answered with a 4xx or 5xx status.

    Attributes:
        status_code: the HTTP status.
        request_id: the service's ``X-Request-ID`` (quote it when reporting a problem).
        detail: the readable message (the service's ``detail``, else the body's text).
        field: the offending request field or query parameter, when the service named one.
        retry_after: the ``Retry-After`` header in seconds, when present.
    """

    def __init__(
        self,
        message: str,
        *,
        status_code: int,
        request_id: str | None,
        field: str | None = None,
        retry_after: float | None = None,
    ) -> None:
        super().__init__(f"{status_code}: {message}")
        self.status_code = status_code
        self.request_id = request_id
        self.detail = message
        self.field = field
        self.retry_after = retry_after


class BadRequestError(APIStatusError):
    """400: the request could not be read."""


class AuthenticationError(APIStatusError):
    """401: the service needs a bearer token (``token=`` or ``$ORBITGRASP_TOKEN``)."""


class NotFoundError(APIStatusError):
    """404: no such route (check ``base_url``)."""


class PayloadTooLargeError(APIStatusError):
    """413: the body exceeds the service's ``max_body_bytes``."""


class UnprocessableEntityError(APIStatusError):
    """422: invalid input; ``field`` names it and ``detail`` the limit."""


class InternalServerError(APIStatusError):
    """5xx: the service failed."""


class ServiceUnavailableError(InternalServerError):
    """503: the service's queue is full, it is shutting down or its model is loading."""


_BY_STATUS: dict[int, type[APIStatusError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    404: NotFoundError,
    413: PayloadTooLargeError,
    422: UnprocessableEntityError,
    503: ServiceUnavailableError,
}


def status_error(status_code: int) -> type[APIStatusError]:
    """The exception class of an error status."""
    if status_code in _BY_STATUS:
        return _BY_STATUS[status_code]
    return InternalServerError if status_code >= 500 else APIStatusError


class APIConnectionError(APIError):
    """The service could not be reached, or the connection broke before an answer."""


class APITimeoutError(APIConnectionError):
    """The service did not answer within the timeout."""


class APIResponseValidationError(APIError):
    """A success status whose body does not match the API (e.g. a proxy's page)."""
