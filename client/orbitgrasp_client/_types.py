"""Typed results of the service, mirroring the response bodies of ``POST /v1/grasps``.

Fields keep the JSON shapes (lists); the ``*_array`` / ``*_matrix`` methods convert to
numpy on access. Frames: the service's input frame (z-up robot base or world), metres.
Hand frame of a grasp: z = approach, y = closing direction, x = y cross z, origin = the
tool centre point (TCP).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DetectResponse", "Grasp"]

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
            where no prediction was made; only when requested.
        point_quality: per preprocessed point the best quality over its orbit, ``None``
            where no prediction was made; only when requested.
        timing: seconds per server-side stage (``preprocess``, ``inference``, ``postprocess``).
        model: name, version and ``trained`` flag of the model that answered.
    """

    model_config = ConfigDict(frozen=True, protected_namespaces=())

    grasps: list[Grasp]
    cloud_points: list[Vec3] | None = None
    coefficients: list[list[float] | None] | None = None
    point_quality: list[float | None] | None = None
    timing: dict[str, float] = Field(default_factory=dict)
    model: dict[str, Any] = Field(default_factory=dict)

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
        return np.asarray(self.cloud_points, dtype=np.float64).reshape(-1, 3)

    def coefficient_matrix(self) -> np.ndarray | None:
        """``(M, K)`` float64 SH coefficients (NaN rows: no prediction), or ``None``."""
        if self.coefficients is None:
            return None
        return _rows_or_nan(self.coefficients)

    def point_quality_array(self) -> np.ndarray | None:
        """``(M,)`` float64 best quality per point (NaN: no prediction), or ``None``."""
        if self.point_quality is None:
            return None
        return np.asarray(
            [np.nan if q is None else q for q in self.point_quality], dtype=np.float64
        )
