"""A service that cannot be wedged, on a real server on 127.0.0.1 (gRPC beside HTTP).

A cancelled call (gRPC deadline, HTTP client gone, the caller's X-Request-Timeout) leaves
the service serving; bodies are bounded before they are parsed; JSON numbers are strict;
internal errors are 500s; trickled headers are cut off; shutdown answers what is left
with the JSON 503 within the setting.
"""

from __future__ import annotations

import logging
import re
import signal
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import grpc
import httpx
import numpy as np
import orjson
import pytest
from conftest import start_server, stop_server

from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.service._proto import grasps_pb2, grasps_pb2_grpc
from orbitgrasp.service.errors import as_service_error

#: Options that make a detection slow (the most neighbourhoods the API allows).
SLOW = {"num_centers": 64, "min_quality": 0.0, "table_height": 0.05}
QUICK = {"num_centers": 1, "min_quality": 0.0, "table_height": 0.05}


@pytest.fixture(scope="module")
def cloud():
    s = synthetic_depth_scene(seed=4)
    keep = np.random.default_rng(4).permutation(len(s.points))[:10000]
    return np.ascontiguousarray(s.points[keep], "<f4")


@pytest.fixture(scope="module")
def server():
    from conftest import free_port

    grpc_port = free_port()
    env = {"ORBITGRASP_HEADER_TIMEOUT_S": "1", "ORBITGRASP_MAX_INFLIGHT_BODY_BYTES": str(40 << 20)}
    proc, url = start_server("--grpc-port", str(grpc_port), env=env)
    try:
        yield url, f"127.0.0.1:{grpc_port}"
    finally:
        stop_server(proc)


def post(url, points, *, timeout=120.0, headers=None, **params) -> httpx.Response:
    return httpx.post(f"{url}/v1/grasps", content=points.tobytes(), params=params, timeout=timeout,
                      headers={"content-type": "application/octet-stream", **(headers or {})})


def grpc_request(points, **options):
    return grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=list(points.shape), data=points.tobytes()),
                                    **options)


def rejected(url: str, reason: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    m = re.search(rf'^orbitgrasp_rejected_total\{{reason="{reason}"\}} (\S+)$', text, re.M)
    return float(m.group(1)) if m else 0.0


def assert_serving(url: str, target: str, points) -> None:
    assert httpx.get(f"{url}/readyz").status_code == 200
    r = post(url, points, **QUICK)
    assert r.status_code == 200, r.text
    with grpc.insecure_channel(target) as channel:
        reply = grasps_pb2_grpc.GraspServiceStub(channel).Detect(grpc_request(points, **QUICK), timeout=120)
    assert reply.model.name


def test_grpc_calls_past_their_deadline_leave_the_service_serving(server, cloud):
    url, target = server
    with grpc.insecure_channel(target) as channel:
        stub = grasps_pb2_grpc.GraspServiceStub(channel)
        for _ in range(2):
            with pytest.raises(grpc.RpcError) as info:
                stub.Detect(grpc_request(cloud, **SLOW), timeout=0.5)
            assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert_serving(url, target, cloud)


def test_an_http_client_that_goes_away_abandons_its_request(server, cloud):
    url, target = server
    before = rejected(url, "client_gone")
    with pytest.raises(httpx.ReadTimeout):
        post(url, cloud, timeout=0.5, **SLOW)
    deadline = time.monotonic() + 30
    while rejected(url, "client_gone") <= before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert rejected(url, "client_gone") == before + 1
    assert_serving(url, target, cloud)


def test_the_callers_deadline_is_a_503_naming_it(server, cloud):
    url, target = server
    r = post(url, cloud, headers={"x-request-timeout": "0.3"}, **SLOW)
    assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
    body = r.json()
    assert body["field"] == "x-request-timeout" and "0.3 s" in body["detail"], body
    for bad in ("soon", "0", "-1", "nan"):
        r = post(url, cloud[:10], headers={"x-request-timeout": bad}, **QUICK)
        assert r.status_code == 422 and r.json()["field"] == "x-request-timeout", r.text
    assert_serving(url, target, cloud)


def test_json_numbers_are_strict_and_invalid_json_names_the_body(server):
    url, _ = server
    for value in ('"0.1"', "true", "null"):
        r = httpx.post(f"{url}/v1/grasps", content=f'{{"points": [[{value}, 0.2, 0.3]]}}',
                       headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["field"] == "points.0.0", (value, r.text)
    r = httpx.post(f"{url}/v1/grasps", content=b'{"points": [[0.1, 0.2', headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "body", r.text
    r = httpx.post(f"{url}/v1/grasps", content=b'{"points": [[0.1, 0.2, 0.3]], "num_centers": "2"}',
                   headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "num_centers", r.text


def test_an_oversized_json_cloud_is_refused_before_it_is_parsed(server):
    url, _ = server
    n = 4_000_000  # 32 MB of JSON, under the body limit, 10x the point limit
    body = b'{"points": [' + b"[0,0,0]," * (n - 1) + b"[0,0,0]]}"
    r = httpx.post(f"{url}/v1/grasps", content=body, headers={"content-type": "application/json"}, timeout=60)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == "points" and "400000" in r.json()["detail"] and "max_points" in r.json()["detail"]
    assert httpx.get(f"{url}/healthz").status_code == 200


def test_bodies_beyond_the_in_flight_budget_get_503(server, cloud):
    url, _ = server
    host, port = url.removeprefix("http://").split(":")
    held = socket.create_connection((host, int(port)))
    try:  # a 30 MB body announced and not sent: its bytes are reserved
        held.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\ncontent-type: application/octet-stream\r\n"
                     b"content-length: 30000000\r\n\r\n" + b"\0" * 1200)
        time.sleep(0.5)
        big = np.zeros((2_000_000, 3), "<f4")  # 24 MB: 30 + 24 > 40 MiB
        r = post(url, big, **QUICK)
        assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
        assert "max_inflight_body_bytes" in r.json()["detail"]
        assert post(url, cloud, **QUICK).status_code == 200  # small bodies still fit
    finally:
        held.close()
    time.sleep(0.3)
    assert post(url, cloud, **QUICK).status_code == 200  # the reservation was given back


def test_a_connection_that_trickles_its_headers_is_closed(server):
    url, _ = server
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port))) as s:
        s.sendall(b"POST /v1/grasps HTTP/1.1\r\nHost: x\r\n")
        s.settimeout(15)
        start = time.monotonic()
        for _ in range(30):  # one byte every 0.2 s, never ending the headers
            try:
                s.sendall(b"X")
            except OSError:
                break
            time.sleep(0.2)
        try:
            data = s.recv(1024)
        except (ConnectionResetError, TimeoutError):
            data = b""
        assert data == b"" and time.monotonic() - start < 10


