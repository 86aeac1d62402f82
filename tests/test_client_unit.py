"""The client against a mock transport: wire formats, retries, timeouts, error mapping.

No network and no real sleeping: the retry policy's sleep functions record the delays.
"""

from __future__ import annotations

import asyncio
import base64
import json

import httpx
import numpy as np
import pytest

from orbitgrasp_client import (
    APIConnectionError,
    APIError,
    APIResponseValidationError,
    APIStatusError,
    APITimeoutError,
    AsyncOrbitGraspClient,
    AuthenticationError,
    BadRequestError,
    InternalServerError,
    NotFoundError,
    OrbitGraspClient,
    PayloadTooLargeError,
    RetryPolicy,
    ServiceUnavailableError,
    UnprocessableEntityError,
)
from orbitgrasp_client._constants import BINARY_MIN_POINTS
from orbitgrasp_client._retry import parse_retry_after
from orbitgrasp_client._wire import detect_body, query_parameters

POSE = np.eye(4)
POSE[:3, 3] = (0.1, 0.2, 0.05)
GRASP = {
    "pose": POSE.tolist(), "position": [0.1, 0.2, 0.05], "quaternion_xyzw": [0, 0, 0, 1],
    "width": 0.08, "quality": 0.9, "contact": [0.1, 0.16, 0.05], "normal": [0, 1, 0],
}  # fmt: skip
ANSWER = {"grasps": [GRASP], "timing": {"preprocess": 0.1}, "model": {"name": "m"}, "request_id": "r1"}


class Recorder:
    """Sleep functions that record the delays instead of waiting."""

    def __init__(self) -> None:
        self.delays: list[float] = []

    def sleep(self, seconds: float) -> None:
        self.delays.append(seconds)

    async def async_sleep(self, seconds: float) -> None:
        self.delays.append(seconds)


def policy(rec: Recorder, **kw) -> RetryPolicy:
    return RetryPolicy(sleep=rec.sleep, async_sleep=rec.async_sleep, random=lambda: 0.0, **kw)


def scripted(*outcomes):
    """A handler answering with each outcome in turn (an exception class is raised)."""
    seen: list[httpx.Request] = []
    it = iter(outcomes)

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        out = next(it)
        if isinstance(out, type) and issubclass(out, Exception):
            raise out("scripted", request=request)
        return out

    return handler, seen


def cloud(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 0.3, (n, 3)).astype(np.float32)


# --------------------------------------------------------------------------- wire formats


def test_auto_sends_large_clouds_as_float32_with_options_in_the_query():
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["request"] = request
        return httpx.Response(200, json=ANSWER)

    pts = cloud(BINARY_MIN_POINTS)
    with OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler)) as c:
        out = c.detect(pts, camera_position=np.array([0.5, 0.1, 0.6]), num_centers=3, min_quality=0.25,
                       table_height=np.float32(0.05), collision_check=True,
                       workspace={"lower": (0, 0, 0), "upper": (0.3, 0.3, 0.3)},
                       nms={"translation": 0.02}, gripper={"max_opening": 0.085})
    r = seen["request"]
    assert r.headers["content-type"] == "application/octet-stream" and r.url.path == "/v1/grasps"
    assert np.array_equal(np.frombuffer(r.content, "<f4").reshape(-1, 3), pts)
    q = dict(r.url.params)
    assert q == {
        "camera_position": "0.5,0.1,0.6", "num_centers": "3", "min_quality": "0.25",
        "table_height": repr(float(np.float32(0.05))), "collision_check": "true",
        "workspace": "0,0,0,0.3,0.3,0.3", "nms_translation": "0.02", "gripper_max_opening": "0.085",
    }  # fmt: skip
    assert out.grasps[0].quality == 0.9 and out.request_id == "r1"


