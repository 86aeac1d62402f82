"""Operations: request ids, structured logs, Prometheus metrics, graceful shutdown (real uvicorn)."""

from __future__ import annotations

import json
import re
import signal
import threading
import time

import httpx
import numpy as np
from conftest import server_log, start_server

from orbitgrasp.model.synthetic import synthetic_depth_scene


def test_request_ids_are_echoed_or_made(server_url):
    r = httpx.get(f"{server_url}/healthz", headers={"x-request-id": "robot-7.take-3"})
    assert r.headers["x-request-id"] == "robot-7.take-3"
    for bad in (None, "has spaces", "x" * 200):
        headers = {} if bad is None else {"x-request-id": bad}
        rid = httpx.get(f"{server_url}/healthz", headers=headers).headers["x-request-id"]
        assert re.fullmatch(r"[0-9a-f]{32}", rid)
    r = httpx.post(f"{server_url}/v1/grasps", json={"points": []}, headers={"x-request-id": "bad-1"})
    assert r.status_code == 422 and r.json()["request_id"] == "bad-1" == r.headers["x-request-id"]


def test_metrics_expose_requests_latencies_batches_and_queue(server_url):
    httpx.get(f"{server_url}/v1/model")
    text = httpx.get(f"{server_url}/metrics").text
    for name in (
        'orbitgrasp_requests_total{protocol="http",route="/v1/model",status="200"}',
        'orbitgrasp_request_duration_seconds_bucket{le="0.005",protocol="http",route="/v1/model"}',
        "orbitgrasp_batch_size_bucket",
        "orbitgrasp_batch_neighbourhoods_bucket",
        'orbitgrasp_stage_duration_seconds_count{stage="inference"}',
        "orbitgrasp_queue_depth",
        "orbitgrasp_batcher_queue_depth",
        'orbitgrasp_requests_in_flight{protocol="http"}',
        'orbitgrasp_model_info{device="cpu"',
    ):
        assert name in text, name
    assert "route=\"/no-such\"" not in text  # unmatched paths share one label
    httpx.get(f"{server_url}/no-such")
    assert 'route="unmatched"' in httpx.get(f"{server_url}/metrics").text


def test_sigterm_drains_the_request_in_flight():
    scene = synthetic_depth_scene(seed=1)
    points = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:20000]]
    proc, url = start_server(env={"ORBITGRASP_WARM_UP": "false"})
    try:
        answer = {}

        def slow_request():
            answer["r"] = httpx.post(
                f"{url}/v1/grasps",
                params={"num_centers": 6, "min_quality": 0.0, "table_height": 0.05,
                        "camera_position": ",".join(map(str, scene.camera_position))},
                content=np.ascontiguousarray(points, "<f4").tobytes(),
                headers={"content-type": "application/octet-stream", "x-request-id": "drain-me"},
                timeout=120,
            )

        thread = threading.Thread(target=slow_request)
        thread.start()
        deadline = time.monotonic() + 30
        while "orbitgrasp_queue_depth 1.0" not in httpx.get(f"{url}/metrics").text:
            assert time.monotonic() < deadline, "the request never reached the predictor"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        thread.join(timeout=120)
        # uvicorn re-raises the signal once it has shut down cleanly
        assert proc.wait(timeout=60) in (0, -signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()
    r = answer["r"]
    assert r.status_code == 200, r.text
    assert r.json()["request_id"] == "drain-me" and r.json()["server_timing"]["batch_neighbourhoods"] == 6
    records = [json.loads(line) for line in server_log(proc).splitlines() if line.startswith("{")]
    messages = [rec["msg"] for rec in records]
    access = [i for i, rec in enumerate(records) if rec.get("request_id") == "drain-me" and rec.get("path") == "/v1/grasps"]
    assert access and records[access[0]]["status"] == 200 and records[access[0]]["duration_ms"] > 0
    shutdown = messages.index("Shutting down")
    assert shutdown < access[0] < messages.index("predictor closed")  # answered after SIGTERM, before the close
    assert all({"ts", "level", "logger", "msg", "request_id"} <= set(rec) for rec in records)
