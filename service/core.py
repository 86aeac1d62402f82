"""The protocol-free core of a detection request, shared by HTTP, gRPC and Ray Serve.

:class:`DetectCall` is a validated request (arrays and :class:`GraspOptions`);
:func:`model_arguments` maps it onto the pipeline's arguments (every threshold stays in
:mod:`orbitgrasp.model`); :func:`response_payload` turns a detection into the
response body of :class:`~orbitgrasp.service.schemas.GraspResponse`.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from orbitgrasp.model.cloud import Workspace
from orbitgrasp.model.collision import CollisionConfig
from orbitgrasp.model.detection import Detection, DetectionConfig
from orbitgrasp.model.errors import InvalidInputError
from orbitgrasp.model.grasp import gripper_preset
from orbitgrasp.model.table import TableFitConfig
from orbitgrasp.model.target import Target

from .schemas import Box, GraspOptions

__all__ = ["DetectCall", "Outcome", "decode_float32", "encode_float32", "model_arguments", "response_payload"]

#: Gripper request fields that are :class:`GripperSpec` fields (``palm_size`` is the collision check's).
_GRIPPER_FIELDS = ("max_opening", "finger_depth", "contact_clearance", "finger_box", "tip_ahead_of_tcp", "tcp_to_hand_origin")


@dataclass
class DetectCall:
    """One validated request: ``points`` ``(N, 3)`` float32, optional ``normals``, options."""

    points: np.ndarray
    normals: np.ndarray | None
    options: GraspOptions
    received: float = 0.0  # perf_counter when the request's first byte was read
    parse_seconds: float = 0.0


@dataclass
class Outcome:
    """A detection and how it was served."""

    detection: Detection
    queue_seconds: float
    batch_requests: int
    batch_neighbourhoods: int
    timing: dict[str, float] = field(default_factory=dict)
    call: DetectCall | None = None  # the request it answers (parsed inside the predictor)


def _workspace(box: Box | None) -> Workspace | None:
    return None if box is None else Workspace(lower=box.lower, upper=box.upper)


def model_arguments(
    call: DetectCall, default_gripper: str = "panda", default_workspace: Workspace | None = None
) -> tuple[dict[str, Any], DetectionConfig]:
    """``(keyword arguments of Detector.prepare, DetectionConfig)`` for a call.

    The gripper is the request's preset (default: ``default_gripper``, the one the served
    model was trained for) with its fields replaced by those given; ``palm_size``
    overrides the preset's hand body in the collision check. The crop is the request's
    ``workspace``, else ``default_workspace`` (the server's ``workspace`` setting).

    Raises:
        InvalidInputError: a gripper that :class:`GripperSpec` refuses (field ``gripper``).
    """
    o = call.options
    gripper, palm = gripper_preset(default_gripper), None
    if o.gripper is not None:
        changes = {k: getattr(o.gripper, k) for k in _GRIPPER_FIELDS if getattr(o.gripper, k) is not None}
        try:
            gripper = replace(gripper_preset(o.gripper.preset or default_gripper), **changes)
        except ValueError as exc:
            raise InvalidInputError(f"gripper: {exc}", field="gripper") from None
        palm = o.gripper.palm_size
    collision = None
    if o.collision_check:
        sweep = {"approach_clearance": o.approach_clearance}
        collision = CollisionConfig(**sweep) if palm is None else CollisionConfig(palm_size=palm, **sweep)
    config = DetectionConfig(
        orbit_samples=o.orbit_samples,
        min_quality=o.min_quality,
        top_k=o.top_k,
        max_approach_angle_deg=o.max_approach_angle_deg,
        table_height=o.table_height,
        nms_translation=o.nms.translation,
        nms_rotation_deg=o.nms.rotation_deg,
        gripper=gripper,
        table_filter=o.table_collision,
        table_fit=TableFitConfig() if o.table_height is None else None,
        collision=collision,
    )
    target = None
    if o.target is not None:
        target = (
            Target(box=_workspace(o.target.box))
            if o.target.box is not None
            else Target(indices=np.asarray(o.target.indices, dtype=np.int64))
        )
    prepare = {
        "normals": call.normals,
        "camera_position": None if o.camera_position is None else np.asarray(o.camera_position, dtype=np.float64),
        "config": config,
        "num_centers": o.num_centers,
        "workspace": default_workspace if o.workspace is None else _workspace(o.workspace),
        "target": target,
    }
    return prepare, config


def encode_float32(values: np.ndarray) -> dict[str, Any]:
    """A :class:`~orbitgrasp.service.schemas.Float32Array` body for ``values`` (NaN kept)."""
    arr = np.ascontiguousarray(values, dtype="<f4")
    return {"dtype": "<f4", "shape": list(arr.shape), "data": base64.b64encode(arr.tobytes()).decode("ascii")}


def decode_float32(payload: dict[str, Any]) -> np.ndarray:
    """The inverse of :func:`encode_float32` (what a client does)."""
    return np.frombuffer(base64.b64decode(payload["data"]), dtype="<f4").reshape(payload["shape"])


def _rows_or_none(rows: np.ndarray) -> list[list[float] | None]:
    missing = np.isnan(rows).any(axis=1)
    return [None if m else r for m, r in zip(missing.tolist(), rows.tolist())]


def response_payload(outcome: Outcome, options: GraspOptions, model: dict[str, Any], request_id: str) -> dict[str, Any]:
    """The body of :class:`~orbitgrasp.service.schemas.GraspResponse` (plain JSON types)."""
    det = outcome.detection
    g = det.grasps
    poses, quats = g.poses, g.quaternions_xyzw
    grasps = [
        {
            "pose": poses[i].tolist(),
            "position": g.positions[i].tolist(),
            "quaternion_xyzw": quats[i].tolist(),
            "width": float(g.widths[i]),
            "object_width": None if np.isnan(g.object_widths[i]) else float(g.object_widths[i]),
            "quality": float(g.qualities[i]),
            "contact": g.contacts[i].tolist(),
            "normal": g.normals[i].tolist(),
        }
        for i in range(len(g))
    ]
    b64 = options.array_format == "base64"
    extra = options.return_coefficients or options.return_point_quality
    body: dict[str, Any] = {"grasps": grasps, "cloud_points": None, "coefficients": None, "point_quality": None}
    if extra:
        body["cloud_points"] = encode_float32(det.points) if b64 else det.points.tolist()
    if options.return_coefficients and det.coefficients is not None:
        body["coefficients"] = encode_float32(det.coefficients) if b64 else _rows_or_none(det.coefficients)
    if options.return_point_quality:
        q = det.point_quality
        body["point_quality"] = (
            encode_float32(q) if b64 else [None if np.isnan(v) else v for v in q.tolist()]
        )
    table = det.table
    body["table"] = {"height": table.height, "source": table.source} if table is not None else None
    body["funnel"] = det.funnel.as_dict()
    body["timing"] = {k: det.timing[k] for k in ("preprocess", "inference", "postprocess")}
    body["server_timing"] = {
        "parse": outcome.timing.get("parse", 0.0),
        "queue": outcome.queue_seconds,
        "total": outcome.timing.get("total", 0.0),
        "batch_requests": outcome.batch_requests,
        "batch_neighbourhoods": outcome.batch_neighbourhoods,
    }
    body["model"] = {"name": str(model["name"]), "version": str(model["version"]), "trained": bool(model["trained"])}
    body["request_id"] = request_id
    return body
