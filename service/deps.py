"""Dependencies of the routes, as ``Annotated`` aliases."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ServiceError
from .metrics import Metrics
from .predictor import Predictor
from .settings import Settings

__all__ = ["MetricsDep", "PredictorDep", "SettingsDep", "require_token"]

_bearer = HTTPBearer(auto_error=False, description="needed when the service has a token (ORBITGRASP_TOKEN)")


def _settings(request: Request) -> Settings:
    return request.app.state.settings


def _metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def _predictor(request: Request) -> Predictor:
    predictor = getattr(request.app.state, "predictor", None)
    if predictor is None or not getattr(request.app.state, "ready", False):
        raise ServiceError(503, "the model is still loading", headers={"Retry-After": "5"})
    return predictor


SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]
PredictorDep = Annotated[Predictor, Depends(_predictor)]


def token_matches(expected: str, authorization: str | None) -> bool:
    """Whether an ``Authorization`` header value carries ``Bearer <expected>`` (constant time)."""
    scheme, _, value = (authorization or "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), expected.encode())


def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """401 unless the service has no token or the request carries it as a bearer token."""
    if settings.token is None:
        return
    expected = settings.token.get_secret_value()
    given = None if credentials is None else f"{credentials.scheme} {credentials.credentials}"
    if not token_matches(expected, given):
        raise ServiceError(
            401, "authorization: a valid bearer token is required", field="authorization",
            headers={"WWW-Authenticate": "Bearer"},
        )
