"""``OrbitGraspClient.detect``: typed results and error mapping, against the real server."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp_client import (
    APIConnectionError,
    APIError,
    APIStatusError,
    DetectResponse,
    Grasp,
    OrbitGraspClient,
)


@pytest.fixture(scope="module")
def cloud():
    scene = synthetic_depth_scene(seed=3)
    keep = np.random.default_rng(0).permutation(len(scene.points))[:15000]
    return scene.points[keep], scene.camera_position


@pytest.fixture(scope="module")
def client(server_url):
    with OrbitGraspClient(base_url=server_url, timeout=120) as c:
        yield c


def test_detect_returns_typed_grasps(client, cloud):
    points, camera = cloud
    out = client.detect(points, camera_position=camera, num_centers=2, min_quality=0.0, top_k=5,
                        table_height=0.05, return_point_quality=True, return_coefficients=True)
    assert isinstance(out, DetectResponse)
    assert 1 <= len(out.grasps) <= 5 and all(isinstance(g, Grasp) for g in out.grasps)
    q = out.qualities()
    assert (np.diff(q) <= 0).all()
    poses = out.pose_matrices()
    assert poses.shape == (len(out.grasps), 4, 4)
    for g, pose in zip(out.grasps, poses):
        m = g.pose_matrix()
        assert m.shape == (4, 4) and np.array_equal(m, pose)
        assert np.allclose(m[:3, 3], g.position) and np.allclose(m[3], [0, 0, 0, 1])
        assert np.isclose(np.linalg.det(g.rotation_matrix()), 1.0, atol=1e-6)
        assert np.allclose(m[:3, 1], g.normal, atol=1e-5)
        assert np.isclose(np.linalg.norm(g.quaternion_xyzw), 1.0)
        assert g.width == pytest.approx(0.08)
    cloud_pts = out.cloud_points_array()
    pq, coeffs = out.point_quality_array(), out.coefficient_matrix()
    assert cloud_pts.shape[1] == 3 and pq.shape == (len(cloud_pts),)
    assert coeffs.shape[0] == len(cloud_pts) and coeffs.shape[1] in (4, 9, 16)
    predicted = ~np.isnan(pq)
    assert predicted.any() and (~predicted).any()  # only points in the inner balls
    assert np.array_equal(predicted, ~np.isnan(coeffs).any(axis=1))
    assert set(out.timing) == {"preprocess", "inference", "postprocess"}
    assert out.model["trained"] is True


def test_optional_outputs_are_absent_unless_asked(client, cloud):
    points, camera = cloud
    out = client.detect(points[:5000], camera_position=camera, num_centers=1, min_quality=0.0, top_k=1)
    assert out.coefficient_matrix() is None and out.point_quality_array() is None
    assert out.cloud_points_array() is None


def test_a_nan_point_is_a_422_naming_the_field(client):
    points = np.full((10, 3), 0.1)
    points[3, 2] = np.nan
    with pytest.raises(APIStatusError) as err:
        client.detect(points)
    assert err.value.status_code == 422 and "points" in str(err.value)
    assert isinstance(err.value, APIError)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"num_centers": 0}, "num_centers"), ({"colour": "red"}, "colour"), ({"top_k": 5000}, "top_k")],
)
def test_bad_options_are_422s_naming_the_field(client, kwargs, field):
    with pytest.raises(APIStatusError) as err:
        client.detect([[0.1, 0.1, 0.1]], **kwargs)
    assert err.value.status_code == 422 and field in err.value.detail


def test_an_unreachable_service_is_a_connection_error():
    with OrbitGraspClient(base_url="http://127.0.0.1:9", timeout=2) as c, pytest.raises(APIConnectionError):
        c.detect([[0.1, 0.1, 0.1]])


def test_request_body_is_exact_and_only_carries_given_options():
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["path"] = request.url.path
        seen["body"] = request.content.decode()
        return httpx.Response(200, json={"grasps": [], "timing": {}, "model": {"name": "m"}})

    points = np.random.default_rng(0).uniform(0, 0.3, (50, 3)).astype(np.float32)
    points[0, 0] = np.nan
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler))
    out = c.detect(points, camera_position=(0.5, 0.1, 0.4), top_k=7, table_height=0.05)
    assert seen["path"] == "/v1/grasps" and out.grasps == [] and out.pose_matrices().shape == (0, 4, 4)
    body = json.loads(seen["body"])  # the stdlib parser accepts the NaN token
    assert set(body) == {"points", "camera_position", "top_k", "table_height"}
    sent = np.asarray(body["points"], dtype=np.float32)
    assert np.array_equal(sent[1:], points[1:]) and np.isnan(sent[0, 0])  # float32 round-trips


def test_server_errors_keep_the_status_and_request_id():
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(503, json={"detail": "warming up"}, headers={"x-request-id": "abc"})

    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler))
    with pytest.raises(APIStatusError) as err:
        c.detect([[0.1, 0.1, 0.1]])
    assert err.value.status_code == 503 and err.value.request_id == "abc"
    assert err.value.detail == "warming up"
