"""Typed results of the service, mirroring the response bodies of ``POST /v1/grasps``.

Fields keep the JSON shapes (lists, or :class:`Float32Array` for per-point arrays sent as
base64); the ``*_array`` / ``*_matrix`` methods convert to numpy float64 on access.
Frames: the frame the cloud was sent in (z-up robot base or world), metres. Hand frame
of a grasp (the service's ``model/grasp.py``): z = approach direction, y = closing
direction (along the contact normal), x = y × z, origin = the tool centre point (TCP),
between the fingers. Quaternions are ``(x, y, z, w)``.
"""

from __future__ import annotations

import base64
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DetectResponse", "Float32Array", "Funnel", "Grasp"]

Vec3 = tuple[float, float, float]


class Grasp(BaseModel):
    """One grasp pose, as the service returns it."""

    model_config = ConfigDict(frozen=True)

    pose: list[list[float]] = Field(..., description="4 x 4 T_world_grasp, row-major")
    position: Vec3 = Field(..., description="tool centre point, metres")
    quaternion_xyzw: tuple[float, float, float, float]
    width: float = Field(..., description="opening to pre-shape the hand to (the gripper's maximum), metres")
    object_width: float | None = Field(
        None,
        description="extent along the closing axis (hand y) of the observed points between the open finger "
        "pads, metres; a lower bound where one side of the object is seen; None when no point lies there",
    )
    quality: float = Field(..., description="predicted success probability")
    contact: Vec3 = Field(..., description="the point the near finger rests by")
    normal: Vec3 = Field(..., description="outward surface normal at the contact (= hand y)")

    def pose_matrix(self) -> np.ndarray:
        """``(4, 4)`` float64 homogeneous ``T_world_grasp``."""
        return np.asarray(self.pose, dtype=np.float64)

    def rotation_matrix(self) -> np.ndarray:
        """``(3, 3)`` hand frame ``[x, y, z]`` as columns."""
        return self.pose_matrix()[:3, :3]

    def approach(self) -> np.ndarray:
        """``(3,)`` unit approach direction (hand z) in the cloud's frame."""
        return self.pose_matrix()[:3, 2]


class Float32Array(BaseModel):
    """A per-point array sent as base64 (``array_format="base64"``): little-endian float32,
    row-major, NaN where the service made no prediction."""

    model_config = ConfigDict(frozen=True)

    dtype: Literal["<f4"] = "<f4"
    shape: list[int]
    data: str

    def to_numpy(self) -> np.ndarray:
        """The array, ``shape``, float64 (exact: every float32 is a float64)."""
        raw = np.frombuffer(base64.b64decode(self.data), dtype="<f4")
        return raw.reshape(self.shape).astype(np.float64)


#: Why each stage of :class:`Funnel` can leave nothing, and what to try.
_EMPTY_STAGE_REASONS: dict[str, str] = {
    "points": "preprocessing removed every point (the workspace crop or the outlier filters): check "
    "`workspace` and that the cloud is in metres",
    "candidates": "no point was predicted for: no neighbourhood lay above the table; check `table_height` "
    "and that the cloud's frame is z-up (robot base or world), not the camera's",
    "approach": "every approach direction was filtered out (upwards, or beyond `max_approach_angle_deg`): "
    "check that the frame is z-up and the normals point out of the objects (pass `camera_position`)",
    "table": "every grasp's fingers reach below the table: check `table_height` and the frame (z-up, metres)",
    "target": "no grasp candidate lies on the target: check the target box or indices",
    "quality": "no orientation was predicted at or above `min_quality`: lower `min_quality`, pass "
    "`camera_position` (estimated normals point towards it), check the units (metres)",
    "collision": "every grasp's hand, swept over the approach, meets the cloud or the table: lower "
    "`approach_clearance`, check `table_height`, or pass `collision_check=False` to see them",
    "grasps": "no point kept a grasp at or above `min_quality`",
    "nms": "non-maximum suppression left nothing",
    "returned": "`top_k` returned nothing",
}


class Funnel(BaseModel):
    """How much of the cloud survived each stage of the service's pipeline.

    Up to ``collision`` the counts are candidate orientations (``orbit_samples`` per
    point predicted for), from ``grasps`` on they are grasps. The first zero names the
    stage that left an answer empty (:meth:`empty_stage`, :meth:`DetectResponse.why_empty`).
    """

    model_config = ConfigDict(frozen=True)

    input_points: int = Field(0, description="points received")
    points: int = Field(0, description="after preprocessing (workspace crop, outliers, voxel grid)")
    candidates: int = Field(0, description="orbit orientations of the points predicted for")
    approach: int = Field(0, description="... whose approach passes the direction filters")
    table: int = Field(0, description="... whose fingers clear the table")
    target: int = Field(0, description="... on the target (all without one)")
    quality: int = Field(0, description="... at or above min_quality")
    collision: int = Field(0, description="... whose swept hand is collision free")
    grasps: int = Field(0, description="points left with a grasp")
    nms: int = Field(0, description="grasps after non-maximum suppression")
    returned: int = Field(0, description="grasps returned (top_k)")

    def empty_stage(self) -> str | None:
        """The first stage that left nothing, or ``None``."""
        return next((name for name, n in self if n == 0), None)

    def __str__(self) -> str:
        return " -> ".join(f"{name} {n}" for name, n in self)


