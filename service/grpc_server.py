"""gRPC beside HTTP: ``orbitgrasp.v1.GraspService`` (``proto/orbitgrasp/v1/grasps.proto``).

The servicer turns a ``DetectRequest`` into the same options as the HTTP API (validated
by the same :class:`~orbitgrasp.service.schemas.GraspOptions`), calls the same
:class:`~orbitgrasp.service.predictor.Predictor` and builds its answer from the same
:func:`~orbitgrasp.service.core.response_payload`. It runs on the event loop of the
HTTP server (``grpc.aio``), started and stopped by the application's lifespan.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from typing import Any

import grpc
import numpy as np
from pydantic import ValidationError

from . import codec
from ._proto import grasps_pb2, grasps_pb2_grpc
from .core import DetectCall, response_payload
from .deps import token_matches
from .errors import DeadlineExceeded, ServiceError, as_service_error, validation_error
from .logs import new_request_id, request_id_var, valid_request_id
from .metrics import Metrics
from .predictor import Predictor
from .schemas import GraspOptions
from .settings import Settings

__all__ = ["GraspServicer", "options_from_proto", "start_grpc_server"]

log = logging.getLogger("orbitgrasp.service.grpc")

_STATUS = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    408: grpc.StatusCode.DEADLINE_EXCEEDED,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    499: grpc.StatusCode.CANCELLED,
    500: grpc.StatusCode.INTERNAL,
    503: grpc.StatusCode.UNAVAILABLE,
}


def _vec(v: Any) -> list[float]:
    return [v.x, v.y, v.z]


def _box(b: Any) -> dict[str, list[float]]:
    return {"lower": _vec(b.lower), "upper": _vec(b.upper)}


def options_from_proto(req: Any) -> GraspOptions:
    """The :class:`GraspOptions` of a ``DetectRequest`` (unset optional fields: the defaults)."""
    tree: dict[str, Any] = {}
    for name in ("num_centers", "orbit_samples", "min_quality", "top_k", "max_approach_angle_deg",
                 "table_height", "table_collision", "collision_check", "approach_clearance"):
        if req.HasField(name):
            tree[name] = getattr(req, name)
    if req.HasField("camera_position"):
        tree["camera_position"] = _vec(req.camera_position)
    if req.HasField("workspace"):
        tree["workspace"] = _box(req.workspace)
    if req.HasField("nms"):
        tree["nms"] = {k: getattr(req.nms, k) for k in ("translation", "rotation_deg") if req.nms.HasField(k)}
    if req.HasField("target"):
        kind = req.target.WhichOneof("kind")
        if kind == "box":
            tree["target"] = {"box": _box(req.target.box)}
        elif kind == "indices":
            tree["target"] = {"indices": list(req.target.indices.values)}
        else:
            tree["target"] = {}
    if req.HasField("gripper"):
        g, out = req.gripper, {}
        for k in ("preset", "max_opening", "finger_depth", "contact_clearance", "tip_ahead_of_tcp",
                  "tcp_to_hand_origin"):
            if g.HasField(k):
                out[k] = getattr(g, k)
        for k in ("finger_box", "palm_size"):
            if len(getattr(g, k)):
                out[k] = list(getattr(g, k))
        tree["gripper"] = out
    tree["return_coefficients"] = req.return_coefficients
    tree["return_point_quality"] = req.return_point_quality
    try:
        return GraspOptions.model_validate(tree)
    except ValidationError as exc:
        raise validation_error(exc) from None


def cloud_from_proto(cloud: Any, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points, normals or None)`` from the request's ``Float32Array`` ((N, 3) or (N, 6))."""
    shape = tuple(cloud.shape)
    if len(shape) != 2 or shape[1] not in (3, 6):
        raise ServiceError(422, f"cloud.shape: must be (N, 3) or (N, 6), got {shape}", field="cloud.shape")
    codec.check_point_count(shape[0], max_points)
    if len(cloud.data) != 4 * shape[0] * shape[1]:
        raise ServiceError(
            422,
            f"cloud.data: {len(cloud.data)} bytes, the shape {shape} needs {4 * shape[0] * shape[1]}",
            field="cloud.data",
        )
    return codec.parse_float32_body(cloud.data, shape[1])


def _array(values: np.ndarray) -> Any:
    arr = np.ascontiguousarray(values, dtype="<f4")
    return grasps_pb2.Float32Array(shape=list(arr.shape), data=arr.tobytes())


