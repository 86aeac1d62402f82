"""A whole 640 x 480 depth frame through a live server (correctness, not time): the float32
body of every pixel, the service's default options, and the workspace crop that gives the
answer of a cloud cropped before sending."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from orbitgrasp.model.cloud import Workspace
from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.service.benchmarks import FULL_FRAME_TABLE, FULL_FRAME_WORKSPACE


@pytest.fixture(scope="module")
def frame():
    return synthetic_depth_scene(seed=1, table_extent=FULL_FRAME_TABLE)


def _post(url: str, points: np.ndarray, camera: np.ndarray, **params) -> dict:
    r = httpx.post(
        f"{url}/v1/grasps",
        content=np.ascontiguousarray(points, "<f4").tobytes(),
        params={"camera_position": ",".join(repr(float(v)) for v in camera), **params},
        headers={"content-type": "application/octet-stream"},
        timeout=300,
    )
    assert r.status_code == 200, r.text
    return r.json()


def test_a_whole_frame_is_answered_with_grasps_on_the_objects(server_url, frame):
    assert len(frame.points) > 250_000  # every pixel that sees the table or an object
    out = _post(server_url, frame.points, frame.camera_position)
    assert out["funnel"]["input_points"] == len(frame.points)
    assert out["grasps"], out["funnel"]
    table = out["table"]["height"]
    assert table == pytest.approx(0.05, abs=2e-3)  # fitted: the synthetic table is at z = 0.05
    contacts = np.array([g["contact"] for g in out["grasps"]])
    assert (contacts[:, 2] > table + 0.003).all()  # on the objects, not on the table
    lo, hi = frame.points[frame.points[:, 2] > 0.055].min(0), frame.points.max(0)
    assert ((contacts >= lo - 1e-3) & (contacts <= hi + 1e-3)).all()


def test_the_workspace_crop_answers_like_a_cloud_cropped_before_sending(server_url, frame):
    box = [float(v) for v in FULL_FRAME_WORKSPACE.split(",")]
    inside = Workspace(lower=tuple(box[:3]), upper=tuple(box[3:])).contains(frame.points)
    assert 0 < inside.sum() < len(frame.points) / 2
    served = _post(server_url, frame.points, frame.camera_position, workspace=FULL_FRAME_WORKSPACE)
    cropped = _post(server_url, frame.points[inside], frame.camera_position)
    assert served["funnel"]["input_points"] == len(frame.points)
    assert cropped["funnel"]["input_points"] == int(inside.sum())
    assert served["funnel"]["points"] == cropped["funnel"]["points"]
    assert served["grasps"] and served["grasps"] == cropped["grasps"]