def _rows_or_nan(rows: list[list[float] | None]) -> np.ndarray:
    """Rows with ``None`` (no prediction) as NaN rows; ``(M, K)`` float64."""
    k = next((len(r) for r in rows if r is not None), 0)
    out = np.full((len(rows), k), np.nan, dtype=np.float64)
    for i, r in enumerate(rows):
        if r is not None:
            out[i] = r
    return out


class DetectResponse(BaseModel):
    """The answer of ``POST /v1/grasps``.

    Attributes:
        grasps: best first.
        cloud_points: the preprocessed cloud (``M`` points) that ``coefficients`` and
            ``point_quality`` refer to; only present when one of them was requested.
        coefficients: per preprocessed point ``(L+1)^2`` SH coefficients, ``None`` rows
            (or NaN rows) where no prediction was made; only when requested.
        point_quality: per preprocessed point the best quality over its orbit, ``None``
            (or NaN) where no prediction was made; only when requested.
        table: ``height`` (metres, the cloud's z) and ``source`` (given, fit or lowest).
        timing: seconds per server-side stage (``preprocess``, ``inference``, ``postprocess``).
        server_timing: ``parse``, ``queue``, ``total`` seconds and the batch the request
            was merged into.
        model: name, version and ``trained`` flag of the model that answered.
        request_id: the service's id of the request.
        funnel: counts after each stage of the pipeline (:class:`Funnel`); ``None`` from
            a service that does not send them. :meth:`why_empty` reads it.
        warnings: what the client noticed about the request (e.g. given normals that
            point away from the camera); also issued with :func:`warnings.warn`.
    """

    model_config = ConfigDict(frozen=True, protected_namespaces=())

    grasps: list[Grasp]
    cloud_points: list[Vec3] | Float32Array | None = None
    coefficients: list[list[float] | None] | Float32Array | None = None
    point_quality: list[float | None] | Float32Array | None = None
    table: dict[str, Any] | None = None
    timing: dict[str, float] = Field(default_factory=dict)
    server_timing: dict[str, float] = Field(default_factory=dict)
    model: dict[str, Any] = Field(default_factory=dict)
    request_id: str | None = None
    funnel: Funnel | None = None
    warnings: tuple[str, ...] = ()

    def why_empty(self) -> str | None:
        """Why there are no grasps, from the funnel, with what to try; ``None`` when there are some.

        Example: ``"no grasps: no orientation was predicted at or above `min_quality`: ...
        (input_points 2000 -> points 1890 -> candidates 3600 -> ... -> quality 0 -> ...)"``.
        """
        if self.grasps:
            return None
        if self.funnel is None:
            return "no grasps (the service sent no stage counts)"
        stage = self.funnel.empty_stage()
        reason = _EMPTY_STAGE_REASONS.get(stage or "", "every stage kept something, yet nothing was returned")
        notes = "".join(f"; note: {w}" for w in self.warnings)
        return f"no grasps: {reason} ({self.funnel}){notes}"

    def pose_matrices(self) -> np.ndarray:
        """``(G, 4, 4)`` float64 poses, best first."""
        if not self.grasps:
            return np.zeros((0, 4, 4), dtype=np.float64)
        return np.asarray([g.pose for g in self.grasps], dtype=np.float64)

    def qualities(self) -> np.ndarray:
        """``(G,)`` float64 qualities, best first."""
        return np.asarray([g.quality for g in self.grasps], dtype=np.float64)

    def cloud_points_array(self) -> np.ndarray | None:
        """``(M, 3)`` float64 preprocessed cloud, or ``None`` when not returned."""
        if self.cloud_points is None:
            return None
        if isinstance(self.cloud_points, Float32Array):
            return self.cloud_points.to_numpy().reshape(-1, 3)
        return np.asarray(self.cloud_points, dtype=np.float64).reshape(-1, 3)

    def coefficient_matrix(self) -> np.ndarray | None:
        """``(M, K)`` float64 SH coefficients (NaN rows: no prediction), or ``None``."""
        if self.coefficients is None:
            return None
        if isinstance(self.coefficients, Float32Array):
            return self.coefficients.to_numpy()
        return _rows_or_nan(self.coefficients)

    def point_quality_array(self) -> np.ndarray | None:
        """``(M,)`` float64 best quality per point (NaN: no prediction), or ``None``."""
        if self.point_quality is None:
            return None
        if isinstance(self.point_quality, Float32Array):
            return self.point_quality.to_numpy().reshape(-1)
        return np.asarray(
            [np.nan if q is None else q for q in self.point_quality], dtype=np.float64
        )