def test_small_clouds_go_as_json_and_formats_can_be_forced():
    small = cloud(10)
    assert detect_body(small, None, {}, "auto").content_type == "application/json"
    assert detect_body(small, None, {}, "binary").content_type == "application/octet-stream"
    big = cloud(BINARY_MIN_POINTS)
    assert detect_body(big, None, {}, "json").content_type == "application/json"
    with pytest.raises(ValueError, match="wire_format"):
        detect_body(small, None, {}, "npy")
    with pytest.raises(ValueError, match="wire_format"):
        OrbitGraspClient(wire_format="xml")


def test_normals_travel_as_six_columns():
    pts = cloud(50)
    nrm = np.tile(np.float32([0, 0, 1]), (50, 1))
    body = detect_body(pts, nrm, {"top_k": 5}, "binary")
    assert body.params == {"top_k": "5", "columns": "6"}
    rows = np.frombuffer(body.content, "<f4").reshape(-1, 6)
    assert np.array_equal(rows[:, :3], pts) and np.array_equal(rows[:, 3:], nrm)
    payload = json.loads(detect_body(pts, nrm, {}, "json").content)
    assert np.array_equal(np.float32(payload["normals"]), nrm)


def test_both_formats_carry_the_same_float32_values():
    """What the service reads (it converts JSON numbers to float32) is the same bytes."""
    pts64 = np.random.default_rng(1).uniform(-1, 1, (200, 3))  # float64 input: rounded once
    for pts in (pts64.astype(np.float32), pts64):
        binary = np.frombuffer(detect_body(pts, None, {}, "binary").content, "<f4").reshape(-1, 3)
        from_json = np.asarray(json.loads(detect_body(pts, None, {}, "json").content)["points"]).astype(np.float32)
        assert np.array_equal(binary, from_json)
    opts = {"camera_position": np.float32([0.1, 0.2, 0.3]), "min_quality": np.float32(0.3)}
    query = query_parameters(opts)
    payload = json.loads(detect_body(pts64, None, opts, "json").content)
    assert [float(v) for v in query["camera_position"].split(",")] == payload["camera_position"]
    assert float(query["min_quality"]) == payload["min_quality"]


def test_approach_clearance_travels_in_the_query_and_the_json_body(tmp_path, monkeypatch):
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json=ANSWER)

    transport = httpx.MockTransport(handler)
    with OrbitGraspClient(base_url="http://test", transport=transport) as c:
        c.detect(cloud(BINARY_MIN_POINTS), collision_check=True, approach_clearance=0.1)
        c.detect(cloud(10), approach_clearance=np.float32(0.0))
        c.detect(cloud(10), approach_clearance=None)  # None: the service's default

    async def main():
        async with AsyncOrbitGraspClient(base_url="http://test", transport=transport) as c:
            await c.detect(cloud(10), approach_clearance=0.15)

    asyncio.run(main())
    assert dict(seen[0].url.params) == {"collision_check": "true", "approach_clearance": "0.1"}
    assert json.loads(seen[1].content)["approach_clearance"] == 0.0 and not seen[1].url.params
    assert "approach_clearance" not in json.loads(seen[2].content)
    assert json.loads(seen[3].content)["approach_clearance"] == 0.15

    # the command line: --approach-clearance
    from orbitgrasp_client import cli

    monkeypatch.setattr(cli, "OrbitGraspClient", lambda **kw: OrbitGraspClient(**kw, transport=transport))
    path = tmp_path / "cloud.npy"
    np.save(path, cloud(10))
    assert cli.main(["--url", "http://test", "detect", str(path), "--approach-clearance", "0.1"]) == 0
    assert json.loads(seen[4].content)["approach_clearance"] == 0.1
    assert cli.main(["--url", "http://test", "detect", str(path)]) == 0
    assert "approach_clearance" not in json.loads(seen[5].content)


def test_query_flattening_of_targets_and_boxes():
    assert query_parameters({"target": {"indices": np.array([3, 4, 5])}}) == {"target_indices": "3,4,5"}
    box = {"box": {"lower": [0, 0, 0.05], "upper": [0.1, 0.1, 0.2]}}
    assert query_parameters({"target": box}) == {"target_box": "0.0,0.0,0.05,0.1,0.1,0.2"}
    assert query_parameters({"gripper": {"finger_box": (0.02, 0.01, 0.09), "palm_size": None}}) == {
        "gripper_finger_box": "0.02,0.01,0.09"
    }
    assert query_parameters({"table_collision": False, "array_format": "base64"}) == {
        "table_collision": "false", "array_format": "base64",
    }  # fmt: skip


