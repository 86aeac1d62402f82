"""Wire formats of ``POST /v1/grasps``: JSON, raw float32 and ``.npy`` bodies; base64 float32 arrays.

Request bodies (``Content-Type``):

- ``application/json``: :class:`~orbitgrasp.service.schemas.GraspRequest`.
- ``application/octet-stream``: the cloud as raw **little-endian IEEE 754 float32**,
  row-major, ``N`` rows of ``columns`` values: ``x y z`` (``columns=3``, the default) or
  ``x y z nx ny nz`` (``columns=6``, with normals). No header: ``N = len(body) / (4 *
  columns)``. Options are query parameters (:data:`QUERY_PARAMETERS`).
- ``application/x-npy``: one ``.npy`` file (format 1.0-3.0) holding a float32 or float64
  array of shape ``(N, 3)`` or ``(N, 6)``, either byte order, C or Fortran order. Object
  dtypes are refused and nothing is unpickled (``np.load(..., allow_pickle=False)``,
  after the header has been checked against the body's length). Options as above.

Query parameters (binary bodies only) are the JSON options flattened: scalars as they
are (``num_centers=4``, ``collision_check=true``), vectors comma-separated
(``camera_position=0.5,0.1,0.6``; ``workspace`` and ``target_box`` take
``x0,y0,z0,x1,y1,z1``), nested fields joined by ``_`` (``nms_translation``,
``gripper_max_opening``), ``target_indices=3,4,5``.

Response arrays with ``array_format=base64``: :class:`~orbitgrasp.service.schemas.Float32Array`.
"""

from __future__ import annotations

import asyncio
import io
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
from pydantic import ValidationError
from starlette.requests import ClientDisconnect, Request
from starlette.responses import Response

from .core import DetectCall, Outcome, decode_float32, encode_float32, response_payload
from .errors import ServiceError, validation_error
from .schemas import GraspOptions, GraspRequest

__all__ = [
    "BINARY_TYPES",
    "NPY_TYPE",
    "OCTET_TYPE",
    "QUERY_PARAMETERS",
    "BodyBudget",
    "RawRequest",
    "decode_float32",
    "encode_float32",
    "http_response",
    "json_point_bound",
    "options_from_query",
    "parse_float32_body",
    "parse_json_request",
    "parse_npy_body",
    "parse_request",
    "precheck",
    "read_body",
    "read_request",
]

JSON_TYPE = "application/json"
OCTET_TYPE = "application/octet-stream"
NPY_TYPE = "application/x-npy"
BINARY_TYPES = (OCTET_TYPE, NPY_TYPE)

#: Query parameter -> (path in GraspOptions, how its value is read).
#: Kinds: "scalar"; "vec3"; "box" (6 numbers: lower then upper); "list" (comma-separated).
QUERY_PARAMETERS: dict[str, tuple[tuple[str, ...], str]] = {
    "camera_position": (("camera_position",), "vec3"),
    "workspace": (("workspace",), "box"),
    "num_centers": (("num_centers",), "scalar"),
    "orbit_samples": (("orbit_samples",), "scalar"),
    "min_quality": (("min_quality",), "scalar"),
    "top_k": (("top_k",), "scalar"),
    "nms_translation": (("nms", "translation"), "scalar"),
    "nms_rotation_deg": (("nms", "rotation_deg"), "scalar"),
    "max_approach_angle_deg": (("max_approach_angle_deg",), "scalar"),
    "table_height": (("table_height",), "scalar"),
    "table_collision": (("table_collision",), "scalar"),
    "collision_check": (("collision_check",), "scalar"),
    "approach_clearance": (("approach_clearance",), "scalar"),
    "target_box": (("target", "box"), "box"),
    "target_indices": (("target", "indices"), "list"),
    "gripper_preset": (("gripper", "preset"), "scalar"),
    "gripper_max_opening": (("gripper", "max_opening"), "scalar"),
    "gripper_finger_depth": (("gripper", "finger_depth"), "scalar"),
    "gripper_contact_clearance": (("gripper", "contact_clearance"), "scalar"),
    "gripper_finger_box": (("gripper", "finger_box"), "vec3"),
    "gripper_tip_ahead_of_tcp": (("gripper", "tip_ahead_of_tcp"), "scalar"),
    "gripper_tcp_to_hand_origin": (("gripper", "tcp_to_hand_origin"), "scalar"),
    "gripper_palm_size": (("gripper", "palm_size"), "vec3"),
    "return_coefficients": (("return_coefficients",), "scalar"),
    "return_point_quality": (("return_point_quality",), "scalar"),
    "array_format": (("array_format",), "scalar"),
}
#: Query parameters of the binary bodies that are not options.
BODY_PARAMETERS = ("columns",)


