"""Liveness, readiness and the served model."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

router = APIRouter(tags=["operations"])


@router.get("/healthz", summary="The process is alive")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", summary="The model is loaded and warm", responses={503: {"description": "not ready"}})
def readyz(request: Request) -> Any:
    if not getattr(request.app.state, "ready", False):
        return JSONResponse({"status": "loading"}, status_code=503)
    return {"status": "ready"}


@router.get("/v1/model", summary="Name, version, configuration and checksum of the served model")
def model_info(request: Request) -> dict[str, Any]:
    return request.app.state.model_card