def test_per_point_arrays_are_requested_and_decoded_as_base64():
    seen = {}
    m = 30
    coeffs = np.random.default_rng(0).normal(size=(m, 9)).astype("<f4")
    coeffs[::3] = np.nan
    quality = np.where(np.isnan(coeffs[:, 0]), np.nan, 0.5).astype("<f4")
    pts = cloud(m)

    def b64(a):
        return {"dtype": "<f4", "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode()}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["body"] = json.loads(request.content)
        return httpx.Response(200, json={**ANSWER, "cloud_points": b64(pts), "coefficients": b64(coeffs),
                                         "point_quality": b64(quality)})

    with OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler)) as c:
        out = c.detect(pts, return_coefficients=True, return_point_quality=True)
    assert seen["body"]["array_format"] == "base64"
    assert np.array_equal(out.cloud_points_array(), pts.astype(np.float64))
    assert np.array_equal(out.coefficient_matrix(), coeffs.astype(np.float64), equal_nan=True)
    assert np.array_equal(out.point_quality_array(), quality.astype(np.float64), equal_nan=True)
    assert detect_body(pts, None, {"return_point_quality": True, "array_format": "list"}, "json").content.count(
        b'"array_format":"list"') == 1


def test_bad_shapes_are_refused_before_sending():
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(lambda r: httpx.Response(500)))
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        c.detect(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="normals"):
        c.detect(np.zeros((5, 3)), normals=np.zeros((4, 3)))


def test_settings_from_the_environment(monkeypatch):
    seen = {}

    def handler(request: httpx.Request) -> httpx.Response:
        seen["url"], seen["auth"] = str(request.url), request.headers.get("authorization")
        return httpx.Response(200, json={"status": "ok"})

    monkeypatch.setenv("ORBITGRASP_URL", "http://grasps.example:9000/")
    monkeypatch.setenv("ORBITGRASP_TOKEN", "s3cret")
    with OrbitGraspClient(transport=httpx.MockTransport(handler)) as c:
        assert c.base_url == "http://grasps.example:9000" and c.health() == {"status": "ok"}
    assert seen == {"url": "http://grasps.example:9000/healthz", "auth": "Bearer s3cret"}
    with OrbitGraspClient(base_url="http://other", token="t2", transport=httpx.MockTransport(handler)) as c:
        c.health()
    assert seen == {"url": "http://other/healthz", "auth": "Bearer t2"}
    monkeypatch.delenv("ORBITGRASP_TOKEN")
    with OrbitGraspClient(transport=httpx.MockTransport(handler)) as c:
        c.health()
    assert seen["auth"] is None
    assert "max_retries=2" in repr(c)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "status, cls",
    [(400, BadRequestError), (401, AuthenticationError), (404, NotFoundError), (408, APIStatusError),
     (413, PayloadTooLargeError), (415, APIStatusError), (422, UnprocessableEntityError),
     (500, InternalServerError), (503, ServiceUnavailableError)],
)  # fmt: skip
def test_statuses_map_to_the_hierarchy(status, cls):
    body = {"detail": "points: too many", "field": "points", "request_id": "abc"}
    handler, _ = scripted(httpx.Response(status, json=body, headers={"x-request-id": "abc"}))
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), max_retries=0)
    with pytest.raises(cls) as err:
        c.detect(cloud(5))
    e = err.value
    assert type(e) is cls and isinstance(e, APIStatusError) and isinstance(e, APIError)
    assert e.status_code == status and e.request_id == "abc" and e.field == "points"
    assert e.detail == "points: too many (field: points)" and str(e).startswith(f"{status}: ")


