"""The Ray Serve deployment of the same predictor, on a local Ray instance (the `ray` extra)."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from conftest import free_port

from orbitgrasp.model.synthetic import synthetic_depth_scene

ray = pytest.importorskip("ray")
serve = pytest.importorskip("ray.serve")


@pytest.fixture(scope="module")
def deployment():
    from orbitgrasp.service.ray_serve import build

    port = free_port()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        handle = serve.run(build({"warm_up": False, "token": "ray-token"}), route_prefix="/")
        yield f"http://127.0.0.1:{port}", handle
    finally:
        serve.shutdown()
        ray.shutdown()


def test_ray_serve_answers_like_the_service(deployment, server_url):
    url, handle = deployment
    scene = synthetic_depth_scene(seed=1)
    points = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:8000]]
    params = {"num_centers": 1, "min_quality": 0.0, "table_height": 0.05,
              "camera_position": ",".join(repr(float(v)) for v in scene.camera_position)}
    body = np.ascontiguousarray(points, "<f4").tobytes()
    headers = {"content-type": "application/octet-stream"}
    assert httpx.post(f"{url}/v1/grasps", params=params, content=body, headers=headers).status_code == 401
    auth = {**headers, "authorization": "Bearer ray-token", "x-request-id": "ray-1"}
    r = httpx.post(f"{url}/v1/grasps", params=params, content=body, headers=auth, timeout=120)
    assert r.status_code == 200, r.text
    assert r.json()["request_id"] == "ray-1" == r.headers["x-request-id"]
    local = httpx.post(f"{server_url}/v1/grasps", params=params, content=body, headers=headers, timeout=120)
    assert [g["pose"] for g in r.json()["grasps"]] == [g["pose"] for g in local.json()["grasps"]]
    bad = httpx.post(f"{url}/v1/grasps", params={"num_centers": 0}, content=body,
                     headers={**headers, "authorization": "Bearer ray-token"})
    assert bad.status_code == 422 and bad.json()["field"] == "num_centers"
    assert bad.json()["request_id"] == bad.headers["x-request-id"]
    assert httpx.get(f"{url}/healthz").json() == {"status": "ok"}
    # the deployment handle, for other Ray code
    out = handle.detect.remote(points, camera_position=scene.camera_position.tolist(), num_centers=1,
                               min_quality=0.0, table_height=0.05).result(timeout_s=120)
    assert [g["pose"] for g in out["grasps"]] == [g["pose"] for g in r.json()["grasps"]]
