"""``POST /v1/grasps``: a point cloud in, ranked grasps out."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Request

from orbitgrasp.model.detection import DetectionConfig

from ..schemas import ErrorResponse, GraspOut, GraspRequest, GraspResponse

router = APIRouter(tags=["grasps"])


def _nan_to_none(rows: np.ndarray) -> list:
    return [None if np.isnan(r).any() else r.tolist() for r in rows]


@router.post(
    "/v1/grasps",
    response_model=GraspResponse,
    summary="Detect grasps in a point cloud",
    responses={422: {"model": ErrorResponse, "description": "invalid input (the field is named)"}},
)
def detect_grasps(body: GraspRequest, request: Request) -> GraspResponse:
    predictor = request.app.state.predictor
    config = DetectionConfig(
        orbit_samples=body.orbit_samples,
        min_quality=body.min_quality,
        top_k=body.top_k,
        table_height=body.table_height,
    )
    detection = predictor.detect(
        np.asarray(body.points, dtype=np.float32),
        normals=None if body.normals is None else np.asarray(body.normals, dtype=np.float32),
        camera_position=None if body.camera_position is None else np.asarray(body.camera_position),
        config=config,
        num_centers=body.num_centers,
        return_coefficients=body.return_coefficients,
    )
    g = detection.grasps
    poses, quats = g.poses, g.quaternions_xyzw
    grasps = [
        GraspOut(
            pose=poses[i].tolist(),
            position=tuple(g.positions[i]),
            quaternion_xyzw=tuple(quats[i]),
            width=float(g.widths[i]),
            quality=float(g.qualities[i]),
            contact=tuple(g.contacts[i]),
            normal=tuple(g.normals[i]),
        )
        for i in range(len(g))
    ]
    extra = body.return_coefficients or body.return_point_quality
    return GraspResponse(
        grasps=grasps,
        cloud_points=detection.points.tolist() if extra else None,
        coefficients=_nan_to_none(detection.coefficients) if body.return_coefficients else None,
        point_quality=[None if np.isnan(q) else float(q) for q in detection.point_quality]
        if body.return_point_quality
        else None,
        timing=detection.timing,
        model={"name": predictor.card["name"], "version": predictor.card["version"], "trained": predictor.card["trained"]},
    )