def test_error_bodies_that_are_not_the_service_s():
    handler, _ = scripted(httpx.Response(502, text="<html>bad gateway</html>"),
                          httpx.Response(422, json={"detail": [{"loc": ["body", "top_k"], "msg": "too big"}]}))
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler))
    with pytest.raises(InternalServerError, match="bad gateway"):
        c.health()
    with pytest.raises(UnprocessableEntityError, match="top_k: too big"):
        c.health()


def test_a_success_with_a_wrong_body_is_a_response_validation_error():
    handler, _ = scripted(httpx.Response(200, text="not json"), httpx.Response(200, json={"grasps": "x"}))
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler))
    with pytest.raises(APIResponseValidationError):
        c.health()
    with pytest.raises(APIResponseValidationError):
        c.detect(cloud(5))


# --------------------------------------------------------------------------- retries


def test_503_is_retried_honouring_retry_after_then_succeeds():
    rec = Recorder()
    handler, seen = scripted(
        httpx.Response(503, json={"detail": "full"}, headers={"Retry-After": "3"}),
        httpx.Response(503, json={"detail": "full"}),
        httpx.Response(200, json=ANSWER),
    )
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), retry_policy=policy(rec))
    out = c.detect(cloud(2000))
    assert len(out.grasps) == 1 and len(seen) == 3
    assert rec.delays == [3.0, 1.0]  # Retry-After, then the backoff of the 2nd retry (0.5 * 2)
    assert seen[0].content == seen[2].content  # the same body each time


def test_connect_errors_are_retried_with_exponential_backoff_then_raised():
    rec = Recorder()
    handler, seen = scripted(httpx.ConnectError, httpx.ConnectTimeout, httpx.ConnectError, httpx.ConnectError)
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler),
                         retry_policy=policy(rec), max_retries=3)
    with pytest.raises(APIConnectionError) as err:
        c.health()
    assert not isinstance(err.value, APITimeoutError) and len(seen) == 4
    assert rec.delays == [0.5, 1.0, 2.0]
    assert isinstance(err.value.__cause__, httpx.ConnectError)


def test_backoff_is_capped_and_jittered():
    p = RetryPolicy(initial_delay=0.5, max_delay=4.0, jitter=0.25, random=lambda: 1.0)
    assert [p.backoff(n) for n in range(5)] == [0.375, 0.75, 1.5, 3.0, 3.0]
    p0 = RetryPolicy(random=lambda: 0.0)
    assert p0.backoff(10) == 8.0
    with pytest.raises(ValueError):
        RetryPolicy(max_retries=-1)


def test_a_long_or_unreadable_retry_after_falls_back_to_the_backoff():
    p = RetryPolicy(random=lambda: 0.0, max_retry_after=10)
    for header, expected in (("3600", 0.5), ("soon", 0.5), ("0", 0.0), ("2.5", 2.5)):
        response = httpx.Response(503, headers={"Retry-After": header})
        assert p.next_delay(0, response) == expected
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:10 GMT", now=1445412480.0) == 10.0
    assert parse_retry_after(None) is None


@pytest.mark.parametrize("status", [400, 401, 404, 408, 413, 422, 429, 500, 502])
def test_other_statuses_are_never_retried(status):
    rec = Recorder()
    handler, seen = scripted(httpx.Response(status, json={"detail": "no"}), httpx.Response(200, json=ANSWER))
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), retry_policy=policy(rec))
    with pytest.raises(APIStatusError):
        c.detect(cloud(5))
    assert len(seen) == 1 and rec.delays == []


def test_read_timeouts_are_not_retried_and_are_timeout_errors():
    rec = Recorder()
    handler, seen = scripted(httpx.ReadTimeout, httpx.Response(200, json=ANSWER))
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), retry_policy=policy(rec))
    with pytest.raises(APITimeoutError, match="timeout"):
        c.detect(cloud(5))
    assert len(seen) == 1 and rec.delays == []


