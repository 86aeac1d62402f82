"""The client's exception hierarchy.

``APIError`` > ``APIStatusError`` (the server answered with an error status) and
``APIConnectionError`` > ``APITimeoutError`` (no answer).
"""

from __future__ import annotations


class APIError(Exception):
    """Base class of every error the client raises."""


class APIStatusError(APIError):
    """The service answered with a 4xx or 5xx status."""

    def __init__(self, message: str, *, status_code: int, request_id: str | None) -> None:
        super().__init__(f"{status_code}: {message}")
        self.status_code = status_code
        self.request_id = request_id
        self.detail = message


class APIConnectionError(APIError):
    """The service could not be reached."""


class APITimeoutError(APIConnectionError):
    """The service did not answer in time."""