# --------------------------------------------------------------------------- body


class BodyBudget:
    """Bytes of request bodies held at once (being received or parsed), bounded by ``limit``.

    Each HTTP request reserves its body's bytes as they arrive (all of a declared
    ``Content-Length`` at once) and gives them back when it is answered; a body that
    would take the total past ``limit`` gets a 503 with ``Retry-After`` before more of
    it is read.
    """

    def __init__(self, limit: int, retry_after_s: int = 1) -> None:
        self.limit = int(limit)
        self.retry_after_s = retry_after_s
        self._held = 0
        self._lock = threading.Lock()

    @property
    def held(self) -> int:
        return self._held

    def reserve(self, n: int) -> None:
        with self._lock:
            if self._held + n > self.limit:
                raise ServiceError(
                    503,
                    f"the service is receiving {self._held} bytes of request bodies; {n} more would pass its "
                    f"limit of {self.limit} bytes (max_inflight_body_bytes); retry after {self.retry_after_s} s",
                    headers={"Retry-After": str(self.retry_after_s)},
                )
            self._held += n

    def release(self, n: int) -> None:
        with self._lock:
            self._held -= n


@dataclass
class RawRequest:
    """An HTTP request's body and what is needed to parse it, read but not yet decoded.

    ``reserved`` bytes of a :class:`BodyBudget` are held until :meth:`release`.
    """

    body: bytearray
    media: str
    query: list[tuple[str, str]]
    received: float
    budget: BodyBudget | None = None
    reserved: int = 0

    def release(self) -> None:
        if self.budget is not None and self.reserved:
            self.budget.release(self.reserved)
            self.reserved = 0


async def read_body(
    request: Request, *, max_bytes: int, timeout_s: float, budget: BodyBudget | None = None
) -> tuple[bytearray, int]:
    """``(body, bytes reserved in budget)``: the whole body, refusing more than ``max_bytes``
    (413), a body slower than ``timeout_s`` (408) or one the budget cannot hold (503).

    With a ``Content-Length`` the body is received into one buffer of that size (no
    copies); the caller releases the reservation (also when this raises, it is released here).
    """
    declared = request.headers.get("content-length")
    size: int | None = None
    if declared is not None:
        try:
            size = int(declared)
        except ValueError:
            raise ServiceError(400, "content-length is not an integer", field="content-length") from None
        if size < 0:
            raise ServiceError(400, "content-length is negative", field="content-length")
        if size > max_bytes:
            raise ServiceError(
                413, f"body of {size} bytes exceeds the limit of {max_bytes} bytes (max_body_bytes)", field="body"
            )
    reserved = 0

    def reserve(n: int) -> None:
        nonlocal reserved
        if budget is not None and n > 0:
            budget.reserve(n)
            reserved += n

    buffer = bytearray(size) if size is not None else bytearray()
    total = 0

    async def _collect() -> None:
        nonlocal total
        async for chunk in request.stream():
            if not chunk:
                continue
            end = total + len(chunk)
            if end > max_bytes or (size is not None and end > size):
                limit = max_bytes if size is None or end > max_bytes else size
                raise ServiceError(
                    413, f"body exceeds the limit of {limit} bytes "
                    f"({'max_body_bytes' if limit == max_bytes else 'content-length'})", field="body"
                )
            if size is None:
                reserve(len(chunk))
                buffer.extend(chunk)
            else:
                buffer[total:end] = chunk
            total = end

    try:
        if size is not None:
            reserve(size)
        await asyncio.wait_for(_collect(), timeout_s)
    except BaseException as exc:
        if budget is not None and reserved:
            budget.release(reserved)
        if isinstance(exc, asyncio.TimeoutError):
            raise ServiceError(408, f"body not received within {timeout_s:g} s (body_timeout_s)", field="body") from None
        if isinstance(exc, ClientDisconnect):
            raise ServiceError(400, "client disconnected while sending the body", field="body") from None
        raise
    if size is not None and total != size:
        if budget is not None and reserved:
            budget.release(reserved)
        raise ServiceError(400, f"body ended after {total} of {size} bytes (content-length)", field="body")
    return buffer, reserved