def test_the_last_503_is_raised_when_retries_run_out_and_max_retries_zero_disables():
    rec = Recorder()
    busy = httpx.Response(503, json={"detail": "full"}, headers={"Retry-After": "1"})
    handler, seen = scripted(busy, busy, busy)
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), retry_policy=policy(rec))
    with pytest.raises(ServiceUnavailableError) as err:
        c.detect(cloud(5))
    assert len(seen) == 3 and rec.delays == [1.0, 1.0] and err.value.retry_after == 1.0
    handler, seen = scripted(busy)
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), max_retries=0)
    with pytest.raises(ServiceUnavailableError):
        c.detect(cloud(5))
    assert len(seen) == 1


def test_ready_is_a_probe_and_is_not_retried():
    rec = Recorder()
    handler, seen = scripted(httpx.Response(503, json={"detail": "loading"}, headers={"Retry-After": "5"}))
    c = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler), retry_policy=policy(rec))
    with pytest.raises(ServiceUnavailableError):
        c.ready()
    assert len(seen) == 1 and rec.delays == []


def test_timeouts_reach_the_transport():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.extensions["timeout"])
        return httpx.Response(200, json=ANSWER)

    with OrbitGraspClient(base_url="http://test", timeout=7.0, transport=httpx.MockTransport(handler)) as c:
        c.detect(cloud(5))
        c.detect(cloud(5), timeout=2.5)
        c.health()
    assert [t["read"] for t in seen] == [7.0, 2.5, 7.0] and seen[1]["connect"] == 2.5


# --------------------------------------------------------------------------- async


def test_the_async_client_shares_formats_retries_and_errors():
    rec = Recorder()
    handler, seen = scripted(
        httpx.ConnectError,
        httpx.Response(503, json={"detail": "full"}, headers={"Retry-After": "2"}),
        httpx.Response(200, json=ANSWER),
        httpx.Response(422, json={"detail": "num_centers: too many", "field": "num_centers"}),
        httpx.Response(200, json={"status": "ok"}),
    )
    pts = cloud(3000)

    async def main():
        async with AsyncOrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler),
                                         retry_policy=policy(rec)) as c:
            out = await c.detect(pts, num_centers=4)
            with pytest.raises(UnprocessableEntityError) as err:
                await c.detect(pts, num_centers=400)
            assert err.value.field == "num_centers"
            assert await c.health() == {"status": "ok"}
            return out

    out = asyncio.run(main())
    assert len(out.grasps) == 1 and rec.delays == [0.5, 2.0] and len(seen) == 5
    sync_body = detect_body(pts, None, {"num_centers": 4}, "auto")
    assert seen[2].content == sync_body.content and dict(seen[2].url.params) == sync_body.params


def test_the_async_client_maps_connection_failures():
    async def main():
        def handler(request):
            raise httpx.ConnectError("refused", request=request)

        async with AsyncOrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler),
                                         max_retries=0) as c:
            await c.model_info()

    with pytest.raises(APIConnectionError, match="cannot reach"):
        asyncio.run(main())


# --------------------------------------------------------------------------- defaults, clouds, answers


def test_the_default_timeout_covers_a_full_frame_and_travels_as_x_request_timeout():
    from orbitgrasp_client._constants import DEFAULT_TIMEOUT_S

    assert DEFAULT_TIMEOUT_S >= 120.0
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append((request.headers.get("x-request-timeout"), request.extensions["timeout"]["read"]))
        return httpx.Response(200, json=ANSWER)

    with OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler)) as c:
        c.detect(cloud(5))
        c.detect(cloud(5), timeout=2.5)
        c.detect(cloud(5), timeout=httpx.Timeout(5.0, read=42.0))
        c.detect(cloud(5), timeout=httpx.Timeout(None))
    assert seen == [("120", 120.0), ("2.5", 2.5), ("42", 42.0), (None, None)]


class FakeOpen3dCloud:
    """What an ``open3d.geometry.PointCloud`` offers: ``.points``, ``.normals`` (sequences
    of 3-vectors that ``np.asarray`` converts) and ``has_normals()``."""

    def __init__(self, points, normals=None):
        self.points = [tuple(p) for p in points]
        self.normals = [] if normals is None else [tuple(n) for n in normals]

    def has_normals(self) -> bool:
        return len(self.normals) > 0


