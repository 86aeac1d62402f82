"""A whole 640 x 480 depth frame through a live server (correctness, not time): the float32
body of every pixel, the service's default options, and the workspace crop that gives the
answer of a cloud cropped before sending, whether the request or the server's own
``workspace`` setting names it."""

from __future__ import annotations

import os
import subprocess
import sys

import httpx
import numpy as np
import pytest
from conftest import start_server, stop_server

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


# --------------------------------------------------------------------------- the server's own workspace
# A fixed camera's cell sets the crop once (``orbitgrasp serve --workspace``,
# ``ORBITGRASP_WORKSPACE``) and its controllers send whole frames.


@pytest.fixture(scope="module")
def cropping_server():
    proc, url = start_server("--workspace", FULL_FRAME_WORKSPACE)  # a negative first coordinate, as typed
    try:
        yield url
    finally:
        stop_server(proc)


def test_a_server_workspace_crops_a_whole_frame_like_the_requests_own(cropping_server, server_url, frame):
    box = [float(v) for v in FULL_FRAME_WORKSPACE.split(",")]
    card = httpx.get(f"{cropping_server}/v1/model").json()
    assert card["default_workspace"] == {"lower": box[:3], "upper": box[3:]}
    assert httpx.get(f"{server_url}/v1/model").json()["default_workspace"] is None
    served = _post(cropping_server, frame.points, frame.camera_position)  # no workspace in the request
    asked = _post(server_url, frame.points, frame.camera_position, workspace=FULL_FRAME_WORKSPACE)
    assert served["funnel"]["input_points"] == len(frame.points)
    assert served["funnel"]["points"] == asked["funnel"]["points"] < len(frame.points) / 2
    assert served["grasps"] and served["grasps"] == asked["grasps"]


def test_a_requests_workspace_replaces_the_servers(cropping_server):
    scene = synthetic_depth_scene(seed=2)
    away = scene.points + np.array([2.0, 0.0, 0.0], np.float32)  # the same tabletop 2 m aside
    camera = scene.camera_position + np.array([2.0, 0.0, 0.0])
    r = httpx.post(
        f"{cropping_server}/v1/grasps",
        content=np.ascontiguousarray(away, "<f4").tobytes(),
        params={"camera_position": ",".join(repr(float(v)) for v in camera)},
        headers={"content-type": "application/octet-stream"},
        timeout=120,
    )
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "workspace"
    assert "server's workspace" in body["detail"] and str(len(away)) in body["detail"]
    own = _post(cropping_server, away, camera, workspace="1.9,-0.1,0.0,2.4,0.4,0.5")
    assert own["grasps"] and own["funnel"]["input_points"] == len(away)
    assert all(1.9 <= g["contact"][0] <= 2.4 for g in own["grasps"])


@pytest.mark.parametrize(
    "value, message",
    [
        ("1,2,3", "six numbers"),
        ("0,0,0,1,1,nan", "must be finite"),
        ("0,0,0.5,1,1,0.1", "lower (0.0, 0.0, 0.5) exceeds upper (1.0, 1.0, 0.1)"),
    ],
)
def test_a_bad_workspace_setting_stops_the_server_before_it_starts(value, message):
    done = subprocess.run(
        [sys.executable, "-m", "orbitgrasp", "serve", "--port", "0"],
        env={**os.environ, "ORBITGRASP_WORKSPACE": value},
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2
    assert "ORBITGRASP_WORKSPACE" in done.stderr and message in done.stderr
    assert "Traceback" not in done.stderr


def test_a_blank_workspace_setting_is_none(monkeypatch):
    from orbitgrasp.service.settings import Settings

    monkeypatch.setenv("ORBITGRASP_WORKSPACE", " ")
    assert Settings().workspace is None and Settings().default_workspace() is None
    monkeypatch.setenv("ORBITGRASP_WORKSPACE", "0,0,0.05, 0.3,0.3,0.35")
    ws = Settings().default_workspace()
    assert ws.lower == (0.0, 0.0, 0.05) and ws.upper == (0.3, 0.3, 0.35)
