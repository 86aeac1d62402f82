"""Limits and security on a real server with tight settings: token, body and point limits,
slow bodies, a full queue (503 with Retry-After, never a hang) and CORS."""

from __future__ import annotations

import json
import re
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from conftest import start_server, stop_server

from orbitgrasp.model.synthetic import synthetic_depth_scene

TOKEN = "s3cret-token"
AUTH = {"authorization": f"Bearer {TOKEN}"}
ORIGIN = "https://lab.example"


@pytest.fixture(scope="module")
def strict():
    env = {
        "ORBITGRASP_TOKEN": TOKEN,
        "ORBITGRASP_MAX_POINTS": "15000",
        "ORBITGRASP_MAX_BODY_BYTES": "400000",
        "ORBITGRASP_BODY_TIMEOUT_S": "1",
        "ORBITGRASP_QUEUE_SIZE": "2",
        "ORBITGRASP_BATCH_MAX_SIZE": "1",
        "ORBITGRASP_RETRY_AFTER_S": "2",
        "ORBITGRASP_CORS_ORIGINS": json.dumps([ORIGIN]),
        "ORBITGRASP_WARM_UP": "false",
    }
    proc, url = start_server(env=env)
    try:
        yield url
    finally:
        stop_server(proc)


@pytest.fixture(scope="module")
def cloud():
    s = synthetic_depth_scene(seed=2)
    keep = np.random.default_rng(2).permutation(len(s.points))[:10000]
    return s.points[keep], s.camera_position


def binary(url, points, *, headers=AUTH, **params) -> httpx.Response:
    return httpx.post(f"{url}/v1/grasps", content=np.ascontiguousarray(points, "<f4").tobytes(), params=params,
                      headers={"content-type": "application/octet-stream", **headers}, timeout=60)


def test_a_token_guards_every_api_route_but_the_probes(strict, cloud):
    points, _ = cloud
    for headers in ({}, {"authorization": "Bearer wrong"}, {"authorization": f"Basic {TOKEN}"}):
        r = binary(strict, points[:100], headers=headers)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", r.text
        assert r.json()["field"] == "authorization"
        assert httpx.get(f"{strict}/v1/model", headers=headers).status_code == 401
        assert httpx.get(f"{strict}/metrics", headers=headers).status_code == 401
        for docs in ("/openapi.json", "/docs", "/redoc"):
            assert httpx.get(f"{strict}{docs}", headers=headers).status_code == 401, docs
    for docs in ("/openapi.json", "/docs", "/redoc"):
        assert httpx.get(f"{strict}{docs}", headers=AUTH).status_code == 200, docs
    assert httpx.get(f"{strict}/openapi.json", headers=AUTH).json()["info"]["title"] == "OrbitGrasp"
    assert httpx.get(f"{strict}/healthz").status_code == 200
    assert httpx.get(f"{strict}/readyz").status_code == 200
    assert httpx.get(f"{strict}/v1/model", headers=AUTH).status_code == 200
    assert binary(strict, points, num_centers=1, table_height=0.05).status_code == 200


def test_too_many_points_and_too_large_bodies_are_refused(strict, cloud):
    points, _ = cloud
    many = np.concatenate([points, points])  # 20000 > 15000
    r = binary(strict, many)
    assert r.status_code == 422 and r.json()["field"] == "points"
    assert "15000" in r.json()["detail"] and "max_points" in r.json()["detail"]
    r = httpx.post(f"{strict}/v1/grasps", json={"points": many.tolist()}, headers=AUTH, timeout=60)
    assert r.status_code == 413 and "400000" in r.json()["detail"] and "max_body_bytes" in r.json()["detail"]

    def chunks():  # no content-length: the limit applies while reading
        for _ in range(50):
            yield b"\0" * 12000

    r = httpx.post(f"{strict}/v1/grasps", content=chunks(), headers={"content-type": "application/octet-stream", **AUTH})
    assert r.status_code == 413


def _length(head: bytes) -> int:
    found = re.search(rb"content-length: (\d+)", head, re.I)
    return int(found.group(1)) if found else 0


def test_a_body_that_never_arrives_is_a_408_not_a_hang(strict):
    host, port = strict.removeprefix("http://").split(":")
    start = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(
            b"POST /v1/grasps HTTP/1.1\r\nHost: test\r\nContent-Type: application/octet-stream\r\n"
            b"Content-Length: 1200\r\nAuthorization: Bearer " + TOKEN.encode() + b"\r\n\r\n" + b"\0" * 24
        )
        answer = b""
        while b"\r\n\r\n" not in answer or len(answer.split(b"\r\n\r\n", 1)[1]) < _length(answer):
            chunk = s.recv(4096)
            if not chunk:
                break
            answer += chunk
        answer = answer.decode("latin-1")
    assert answer.startswith("HTTP/1.1 408"), answer
    assert "body_timeout_s" in answer and time.monotonic() - start < 8


def test_a_full_queue_answers_503_with_retry_after(strict, cloud):
    points, camera = cloud
    cam = ",".join(repr(float(v)) for v in camera)
    start = time.monotonic()
    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(
            lambda _: binary(strict, points, num_centers=2, table_height=0.05, camera_position=cam), range(8)
        ))
    assert time.monotonic() - start < 60
    codes = sorted(r.status_code for r in answers)
    assert set(codes) == {200, 503} and codes.count(200) >= 2, codes
    for r in answers:
        if r.status_code == 503:
            assert r.headers["retry-after"] == "2" and "queue_size" in r.json()["detail"]
    metrics = httpx.get(f"{strict}/metrics", headers=AUTH).text
    rejected = float(re.search(r'^orbitgrasp_rejected_total\{reason="overload"\} (\S+)$', metrics, re.M).group(1))
    assert rejected == codes.count(503)
    assert re.search(r"^orbitgrasp_queue_depth 0.0$", metrics, re.M)
    assert binary(strict, points, num_centers=1, table_height=0.05).status_code == 200  # served again


def test_cors_only_for_configured_origins(strict, server_url):
    preflight = {"origin": ORIGIN, "access-control-request-method": "POST",
                 "access-control-request-headers": "content-type,authorization"}
    r = httpx.options(f"{strict}/v1/grasps", headers=preflight)
    assert r.status_code == 200 and r.headers["access-control-allow-origin"] == ORIGIN
    r = httpx.options(f"{strict}/v1/grasps", headers={**preflight, "origin": "https://elsewhere.example"})
    assert "access-control-allow-origin" not in r.headers
    # the default server has CORS off: no CORS headers at all
    r = httpx.options(f"{server_url}/v1/grasps", headers=preflight)
    assert "access-control-allow-origin" not in r.headers
    r = httpx.get(f"{server_url}/healthz", headers={"origin": ORIGIN})
    assert "access-control-allow-origin" not in r.headers