def test_internal_errors_are_500s_with_the_request_id_and_a_traceback(cloud, caplog):
    from fastapi.testclient import TestClient

    from orbitgrasp.service.main import create_app
    from orbitgrasp.service.settings import Settings

    assert as_service_error(ValueError("deep in the model")) is None  # not the caller's fault
    app = create_app(Settings(warm_up=False))
    with TestClient(app, raise_server_exceptions=False) as client:
        def broken(*args, **kwargs):
            raise ValueError("a bug deep in the model")

        app.state.predictor.detector.finish = broken
        with caplog.at_level(logging.ERROR, logger="orbitgrasp.service"):
            r = client.post("/v1/grasps", content=cloud.tobytes(), params=QUICK,
                            headers={"content-type": "application/octet-stream", "x-request-id": "req-500"})
        assert r.status_code == 500, r.text
        assert r.json()["request_id"] == "req-500" and "req-500" in r.json()["detail"]
        assert any(rec.exc_info and "a bug deep in the model" in str(rec.exc_info[1]) for rec in caplog.records)
        r = client.post("/v1/grasps", content=orjson.dumps({"points": [[0, 0, 0]] * 3, "num_centers": 0}))
        assert r.status_code == 422 and r.json()["field"] == "num_centers"  # bad input is still a 4xx


def test_shutdown_answers_what_is_left_with_503_within_the_setting(cloud):
    proc, url = start_server(env={"ORBITGRASP_GRACEFUL_SHUTDOWN_S": "3", "ORBITGRASP_BATCH_MAX_SIZE": "1"})
    try:
        with ThreadPoolExecutor(4) as pool:
            futures = [pool.submit(post, url, cloud, **SLOW) for _ in range(4)]
            time.sleep(1.5)
            start = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            responses = [f.result(timeout=60) for f in futures]
            proc.wait(timeout=30)
            took = time.monotonic() - start
    finally:
        if proc.poll() is None:
            stop_server(proc)
    statuses = [r.status_code for r in responses]
    assert set(statuses) <= {200, 503}, [(r.status_code, r.text[:100]) for r in responses]
    assert 503 in statuses
    for r in responses:
        if r.status_code == 503:
            assert r.headers["content-type"] == "application/json" and r.headers["retry-after"]
            assert "shutting down" in r.json()["detail"]
    assert took < 3 + 2.5, took