#: Arrays a JSON request may hold besides its points and normals (the outer arrays,
#: camera position, boxes, gripper sizes, target indices), with room to spare.
_OTHER_JSON_ARRAYS = 16


def json_point_bound(body: bytes | bytearray, max_points: int) -> None:
    """Refuse (422) a JSON body that holds too many arrays to fit ``max_points`` points.

    Every point and every normal is one JSON array, so a body with more than
    ``2 * max_points`` arrays and a few more holds more than ``max_points`` points (the
    normals must match the points). Counting ``[`` is one pass in C: a 32 MiB body of
    4M points is refused in milliseconds, before it is parsed.
    """
    arrays = body.count(b"[")
    if arrays > 2 * max_points + _OTHER_JSON_ARRAYS:
        raise ServiceError(
            422,
            f"points: more than the limit of {max_points} points (max_points): the JSON body holds {arrays} arrays",
            field="points",
        )


def parse_json_request(body: bytes | bytearray) -> tuple[np.ndarray, np.ndarray | None, GraspOptions]:
    """``(points (N, 3) float32, normals or None, options)`` from a JSON body (422 on any problem).

    Strict: numbers must be JSON numbers (``"0.1"`` and ``true`` are refused).
    """
    try:
        req = GraspRequest.model_validate_json(body, strict=True)  # numbers must be JSON numbers
    except ValidationError as exc:
        raise validation_error(exc) from None
    points = np.asarray(req.points, dtype=np.float64).reshape(-1, 3)
    normals = None if req.normals is None else np.asarray(req.normals, dtype=np.float64).reshape(-1, 3)
    options = GraspOptions.model_construct(
        _fields_set=req.model_fields_set - {"points", "normals"},
        **{name: getattr(req, name) for name in GraspOptions.model_fields},
    )
    return _float32(points, "points"), None if normals is None else _float32(normals, "normals"), options


def _float32(values: np.ndarray, field: str) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        out = values.astype(np.float32)
    if not np.isfinite(out).all():
        raise ServiceError(422, f"{field}: values beyond the float32 range (|x| > 3.4e38)", field=field)
    return out


