"""``POST /v1/grasps`` (also ``POST /grasps``): a point cloud in, ranked grasps out."""

from __future__ import annotations

import asyncio
import math
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from .. import codec
from ..deps import PredictorDep, SettingsDep, require_token
from ..errors import ServiceError
from ..schemas import ErrorResponse, GraspOptions, GraspResponse

router = APIRouter(tags=["grasps"], dependencies=[Depends(require_token)])

DESCRIPTION = """
Detect grasps in one point cloud (z-up frame: robot base or world, metres).

**Request bodies** (`Content-Type`):

- `application/json`: a `GraspRequest` (points, optional normals, options).
- `application/octet-stream`: the cloud as raw **little-endian IEEE 754 float32**, row-major,
  no header: `N` rows of `x y z` (`columns=3`, default) or `x y z nx ny nz` (`columns=6`,
  normals given). `N = len(body) / (4 * columns)`. In numpy:
  `np.asarray(points, dtype='<f4').tobytes()`.
- `application/x-npy`: one `.npy` file (`np.save`) of a float32 or float64 array `(N, 3)` or
  `(N, 6)`. Nothing is unpickled: object arrays are refused.

With a binary body the options are **query parameters**: the JSON options flattened (scalars
as they are; vectors comma-separated, `camera_position=x,y,z`; boxes as `x0,y0,z0,x1,y1,z1`
for `workspace` and `target_box`; nested fields joined by `_`, e.g. `nms_translation`,
`gripper_max_opening`; `target_indices=1,2,3`). With a JSON body, query parameters are
refused.

**Response**: JSON (`GraspResponse`), grasps best first. Per-point arrays (`cloud_points`,
`coefficients`, `point_quality`, when asked for) are nested lists, or with
`array_format=base64` a `Float32Array`: `{"dtype": "<f4", "shape": [M, K], "data": base64}`,
decoded by `np.frombuffer(base64.b64decode(data), '<f4').reshape(shape)`; NaN marks points
without a prediction. The `Server-Timing` header repeats the stage times (milliseconds).

**Errors**: 4xx with `ErrorResponse`, whose `detail` names the field and the limit: 413 body
too large, 415 unsupported content type, 422 invalid input (shapes, NaN/inf, empty cloud, too
many points, unknown fields, nothing above the table), 401 missing token, 503 (with
`Retry-After`) when the queue is full, too many bodies are being received at once, the
request passed its deadline or the service is shutting down; 500 (with the request id) for
an internal error.

**Deadline**: a request runs for at most the service's `request_timeout_s`; the header
`X-Request-Timeout: <seconds>` asks for less. A client that disconnects abandons its
request (no further stage of it runs).
""".strip()


def _query_parameters() -> list[dict[str, Any]]:
    """OpenAPI query parameters of the binary bodies, from :data:`codec.QUERY_PARAMETERS`."""
    schema = GraspOptions.model_json_schema(ref_template="#/$defs/{model}")
    defs = schema.get("$defs", {})

    def field_schema(path: tuple[str, ...]) -> dict[str, Any]:
        node: dict[str, Any] = schema
        description = ""
        for part in path:
            props = node.get("properties", {})
            node = props[part]
            description = node.get("description", description)
            if "$ref" in node:
                node = defs[node["$ref"].rsplit("/", 1)[1]]
            elif "anyOf" in node:
                options = [o for o in node["anyOf"] if o.get("type") != "null"]
                if options and "$ref" in options[0]:
                    node = defs[options[0]["$ref"].rsplit("/", 1)[1]]
                elif options:
                    node = {**options[0], **{k: v for k, v in node.items() if k in ("description", "default")}}
        return {**node, "description": description}

    params = [
        {
            "name": "columns",
            "in": "query",
            "required": False,
            "description": "application/octet-stream: values per row, 3 (x y z) or 6 (x y z nx ny nz)",
            "schema": {"type": "integer", "enum": [3, 6], "default": 3},
        }
    ]
    for name, (path, kind) in codec.QUERY_PARAMETERS.items():
        node = field_schema(path)
        if kind == "scalar":
            s = {k: v for k, v in node.items() if k in ("type", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "enum", "default")}
            if node.get("const") is not None:
                s["enum"] = [node["const"]]
        else:
            number = r"-?[0-9.eE+-]+"
            count = {"vec3": 3, "box": 6}.get(kind)
            pattern = rf"^{number}(,{number}){{{count - 1}}}$" if count else r"^[0-9]+(,[0-9]+)*$"
            s = {"type": "string", "pattern": pattern}
        description = node.get("description", "")
        if kind == "box":
            description += " (x0,y0,z0,x1,y1,z1)"
        params.append({"name": name, "in": "query", "required": False, "description": description, "schema": s})
    return params


