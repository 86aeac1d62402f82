"""Request and response bodies of the HTTP API (kept apart from the model's internal types)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]


class GraspRequest(BaseModel):
    """``POST /v1/grasps``: a point cloud in a z-up frame (robot base or world), metres."""

    model_config = ConfigDict(extra="forbid")

    points: list[Vec3] = Field(..., description="N x 3 points, metres, z up", min_length=1)
    normals: list[Vec3] | None = Field(None, description="N x 3 outward normals; estimated when absent")
    camera_position: Vec3 | None = Field(None, description="orients estimated normals towards the camera")
    num_centers: int = Field(10, ge=1, le=64, description="k neighbourhood centres")
    orbit_samples: int = Field(36, ge=1, le=360, description="approach directions per point")
    min_quality: float = Field(0.5, ge=0.0, le=1.0, description="drop grasps below this probability")
    top_k: int = Field(20, ge=1, le=1000, description="return at most this many grasps")
    table_height: float | None = Field(
        None, description="z of the table plane, metres; default: the lowest point of the cloud"
    )
    return_coefficients: bool = Field(False, description="include per-point SH coefficients")
    return_point_quality: bool = Field(False, description="include the best quality per point")


class GraspOut(BaseModel):
    """One grasp; hand frame: z = approach, y = closing direction, x = y cross z."""

    pose: list[list[float]] = Field(..., description="4 x 4 T_world_grasp, row-major")
    position: Vec3 = Field(..., description="tool centre point, metres")
    quaternion_xyzw: tuple[float, float, float, float]
    width: float = Field(..., description="opening to pre-shape the hand to, metres")
    quality: float = Field(..., description="predicted success probability")
    contact: Vec3
    normal: Vec3


class GraspResponse(BaseModel):
    grasps: list[GraspOut] = Field(..., description="best first")
    cloud_points: list[Vec3] | None = Field(
        None, description="the preprocessed cloud that coefficients and point_quality refer to"
    )
    coefficients: list[list[float] | None] | None = Field(
        None, description="per preprocessed point: (L+1)^2 SH coefficients (null where not predicted)"
    )
    point_quality: list[float | None] | None = None
    timing: dict[str, float]
    model: dict[str, Any]


class ErrorResponse(BaseModel):
    detail: str
    field: str | None = None
