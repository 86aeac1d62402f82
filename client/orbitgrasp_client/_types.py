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

__all__ = ["DetectResponse", "Float32Array", "Grasp"]

Vec3 = tuple[float, float, float]


class Grasp(BaseModel):
    """One grasp pose, as the service returns it."""

    model_config = ConfigDict(frozen=True)

    pose: list[list[float]] = Field(..., description="4 x 4 T_world_grasp, row-major")
    position: Vec3 = Field(..., description="tool centre point, metres")
    quaternion_xyzw: tuple[float, float, float, float]
    width: float = Field(..., description="opening to pre-shape the hand to, metres")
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