def test_point_cloud_objects_are_accepted_with_their_normals():
    bodies = []

    def handler(request: httpx.Request) -> httpx.Response:
        bodies.append(json.loads(request.content))
        return httpx.Response(200, json=ANSWER)

    pts = cloud(5).astype(np.float64)
    up = np.tile([0.0, 0.0, 1.0], (5, 1))
    with OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler)) as c:
        c.detect(FakeOpen3dCloud(pts))
        c.detect(FakeOpen3dCloud(pts, up))
        c.detect(FakeOpen3dCloud(pts, up), normals=-up)  # an explicit argument wins
    assert np.allclose(bodies[0]["points"], pts) and "normals" not in bodies[0]
    assert np.allclose(bodies[1]["normals"], up)
    assert np.allclose(bodies[2]["normals"], -up)


def test_normals_pointing_away_from_the_camera_are_reported():
    handler, _ = scripted(*[httpx.Response(200, json=ANSWER)] * 3)
    pts = cloud(50).astype(np.float64)
    up = np.tile([0.0, 0.0, 1.0], (50, 1))
    with OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler)) as c:
        with pytest.warns(UserWarning, match="point away from the camera"):
            out = c.detect(pts, normals=-up, camera_position=(0.1, 0.1, 1.0))
        assert len(out.warnings) == 1 and "100%" in out.warnings[0]
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert c.detect(pts, normals=up, camera_position=(0.1, 0.1, 1.0)).warnings == ()
            assert c.detect(pts, normals=-up).warnings == ()  # no camera: nothing to compare


def test_an_empty_answer_says_why_and_grasps_carry_the_object_width():
    from orbitgrasp_client import DetectResponse

    funnel = {"input_points": 3000, "points": 2800, "candidates": 3600, "approach": 1200, "table": 1100,
              "target": 1100, "quality": 0, "collision": 0, "grasps": 0, "nms": 0, "returned": 0}
    empty = DetectResponse.model_validate({**ANSWER, "grasps": [], "funnel": funnel})
    reason = empty.why_empty()
    assert "min_quality" in reason and "quality 0" in reason and "points 2800" in reason
    assert empty.funnel.empty_stage() == "quality"
    full = DetectResponse.model_validate({**ANSWER, "grasps": [{**GRASP, "object_width": 0.041}], "funnel": funnel})
    assert full.why_empty() is None and full.grasps[0].object_width == 0.041
    old = DetectResponse.model_validate({**ANSWER, "grasps": []})  # a service without the funnel
    assert old.funnel is None and "no grasps" in old.why_empty()
    assert DetectResponse.model_validate(ANSWER).grasps[0].object_width is None


def test_the_cli_reads_negative_vectors_and_a_workspace(tmp_path, monkeypatch, capsys):
    from orbitgrasp_client import cli

    np.save(tmp_path / "c.npy", cloud(20))
    sent = []

    def fake_detect(self, points, **kwargs):
        sent.append(kwargs)
        from orbitgrasp_client import DetectResponse

        return DetectResponse.model_validate(ANSWER)

    monkeypatch.setattr(OrbitGraspClient, "detect", fake_detect)
    argv = ["--url", "http://test", "detect", str(tmp_path / "c.npy"), "--camera", "-0.24,0.48,0.32",
            "--workspace", "-0.3,-0.3,0,0.3,0.3,0.4"]
    assert cli.main(argv) == 0, capsys.readouterr()
    assert sent[0]["camera_position"] == (-0.24, 0.48, 0.32)
    assert sent[0]["workspace"] == {"lower": (-0.3, -0.3, 0.0), "upper": (0.3, 0.3, 0.4)}
    assert cli.main([*argv[:4], "--camera=-0.24,0.48,0.32"]) == 0
    assert sent[1]["camera_position"] == (-0.24, 0.48, 0.32)
    with pytest.raises(SystemExit):
        cli.main([*argv[:4], "--workspace", "0,0,0,-1,1,1"])  # lower above upper
