"""Scale-out on Ray Serve: the same predictor in Ray replicas (the ``ray`` extra).

Each replica loads the model once and runs its own :class:`~orbitgrasp.service.predictor.Predictor`
(batcher included), so a replica answers exactly as ``orbitgrasp serve`` does; Ray Serve
spreads requests over the replicas and scales their number. The HTTP routes are those of
the service: ``POST /v1/grasps`` (and ``/grasps``) with the same bodies, options and
answers (:mod:`orbitgrasp.service.codec`), ``GET /healthz``, ``/readyz``, ``/v1/model``.
Other Ray code can call :meth:`GraspDeployment.detect` through a deployment handle.

Run it::

    serve run orbitgrasp.service.ray_serve:app              # a local Ray, 1 replica
    python -c "from ray import serve; from orbitgrasp.service.ray_serve import build; \\
        serve.run(build({'device': 'cuda'}, num_replicas=4, num_gpus=1))"

``build(settings)`` takes the :class:`~orbitgrasp.service.settings.Settings` fields
(``ORBITGRASP_*`` in each replica's environment apply too). Host, port, gRPC and CORS
are Ray Serve's business and are ignored here.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

try:
    from ray import serve
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError("Ray Serve is not installed: pip install 'orbitgrasp[ray]'") from exc

from starlette.requests import Request
from starlette.responses import JSONResponse, Response

from . import codec
from .core import DetectCall, response_payload
from .deps import token_matches
from .errors import ServiceError, as_service_error
from .logs import new_request_id, valid_request_id
from .schemas import GraspOptions
from .settings import Settings

__all__ = ["GraspDeployment", "app", "build"]

log = logging.getLogger("orbitgrasp.service.ray_serve")


class GraspDeployment:
    """One Ray Serve replica: a model, a predictor, the service's HTTP routes."""

    def __init__(self, settings: dict[str, Any] | None = None) -> None:
        from orbitgrasp.model.default import load_detector

        from .metrics import Metrics
        from .predictor import Predictor

        self.settings = Settings(**(settings or {}))
        s = self.settings
        detector, card = load_detector(s.model_path, model=s.model, device=s.device, precision=s.precision)
        self.card = {**card, "device": s.device}
        self.predictor = Predictor.from_settings(detector, self.card, s, metrics=Metrics())
        self.card = self.predictor.card
        self.body_budget = codec.BodyBudget(s.max_inflight_body_bytes, s.retry_after_s)
        if s.warm_up:
            self.predictor.warm_up()

    async def detect(self, points: Any, normals: Any = None, **options: Any) -> dict[str, Any]:
        """Grasps for ``points`` ``(N, 3)`` with the JSON API's options; the JSON answer as a dict."""
        pts = np.asarray(points, dtype=np.float32)
        codec.check_point_count(pts.shape[0] if pts.ndim else 0, self.settings.max_points)
        opts = GraspOptions.model_validate(options)
        call = DetectCall(pts, None if normals is None else np.asarray(normals, dtype=np.float32), opts)
        outcome = await self.predictor.detect(call)
        return response_payload(outcome, opts, self.card, new_request_id())

    async def __call__(self, request: Request) -> Response:
        rid = valid_request_id(request.headers.get("x-request-id")) or _serve_request_id() or new_request_id()
        request.scope.setdefault("state", {})["request_id"] = rid
        try:
            response = await self._route(request, rid)
        except Exception as exc:
            err = as_service_error(exc)
            if err is None:
                log.error("internal error: %r", exc, exc_info=exc)
                err = ServiceError(500, f"internal error (request id {rid}); the traceback is in the service's log")
            response = JSONResponse(err.body(rid), status_code=err.status, headers=err.headers)
        return response  # Ray Serve's proxy adds the X-Request-ID header

    async def _route(self, request: Request, rid: str) -> Response:
        path, method = request.url.path.rstrip("/") or "/", request.method
        if path == "/healthz" and method == "GET":
            return JSONResponse({"status": "ok"})
        if path == "/readyz" and method == "GET":
            problems = self.predictor.problems()
            if problems:
                return JSONResponse({"status": "unavailable", "problems": problems}, status_code=503,
                                    headers={"Retry-After": "5"})
            return JSONResponse({"status": "ready"})
        if path in ("/v1/model", "/v1/grasps", "/grasps") and self.settings.token is not None:
            if not token_matches(self.settings.token.get_secret_value(), request.headers.get("authorization")):
                raise ServiceError(401, "authorization: a valid bearer token is required", field="authorization",
                                   headers={"WWW-Authenticate": "Bearer"})
        if path == "/v1/model" and method == "GET":
            return JSONResponse(self.card)
        if path in ("/v1/grasps", "/grasps") and method == "POST":
            s = self.settings
            raw = await codec.read_request(
                request, max_body_bytes=s.max_body_bytes, body_timeout_s=s.body_timeout_s, budget=self.body_budget
            )
            try:
                codec.precheck(raw, s.max_points)
                outcome = await self.predictor.detect_request(lambda: codec.parse_request(raw, s.max_points))
            finally:
                raw.release()
            return codec.http_response(outcome, self.card, rid)
        raise ServiceError(404, f"{method} {path}: no such route")


def _serve_request_id() -> str | None:
    """The id Ray Serve's proxy gave this request (it echoes it as X-Request-ID)."""
    try:
        from ray.serve.context import _get_serve_request_context

        return valid_request_id(_get_serve_request_context().request_id or None)
    except (ImportError, AttributeError):
        return None


def build(
    settings: dict[str, Any] | None = None,
    *,
    num_replicas: int | str = 1,
    num_cpus: float = 1.0,
    num_gpus: float = 0.0,
    max_ongoing_requests: int = 32,
) -> Any:
    """The Ray Serve application: ``serve.run(build(...))``.

    ``num_replicas="auto"`` lets Ray Serve scale by load; each replica reserves
    ``num_cpus`` and ``num_gpus`` (set ``{"device": "cuda"}`` in ``settings`` with GPUs).
    """
    deployment = serve.deployment(
        GraspDeployment,
        name="orbitgrasp",
        num_replicas=num_replicas,
        ray_actor_options={"num_cpus": num_cpus, "num_gpus": num_gpus},
        max_ongoing_requests=max_ongoing_requests,
    )
    return deployment.bind(settings)


#: ``serve run orbitgrasp.service.ray_serve:app``: one CPU replica with the default settings.
app = build