def _split_columns(data: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    if data.ndim != 2 or data.shape[1] not in (3, 6):
        raise ServiceError(422, f"body: {what} must have shape (N, 3) or (N, 6), got {data.shape}", field="body")
    if data.shape[0] == 0:
        raise ServiceError(422, "points: the cloud is empty (0 points)", field="points")
    points = np.ascontiguousarray(data[:, :3], dtype=np.float32)
    normals = np.ascontiguousarray(data[:, 3:], dtype=np.float32) if data.shape[1] == 6 else None
    return points, normals


def parse_float32_body(body: bytes | bytearray, columns: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Raw little-endian float32 rows of ``columns`` (3 or 6) values: ``(points, normals or None)``."""
    if columns not in (3, 6):
        raise ServiceError(422, f"columns: must be 3 or 6, got {columns}", field="columns")
    row = 4 * columns
    if len(body) == 0:
        raise ServiceError(422, "points: the body is empty (0 points)", field="points")
    if len(body) % row:
        raise ServiceError(
            422,
            f"body: {len(body)} bytes is not a whole number of rows of {columns} float32 ({row} bytes)",
            field="body",
        )
    data = np.frombuffer(body, dtype="<f4").reshape(-1, columns)
    return _split_columns(data, "the float32 rows")


#: Bytes of a ``.npy`` file read for its header (the format keeps headers far shorter).
_NPY_HEADER_MAX = 1 << 16


def npy_header(body: bytes | bytearray) -> tuple[tuple[int, ...], np.dtype, bool, int]:
    """``(shape, dtype, fortran_order, data offset)`` of a ``.npy`` body, checked against
    its length (no data read, no copy of the body)."""
    stream = io.BytesIO(bytes(body[:_NPY_HEADER_MAX]))
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:  # a malformed header: numpy raises ValueError, SyntaxError, EOFError...
        raise ServiceError(422, f"body: not a valid .npy file: {exc}", field="body") from None
    if dtype.hasobject or dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise ServiceError(422, f"body: the .npy array must be float32 or float64, got {dtype}", field="body")
    offset = stream.tell()
    count = int(np.prod(shape, dtype=np.int64)) if len(shape) else 1
    if len(body) - offset != count * dtype.itemsize:
        raise ServiceError(
            422,
            f"body: the .npy header declares {shape} {dtype} ({count * dtype.itemsize} bytes), "
            f"the body holds {len(body) - offset} bytes of data",
            field="body",
        )
    return tuple(int(s) for s in shape), dtype, bool(fortran), offset


def npy_shape(body: bytes | bytearray) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype from a ``.npy`` header, checked against the body's length (no data read)."""
    shape, dtype, _fortran, _offset = npy_header(body)
    return shape, dtype


def parse_npy_body(body: bytes | bytearray, max_points: int) -> tuple[np.ndarray, np.ndarray | None]:
    """A ``.npy`` body: ``(points, normals or None)``; nothing is unpickled (the array is
    read straight from the body's buffer after its header has been checked)."""
    shape, dtype, fortran, offset = npy_header(body)
    if len(shape) != 2 or shape[1] not in (3, 6):
        raise ServiceError(422, f"body: the .npy array must have shape (N, 3) or (N, 6), got {shape}", field="body")
    check_point_count(shape[0], max_points)
    data = np.frombuffer(body, dtype=dtype, count=shape[0] * shape[1], offset=offset)
    data = data.reshape(shape, order="F" if fortran else "C")
    return _split_columns(data, "the .npy array")


def check_point_count(n: int, max_points: int) -> None:
    if n > max_points:
        raise ServiceError(
            422, f"points: {n} points exceed the limit of {max_points} (max_points)", field="points"
        )


# --------------------------------------------------------------------------- query


def _query_name(loc: tuple[Any, ...]) -> str:
    """The query parameter a pydantic error location belongs to."""
    best = None
    for name, (path, _) in QUERY_PARAMETERS.items():
        if tuple(loc[: len(path)]) == path and (best is None or len(path) > len(QUERY_PARAMETERS[best][0])):
            best = name
    if best is None:
        return ".".join(str(x) for x in loc)
    return best


def options_from_query(items: Sequence[tuple[str, str]]) -> tuple[GraspOptions, int]:
    """``(options, columns)`` from the query of a binary request (422 naming the parameter)."""
    seen: dict[str, str] = {}
    for key, value in items:
        if key in seen:
            raise ServiceError(422, f"{key}: given more than once", field=key)
        seen[key] = value
    tree: dict[str, Any] = {}
    columns_text = seen.pop("columns", "3")
    try:
        columns = int(columns_text)
    except ValueError:
        raise ServiceError(422, f"columns: must be 3 or 6, got {columns_text!r}", field="columns") from None
    for key, value in seen.items():
        if key not in QUERY_PARAMETERS:
            known = ", ".join(sorted([*QUERY_PARAMETERS, *BODY_PARAMETERS]))
            raise ServiceError(422, f"{key}: unknown query parameter (known: {known})", field=key)
        path, kind = QUERY_PARAMETERS[key]
        parsed: Any = value
        if kind in ("vec3", "box", "list"):
            parts = [p.strip() for p in value.split(",")] if value.strip() else []
            if kind == "vec3":
                parsed = parts
            elif kind == "box":
                if len(parts) != 6:
                    raise ServiceError(
                        422, f"{key}: needs 6 comma-separated numbers x0,y0,z0,x1,y1,z1, got {len(parts)}", field=key
                    )
                parsed = {"lower": parts[:3], "upper": parts[3:]}
            else:
                parsed = parts
        node = tree
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = parsed
    try:
        return GraspOptions.model_validate(tree), columns
    except ValidationError as exc:
        raise validation_error(exc, rename=_query_name) from None


# --------------------------------------------------------------------------- HTTP request and response


def _media_type(request: Request) -> str:
    value = request.headers.get("content-type")
    if value is None:
        return JSON_TYPE
    return value.split(";", 1)[0].strip().lower()


async def read_request(
    request: Request, *, max_body_bytes: int, body_timeout_s: float, budget: BodyBudget | None = None
) -> RawRequest:
    """The body and query of an HTTP request, read but not decoded (4xx/503 on a body
    that is too large, too slow or beyond the budget). Call :meth:`RawRequest.release`
    when the request is answered."""
    received = request.scope.get("state", {}).get("received") or time.perf_counter()
    body, reserved = await read_body(request, max_bytes=max_body_bytes, timeout_s=body_timeout_s, budget=budget)
    return RawRequest(body, _media_type(request), request.query_params.multi_items(), received, budget, reserved)


def precheck(raw: RawRequest, max_points: int) -> None:
    """The checks that cost no parsing (content type, where the options are, point counts):
    run before admission, so that an oversized cloud is refused at once."""
    if raw.media == JSON_TYPE or raw.media.endswith("+json"):
        if raw.query:
            name = raw.query[0][0]
            raise ServiceError(
                422, f"{name}: query parameters are for binary bodies; put options in the JSON body", field=name
            )
        json_point_bound(raw.body, max_points)
    elif raw.media == OCTET_TYPE:
        columns = dict(raw.query).get("columns", "3")
        if columns in ("3", "6"):
            check_point_count(len(raw.body) // (4 * int(columns)), max_points)
    elif raw.media == NPY_TYPE:
        shape, _ = npy_shape(raw.body)
        if len(shape) == 2:
            check_point_count(shape[0], max_points)
    else:
        raise ServiceError(
            415,
            f"content-type: {raw.media!r} is not supported; use {JSON_TYPE}, {OCTET_TYPE} or {NPY_TYPE}",
            field="content-type",
        )


def parse_request(raw: RawRequest, max_points: int) -> DetectCall:
    """The :class:`DetectCall` of a read request (any of the three bodies); 4xx on any
    problem. The costly part (JSON validation): run it on a worker thread."""
    precheck(raw, max_points)
    if raw.media in BINARY_TYPES:
        options, columns = options_from_query(raw.query)
        if raw.media == OCTET_TYPE:
            points, normals = parse_float32_body(raw.body, columns)
        else:
            points, normals = parse_npy_body(raw.body, max_points)
    else:
        points, normals, options = parse_json_request(raw.body)
    check_point_count(points.shape[0], max_points)
    return DetectCall(points, normals, options, received=raw.received, parse_seconds=time.perf_counter() - raw.received)


def http_response(outcome: Outcome, card: dict[str, Any], request_id: str) -> Response:
    """The JSON answer to ``outcome.call``, with the stage times also in a ``Server-Timing``
    header (milliseconds)."""
    call = outcome.call
    assert call is not None, "an outcome from Predictor.detect_request carries its call"
    outcome.timing = {"parse": call.parse_seconds, "total": time.perf_counter() - call.received}
    payload = response_payload(outcome, call.options, card, request_id)
    content = orjson.dumps(payload)
    t = payload["timing"]
    server_timing = ", ".join(
        f"{name};dur={seconds * 1000.0:.3f}"
        for name, seconds in (
            ("parse", call.parse_seconds),
            ("preprocess", t["preprocess"]),
            ("queue", outcome.queue_seconds),
            ("inference", t["inference"]),
            ("postprocess", t["postprocess"]),
            ("total", time.perf_counter() - call.received),
        )
    )
    return Response(content, media_type=JSON_TYPE, headers={"Server-Timing": server_timing})