class GraspServicer(grasps_pb2_grpc.GraspServiceServicer):
    """``Detect`` and ``GetModel`` on the shared predictor."""

    def __init__(self, predictor: Predictor, settings: Settings, metrics: Metrics) -> None:
        self.predictor = predictor
        self.settings = settings
        self.metrics = metrics

    async def _guard(self, context: Any, route: str, work: Any) -> Any:
        """Auth, request id, metrics and error mapping around ``work()``."""
        metadata = dict(context.invocation_metadata() or ())
        rid = valid_request_id(metadata.get("x-request-id")) or new_request_id()
        token = request_id_var.set(rid)
        start = time.perf_counter()
        code = grpc.StatusCode.OK
        self.metrics.in_flight.labels("grpc").inc()
        try:
            await context.send_initial_metadata((("x-request-id", rid),))
            if self.settings.token is not None and not token_matches(
                self.settings.token.get_secret_value(), metadata.get("authorization")
            ):
                raise ServiceError(401, "authorization: a valid bearer token is required", field="authorization")
            return await work(rid, start)
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED  # the caller went away or its deadline passed
            raise
        except Exception as exc:
            if isinstance(exc, grpc.aio.AbortError):
                raise
            err = as_service_error(exc)
            if err is None:  # a bug, never the caller's fault
                log.error("internal error in %s: %r", route, exc, exc_info=exc)
                err = ServiceError(500, f"internal error (request id {rid}); the traceback is in the service's log")
            code = _STATUS.get(err.status, grpc.StatusCode.INTERNAL if err.status >= 500 else grpc.StatusCode.INVALID_ARGUMENT)
            if isinstance(err, DeadlineExceeded):
                code = grpc.StatusCode.DEADLINE_EXCEEDED
            if "Retry-After" in err.headers:
                context.set_trailing_metadata((("retry-after", err.headers["Retry-After"]),))
            await context.abort(code, err.detail)
        finally:
            seconds = time.perf_counter() - start
            self.metrics.in_flight.labels("grpc").dec()
            self.metrics.requests.labels("grpc", route, code.name).inc()
            self.metrics.latency.labels("grpc", route).observe(seconds)
            log.info("grpc %s %s", route, code.name, extra={"path": route, "status": code.name,
                                                            "duration_ms": round(seconds * 1000.0, 3)})
            request_id_var.reset(token)

    async def Detect(self, request: Any, context: Any) -> Any:
        async def work(rid: str, start: float) -> Any:
            def parse() -> DetectCall:
                options = options_from_proto(request)
                points, normals = cloud_from_proto(request.cloud, self.settings.max_points)
                return DetectCall(points, normals, options, received=start, parse_seconds=time.perf_counter() - start)

            remaining = context.time_remaining()
            outcome = await self.predictor.detect_request(parse, timeout_s=remaining, timeout_source="grpc deadline")
            call = outcome.call
            options = call.options
            outcome.timing = {"parse": call.parse_seconds, "total": time.perf_counter() - start}
            lean = options.model_copy(update={"return_coefficients": False, "return_point_quality": False})
            body = response_payload(outcome, lean, self.predictor.card, rid)
            det = outcome.detection
            reply = grasps_pb2.DetectResponse(
                grasps=[
                    grasps_pb2.Grasp(
                        pose=[v for row in g["pose"] for v in row],
                        position=grasps_pb2.Vec3(x=g["position"][0], y=g["position"][1], z=g["position"][2]),
                        quaternion_xyzw=g["quaternion_xyzw"],
                        width=g["width"],
                        quality=g["quality"],
                        contact=grasps_pb2.Vec3(x=g["contact"][0], y=g["contact"][1], z=g["contact"][2]),
                        normal=grasps_pb2.Vec3(x=g["normal"][0], y=g["normal"][1], z=g["normal"][2]),
                        **({} if g["object_width"] is None else {"object_width": g["object_width"]}),
                    )
                    for g in body["grasps"]
                ],
                table=grasps_pb2.Table(**body["table"]),
                funnel=grasps_pb2.Funnel(**body["funnel"]),
                timing=grasps_pb2.Timing(**body["timing"]),
                server_timing=grasps_pb2.ServerTiming(**body["server_timing"]),
                model=grasps_pb2.ModelRef(**body["model"]),
                request_id=rid,
            )
            if options.return_coefficients or options.return_point_quality:
                reply.cloud_points.CopyFrom(_array(det.points))
            if options.return_coefficients and det.coefficients is not None:
                reply.coefficients.CopyFrom(_array(det.coefficients))
            if options.return_point_quality:
                reply.point_quality.CopyFrom(_array(det.point_quality))
            return reply

        return await self._guard(context, "/orbitgrasp.v1.GraspService/Detect", work)

    async def GetModel(self, request: Any, context: Any) -> Any:
        async def work(rid: str, start: float) -> Any:
            card = self.predictor.card
            return grasps_pb2.ModelInfo(
                name=str(card["name"]), version=str(card["version"]), trained=bool(card["trained"]),
                card_json=json.dumps(card, default=str),
            )

        return await self._guard(context, "/orbitgrasp.v1.GraspService/GetModel", work)


async def start_grpc_server(predictor: Predictor, settings: Settings, metrics: Metrics) -> Any:
    """A started ``grpc.aio`` server on ``settings.host:settings.grpc_port`` (the caller stops it)."""
    limit = settings.max_body_bytes
    server = grpc.aio.server(
        options=[("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", max(limit, 64 << 20))]
    )
    grasps_pb2_grpc.add_GraspServiceServicer_to_server(GraspServicer(predictor, settings, metrics), server)
    address = f"{settings.host}:{settings.grpc_port}"
    port = server.add_insecure_port(address)
    if port == 0:
        raise RuntimeError(f"gRPC could not bind {address}")
    await server.start()
    log.info("gRPC serving on %s:%d", settings.host, port)
    return server
