"""Liveness, readiness, the served model and the metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse, Response

from ..deps import MetricsDep, require_token
from ..metrics import CONTENT_TYPE_LATEST

router = APIRouter(tags=["operations"])
protected = APIRouter(tags=["operations"], dependencies=[Depends(require_token)])


@router.get("/healthz", summary="The process is alive")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    summary="The model is loaded and warm, and the predictor can serve",
    responses={503: {"description": "not ready: loading, shutting down, or the predictor has stopped or stalled"}},
)
def readyz(request: Request) -> Any:
    if not getattr(request.app.state, "ready", False):
        return JSONResponse({"status": "loading"}, status_code=503, headers={"Retry-After": "5"})
    problems = request.app.state.predictor.problems()
    if problems:
        return JSONResponse({"status": "unavailable", "problems": problems}, status_code=503,
                            headers={"Retry-After": "5"})
    return {"status": "ready"}


@protected.get("/v1/model", summary="Name, version, configuration and checksum of the served model")
def model_info(request: Request) -> Any:
    card = getattr(request.app.state, "model_card", None)
    if card is None:
        return JSONResponse({"detail": "the model is still loading"}, status_code=503, headers={"Retry-After": "5"})
    return card


@protected.get(
    "/metrics",
    summary="Prometheus metrics (text exposition format)",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}}}},
)
def metrics(metrics: MetricsDep) -> Response:
    return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)
