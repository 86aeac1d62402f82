"""POST /v1/grasps against a real uvicorn server on 127.0.0.1 serving the default model."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from orbitgrasp.model.benchmarks._synthetic import synthetic_depth_scene


@pytest.fixture(scope="module")
def cloud():
    scene = synthetic_depth_scene(seed=1)
    keep = np.random.default_rng(0).permutation(len(scene.points))[:20000]
    return scene.points[keep], scene.camera_position


def test_grasps_for_a_scene_cloud(server_url, cloud):
    points, camera = cloud
    body = {"points": points.tolist(), "camera_position": camera.tolist(), "num_centers": 4,
            "min_quality": 0.0, "top_k": 5, "table_height": 0.05, "return_point_quality": True}
    r = httpx.post(f"{server_url}/v1/grasps", json=body, timeout=120)
    assert r.status_code == 200, r.text
    out = r.json()
    assert 1 <= len(out["grasps"]) <= 5
    qualities = [g["quality"] for g in out["grasps"]]
    assert qualities == sorted(qualities, reverse=True)
    for g in out["grasps"]:
        pose = np.array(g["pose"])
        assert pose.shape == (4, 4) and np.allclose(pose[3], [0, 0, 0, 1])
        assert np.isclose(np.linalg.det(pose[:3, :3]), 1.0, atol=1e-6)
        assert np.allclose(pose[:3, 3], g["position"])
        assert np.allclose(pose[:3, 1], g["normal"], atol=1e-5)
        assert np.isclose(np.linalg.norm(g["quaternion_xyzw"]), 1.0)
    assert set(out["timing"]) == {"preprocess", "inference", "postprocess"}
    assert out["model"]["trained"] is False  # the untrained placeholder says so
    assert len(out["point_quality"]) == len(out["cloud_points"])


@pytest.mark.parametrize(
    "body, field",
    [
        ({"points": [[0.1, 0.1, float("nan")]] * 10}, "points"),
        ({"points": []}, "points"),
        ({"points": [[0.1, 0.2]]}, "points"),
        ({"points": [[0.1, 0.1, 0.1]], "colour": "red"}, "colour"),
        ({"points": [[0.1, 0.1, 0.1]], "num_centers": 0}, "num_centers"),
        ({"points": [[0.1, 0.1, 0.1]] * 3, "normals": [[0, 0, 1.0]]}, "normals"),
    ],
)
def test_bad_input_is_a_422_naming_the_field(server_url, body, field):
    # json.dumps writes NaN as the bare token NaN, as some clients do.
    r = httpx.post(f"{server_url}/v1/grasps", content=json.dumps(body), timeout=30,
                   headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in r.text


def test_malformed_json_is_a_422(server_url):
    r = httpx.post(f"{server_url}/v1/grasps", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