OPENAPI_EXTRA = {
    "parameters": _query_parameters(),
    "requestBody": {
        "required": True,
        "content": {
            codec.JSON_TYPE: {"schema": {"$ref": "#/components/schemas/GraspRequest"}},
            codec.OCTET_TYPE: {"schema": {"type": "string", "format": "binary"}},
            codec.NPY_TYPE: {"schema": {"type": "string", "format": "binary"}},
        },
    },
}

RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorResponse, "description": text}
    for status, text in (
        (400, "unreadable request"),
        (401, "missing or wrong bearer token"),
        (408, "body not received in time"),
        (413, "body too large"),
        (415, "unsupported content type"),
        (422, "invalid input (the field and the limit are named)"),
        (500, "internal error (the request id is in the log)"),
        (503, "queue full, body budget full, deadline passed, shutting down or model loading (Retry-After)"),
    )
}


#: Request header with the caller's deadline in seconds (it can only shorten ``request_timeout_s``).
TIMEOUT_HEADER = "x-request-timeout"


def request_timeout(request: Request) -> float | None:
    """The caller's deadline from ``X-Request-Timeout`` (seconds, > 0); 422 when unreadable."""
    value = request.headers.get(TIMEOUT_HEADER)
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not (seconds > 0 and math.isfinite(seconds)):
        raise ServiceError(
            422, f"x-request-timeout: must be a number of seconds > 0, got {value!r}", field="x-request-timeout"
        )
    return seconds


async def _until_disconnected(request: Request) -> None:
    """Returns when the client closes the connection (the body has been read already)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return


async def detect_grasps(request: Request, predictor: PredictorDep, settings: SettingsDep) -> Response:
    """Grasps for one cloud; bodies, query options and the answer as in :data:`DESCRIPTION`
    (the operation's OpenAPI text) and :mod:`orbitgrasp.service.codec`.

    The body is read under the body budget, checked cheaply, then parsed on a worker
    thread as the first stage of the admitted request. A client that disconnects
    abandons its request: the predictor stops it at the next stage.
    """
    timeout_s = request_timeout(request)
    raw = await codec.read_request(
        request,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
        budget=request.app.state.body_budget,
    )
    try:
        codec.precheck(raw, settings.max_points)
        work = asyncio.ensure_future(
            predictor.detect_request(
                lambda: codec.parse_request(raw, settings.max_points),
                timeout_s=timeout_s,
                timeout_source="x-request-timeout",
            )
        )
        gone = asyncio.ensure_future(_until_disconnected(request))
        try:
            await asyncio.wait({work, gone}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            gone.cancel()
            if not work.done():  # the client went away (or this handler was cancelled)
                work.cancel()
                predictor.metrics.rejected.labels("client_gone").inc()
        if not work.done() or work.cancelled():
            raise ServiceError(499, "the client closed the connection before the answer")
        outcome = work.result()
    finally:
        raw.release()
    return codec.http_response(outcome, predictor.card, request.scope["state"]["request_id"])


for _path, _operation in (("/v1/grasps", "detect_grasps"), ("/grasps", "detect_grasps_unversioned")):
    router.add_api_route(
        _path,
        detect_grasps,
        methods=["POST"],
        response_model=GraspResponse,
        summary="Detect grasps in a point cloud" + ("" if _path.startswith("/v1") else " (same as /v1/grasps)"),
        description=DESCRIPTION,
        operation_id=_operation,
        responses=RESPONSES,
        openapi_extra=OPENAPI_EXTRA,
    )
