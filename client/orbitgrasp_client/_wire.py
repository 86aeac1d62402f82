"""The wire format of the service: request bodies and answers, shared by both clients.

Nothing here does I/O: :func:`detect_body` turns a cloud and options into a body, the
clients send it, and :func:`parse_detect` / :func:`parse_json` read the answer (mapping
error statuses to :mod:`._errors`).

Bodies of ``POST /v1/grasps`` (the service's ``codec`` module and README, "Wire formats"):

- ``"json"``: ``application/json``, ``{"points": [[x, y, z], ...], "normals": ...,
  <options>}``. Numbers are sent as float64 JSON numbers with full precision.
- ``"binary"``: ``application/octet-stream``, the cloud as raw little-endian float32,
  row-major, ``N`` rows of ``x y z`` (``columns=3``) or ``x y z nx ny nz`` (``columns=6``,
  normals given); the options become query parameters (:func:`query_parameters`).
- ``"auto"`` (the default): binary for clouds of at least
  :data:`~._constants.BINARY_MIN_POINTS` points, JSON below.

The service converts every cloud to float32 before anything else, so float32 input gives
the same request, and the same grasps, in either format; float64 input is rounded to
float32 once in either format (here for binary, there for JSON), with the same result.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypedDict

import httpx
import numpy as np
from pydantic import ValidationError

from ._constants import BINARY_MIN_POINTS, JSON_TYPE, OCTET_TYPE
from ._errors import (
    APIConnectionError,
    APIResponseValidationError,
    APITimeoutError,
    status_error,
)
from ._retry import parse_retry_after
from ._types import DetectResponse

__all__ = [
    "DETECT_PATH",
    "WIRE_FORMATS",
    "Body",
    "DetectOptions",
    "WireFormat",
    "cloud_arrays",
    "connection_error",
    "detect_body",
    "normals_facing_away",
    "parse_detect",
    "parse_json",
    "query_parameters",
]

DETECT_PATH = "/v1/grasps"
WireFormat = Literal["auto", "binary", "json"]
WIRE_FORMATS: tuple[str, ...] = ("auto", "binary", "json")


class DetectOptions(TypedDict, total=False):
    """Options of ``POST /v1/grasps`` (``openapi.json`` has every limit). Absent or ``None``:
    the service's default. Frames: the cloud's (z-up), metres.

    Keys:
        camera_position: ``(3,)`` camera position; orients estimated normals towards it
            (recommended with a single view).
        workspace: ``{"lower": (3,), "upper": (3,)}``: crop the cloud to this box first.
        num_centers: k neighbourhood centres (10; 1-64).
        orbit_samples: approach directions per point (36; 1-360).
        min_quality: drop grasps below this predicted probability (0.5).
        top_k: return at most this many grasps (20; up to 1000).
        nms: ``{"translation": metres, "rotation_deg": degrees}`` (0.01, 30).
        max_approach_angle_deg: drop approaches farther than this from straight down.
        table_height: z of the table plane; absent: fitted (else the lowest point).
        table_collision: keep the finger boxes above the table (true).
        collision_check: drop grasps whose hand, swept over the approach, meets the
            observed cloud or the table (true).
        approach_clearance: metres of approach, from the pre-grasp to the grasp, swept by
            the collision check (0.05; 0-0.3; 0: the grasp pose only); only used with
            ``collision_check``. A robot that approaches from 10 cm wants 0.1.
        target: ``{"box": {"lower", "upper"}}`` or ``{"indices": [...]}`` (rows of
            ``points``): grasps on that object only.
        gripper: ``{"preset": name}`` (one of ``GRIPPER_PRESETS``: ``"panda"``, the
            default, or ``"robotiq_2f85"``) and/or geometry overrides on top of it
            (``max_opening``, ``finger_depth``, ...).
        return_coefficients: also return SH coefficients per preprocessed point.
        return_point_quality: also return the best quality per preprocessed point.
        array_format: ``"list"`` or ``"base64"`` for those per-point arrays; the client
            asks for ``"base64"`` unless told otherwise (same values, smaller and faster).
    """

    camera_position: Any
    workspace: Mapping[str, Any]
    num_centers: int
    orbit_samples: int
    min_quality: float
    top_k: int
    nms: Mapping[str, float]
    max_approach_angle_deg: float
    table_height: float
    table_collision: bool
    collision_check: bool
    approach_clearance: float
    target: Mapping[str, Any]
    gripper: Mapping[str, Any]
    return_coefficients: bool
    return_point_quality: bool
    array_format: Literal["list", "base64"]


@dataclass(frozen=True)
class Body:
    """One request body: bytes, their content type, and the query (binary bodies only)."""

    content: bytes
    content_type: str
    params: dict[str, str] | None = None

    @property
    def headers(self) -> dict[str, str]:
        return {"content-type": self.content_type}


def _cloud_array(values: Any, name: str, rows: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64) if not isinstance(values, np.ndarray) else values
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if rows is not None and arr.shape[0] != rows:
        raise ValueError(f"{name} must have one row per point ({rows}), got {arr.shape[0]}")
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numbers, got dtype {arr.dtype}")
    return arr


def cloud_arrays(points: Any, normals: Any = None) -> tuple[Any, Any]:
    """``(points, normals)`` of an array or of a point-cloud object.

    An object with a ``.points`` attribute (an ``open3d.geometry.PointCloud``, whose
    ``.points`` is a ``Vector3dVector``; :class:`orbitgrasp_client.io.PointCloud`) gives
    ``np.asarray(obj.points)``, and its normals when ``normals`` is ``None`` and it has
    some (``has_normals()`` where it has that method, else a non-empty ``.normals``).
    Anything else is returned as it is.
    """
    if isinstance(points, np.ndarray) or not hasattr(points, "points"):
        return points, normals
    cloud = points
    arr = np.asarray(cloud.points, dtype=np.float64)
    if normals is None:
        has = getattr(cloud, "has_normals", None)
        given = getattr(cloud, "normals", None)
        if (has() if callable(has) else given is not None) and given is not None:
            candidate = np.asarray(given, dtype=np.float64)
            normals = candidate if candidate.size else None
    return arr, normals


def normals_facing_away(points: Any, normals: Any, camera_position: Any) -> float | None:
    """The fraction of ``normals`` ``(N, 3)`` pointing away from a camera at ``camera_position``.

    A normal at ``p`` points away when ``n . (camera - p) < 0``. A single view sees the
    outside of surfaces, so outward normals face the camera; a fraction above one half
    means unoriented or inward normals. ``None`` when there is nothing to compare.
    """
    if normals is None or camera_position is None:
        return None
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    cam = np.asarray(camera_position, dtype=np.float64).reshape(3)
    dots = np.einsum("ij,ij->i", nrm, cam - pts)
    dots = dots[np.isfinite(dots) & (dots != 0.0)]
    return float(np.mean(dots < 0.0)) if dots.size else None


def _jsonable(value: Any) -> Any:
    """numpy arrays and scalars as plain JSON types, recursively (floats as float64)."""
    if isinstance(value, np.ndarray):
        return value.astype(np.float64).tolist() if value.dtype.kind == "f" else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {k: _jsonable(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _scalar_text(value: Any) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))  # shortest text that reads back to the same float64
    return str(value)


def _flatten(key: str, value: Any, out: dict[str, str]) -> None:
    if value is None:
        return
    if isinstance(value, Mapping):
        if set(value) == {"lower", "upper"}:  # a box: x0,y0,z0,x1,y1,z1
            _flatten(key, [*np.ravel(value["lower"]), *np.ravel(value["upper"])], out)
            return
        for name, item in value.items():
            _flatten(f"{key}_{name}", item, out)
    elif isinstance(value, (list, tuple, np.ndarray)):
        out[key] = ",".join(_scalar_text(v) for v in np.ravel(np.asarray(value, dtype=object)))
    else:
        out[key] = _scalar_text(value)


def query_parameters(options: Mapping[str, Any]) -> dict[str, str]:
    """Options as the query of a binary body: scalars as they are, vectors comma-separated,
    boxes as ``x0,y0,z0,x1,y1,z1``, nested fields joined by ``_`` (``nms_translation``,
    ``gripper_max_opening``, ``target_box``, ``target_indices``); ``None`` left out."""
    out: dict[str, str] = {}
    for name, value in options.items():
        _flatten(name, value, out)
    return out


def resolve_wire_format(wire_format: str, n_points: int) -> Literal["binary", "json"]:
    if wire_format not in WIRE_FORMATS:
        raise ValueError(f"wire_format must be one of {', '.join(WIRE_FORMATS)}, got {wire_format!r}")
    if wire_format == "auto":
        return "binary" if n_points >= BINARY_MIN_POINTS else "json"
    return wire_format  # type: ignore[return-value]


def detect_body(
    points: Any, normals: Any, options: Mapping[str, Any], wire_format: str
) -> Body:
    """The body of ``POST /v1/grasps`` for ``points`` ``(N, 3)`` (and ``normals`` ``(N, 3)``).

    ``None`` options are left out (the service's default applies); when per-point arrays
    are requested, ``array_format="base64"`` is added unless given.

    Raises:
        ValueError: ``points`` or ``normals`` of the wrong shape, an unknown ``wire_format``.
    """
    pts = _cloud_array(points, "points")
    nrm = None if normals is None else _cloud_array(normals, "normals", pts.shape[0])
    opts = {k: v for k, v in options.items() if v is not None}
    if (opts.get("return_coefficients") or opts.get("return_point_quality")) and "array_format" not in opts:
        opts["array_format"] = "base64"
    if resolve_wire_format(wire_format, pts.shape[0]) == "binary":
        rows = pts if nrm is None else np.concatenate([pts, nrm], axis=1)
        with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: inf, refused there
            content = np.ascontiguousarray(rows, dtype="<f4").tobytes()
        params = query_parameters(opts)
        if nrm is not None:
            params["columns"] = "6"
        return Body(content, OCTET_TYPE, params)
    payload: dict[str, Any] = {"points": pts.astype(np.float64).tolist()}
    if nrm is not None:
        payload["normals"] = nrm.astype(np.float64).tolist()
    payload.update(_jsonable(opts))
    # allow_nan: a NaN is sent as it is and the service names the field in its 422.
    return Body(json.dumps(payload, allow_nan=True, separators=(",", ":")).encode(), JSON_TYPE)


# --------------------------------------------------------------------------- answers


def _error_detail(response: httpx.Response) -> tuple[str, str | None]:
    """``(message, field)`` of an error body: ``detail`` (and ``field``), else the raw text."""
    try:
        payload = response.json()
    except ValueError:
        return response.text or response.reason_phrase, None
    if not isinstance(payload, dict) or "detail" not in payload:
        return response.text, None
    detail = payload["detail"]
    if isinstance(detail, list):  # framework validation: one entry per offending field
        parts = []
        for item in detail:
            if isinstance(item, dict):
                loc = ".".join(str(x) for x in item.get("loc", ()) if x != "body")
                parts.append(f"{loc}: {item.get('msg', '')}" if loc else str(item.get("msg", "")))
            else:
                parts.append(str(item))
        return "; ".join(parts), None
    field = payload.get("field")
    if field:
        return f"{detail} (field: {field})", str(field)
    return str(detail), None


def raise_for_status(response: httpx.Response) -> None:
    """Raise the :class:`~._errors.APIStatusError` subclass of a 4xx/5xx answer."""
    if response.status_code < 400:
        return
    message, field = _error_detail(response)
    raise status_error(response.status_code)(
        message,
        status_code=response.status_code,
        request_id=response.headers.get("x-request-id"),
        field=field,
        retry_after=parse_retry_after(response.headers.get("retry-after")),
    )


def parse_json(response: httpx.Response) -> Any:
    """The JSON body of a successful answer (errors raised as :mod:`._errors`)."""
    raise_for_status(response)
    try:
        return response.json()
    except ValueError as e:
        raise APIResponseValidationError(
            f"{response.request.method} {response.request.url.path}: the answer is not JSON"
        ) from e


def parse_detect(response: httpx.Response) -> DetectResponse:
    """The :class:`DetectResponse` of a ``POST /v1/grasps`` answer."""
    raise_for_status(response)
    try:
        return DetectResponse.model_validate_json(response.content)
    except ValidationError as e:
        raise APIResponseValidationError(
            f"POST {DETECT_PATH}: the answer does not match the API: {e}"
        ) from e


def connection_error(exc: Exception, request: httpx.Request) -> APIConnectionError:
    """The client's error for a transport failure of ``request``."""
    where = f"{request.method} {request.url}"
    if isinstance(exc, httpx.TimeoutException):
        return APITimeoutError(f"{where}: no answer within the timeout ({type(exc).__name__})")
    return APIConnectionError(f"{where}: cannot reach the service: {exc}")
