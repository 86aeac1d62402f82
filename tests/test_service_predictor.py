"""The predictor behind HTTP and gRPC: dynamic batching, independent answers, one shared core.

One real server on 127.0.0.1 with gRPC beside HTTP and a long batching window (2 s), so
concurrent requests are merged whenever they overlap.
"""

from __future__ import annotations

import json
import re
import threading

import grpc
import httpx
import numpy as np
import pytest
from conftest import free_port, start_server, stop_server

from orbitgrasp.model.collision import CollisionConfig
from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.service._proto import grasps_pb2, grasps_pb2_grpc
from orbitgrasp.service.codec import options_from_query
from orbitgrasp.service.core import DetectCall, model_arguments
from orbitgrasp.service.grpc_server import options_from_proto

OPTIONS = {"num_centers": 2, "min_quality": 0.0, "top_k": 10, "table_height": 0.05}


@pytest.fixture(scope="module")
def server():
    grpc_port = free_port()
    proc, url = start_server("--grpc-port", str(grpc_port), env={"ORBITGRASP_BATCH_MAX_DELAY_MS": "2000"})
    try:
        yield url, f"127.0.0.1:{grpc_port}"
    finally:
        stop_server(proc)


@pytest.fixture(scope="module")
def clouds():
    out = []
    for seed in (5, 7):  # two scenes, two different 10k-point samples of each
        s = synthetic_depth_scene(seed=seed)
        order = np.random.default_rng(seed).permutation(len(s.points))
        out += [(s.points[order[:10000]], s.camera_position), (s.points[order[-10000:]], s.camera_position)]
    return out


def detect_http(url: str, points: np.ndarray, camera: np.ndarray, **extra) -> dict:
    params = {**OPTIONS, "camera_position": ",".join(repr(float(v)) for v in camera), **extra}
    r = httpx.post(f"{url}/v1/grasps", params=params, content=np.ascontiguousarray(points, "<f4").tobytes(),
                   headers={"content-type": "application/octet-stream"}, timeout=120)
    assert r.status_code == 200, r.text
    return r.json()


def in_parallel(*jobs):
    """Run the callables at once (released together by a barrier); their results in order."""
    barrier = threading.Barrier(len(jobs))
    results, errors = [None] * len(jobs), []

    def run(i, job):
        barrier.wait()
        try:
            results[i] = job()
        except Exception as exc:  # re-raised in the test thread
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i, j)) for i, j in enumerate(jobs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    if errors:
        raise errors[0]
    return results


def same_grasps(a: list, b: list) -> None:
    assert len(a) == len(b)
    for ga, gb in zip(a, b):
        np.testing.assert_allclose(ga["pose"], gb["pose"], atol=1e-6)
        assert abs(ga["quality"] - gb["quality"]) < 1e-6


def batch_sizes(url: str) -> tuple[float, float]:
    """(forwards with 1 request, all forwards) from /metrics."""
    text = httpx.get(f"{url}/metrics").text
    ones = float(re.search(r'^orbitgrasp_batch_size_bucket\{le="1.0"\} (\S+)$', text, re.M).group(1))
    total = float(re.search(r"^orbitgrasp_batch_size_count (\S+)$", text, re.M).group(1))
    return ones, total


def test_concurrent_clients_get_the_answers_they_get_alone(server, clouds):
    url, _ = server
    alone = [detect_http(url, p, c) for p, c in clouds]
    assert all(a["server_timing"]["batch_requests"] == 1 for a in alone)
    ones_before, total_before = batch_sizes(url)
    together = in_parallel(*[lambda p=p, c=c: detect_http(url, p, c) for p, c in clouds])
    for a, t in zip(alone, together):
        same_grasps(a["grasps"], t["grasps"])
    assert sum(len(a["grasps"]) for a in alone) >= 10
    assert max(t["server_timing"]["batch_requests"] for t in together) > 1
    ones, total = batch_sizes(url)
    assert total - total_before < len(clouds)  # fewer forwards than requests
    assert total - ones > total_before - ones_before  # a forward with more than one request


def test_grpc_answers_like_http(server, clouds):
    url, target = server
    for points, camera in clouds:  # the first cloud the model finds grasps on
        http = detect_http(url, points, camera, return_point_quality="true")
        if http["grasps"]:
            break
    with grpc.insecure_channel(target) as channel:
        stub = grasps_pb2_grpc.GraspServiceStub(channel)
        request = grasps_pb2.DetectRequest(
            cloud=grasps_pb2.Float32Array(shape=list(points.shape), data=np.ascontiguousarray(points, "<f4").tobytes()),
            camera_position=grasps_pb2.Vec3(x=camera[0], y=camera[1], z=camera[2]),
            num_centers=2, min_quality=0.0, top_k=10, table_height=0.05, return_point_quality=True,
        )
        reply, call = stub.Detect.with_call(request, metadata=(("x-request-id", "grpc-1"),), timeout=120)
        card = stub.GetModel(grasps_pb2.GetModelRequest(), timeout=10)
    grpc_grasps = [{"pose": np.reshape(g.pose, (4, 4)).tolist(), "quality": g.quality} for g in reply.grasps]
    same_grasps(http["grasps"], grpc_grasps)
    assert grpc_grasps
    quality = np.frombuffer(reply.point_quality.data, "<f4").reshape(tuple(reply.point_quality.shape))
    np.testing.assert_allclose(quality, np.array(http["point_quality"], dtype=np.float64), atol=1e-6, equal_nan=True)
    assert reply.request_id == "grpc-1" and ("x-request-id", "grpc-1") in tuple(call.initial_metadata())
    assert reply.table.source == "given" and reply.model.name == http["model"]["name"]
    assert json.loads(card.card_json) == httpx.get(f"{url}/v1/model").json()


def test_grpc_bad_input_is_invalid_argument_naming_the_field(server):
    _, target = server
    with grpc.insecure_channel(target) as channel:
        stub = grasps_pb2_grpc.GraspServiceStub(channel)
        cases = [
            (grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=[2, 3], data=b"\0" * 24), num_centers=0), "num_centers"),
            (grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=[2, 3], data=b"\0" * 20)), "cloud.data"),
            (grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=[2, 4], data=b"\0" * 32)), "cloud.shape"),
            (grasps_pb2.DetectRequest(), "cloud.shape"),
            (grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=[1, 3], data=np.full(3, np.nan, "<f4").tobytes())), "points"),
            (grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=[2, 3], data=b"\0" * 24), approach_clearance=-0.1),
             "approach_clearance", "greater than or equal to 0"),
            (grasps_pb2.DetectRequest(cloud=grasps_pb2.Float32Array(shape=[2, 3], data=b"\0" * 24), approach_clearance=0.5),
             "approach_clearance", "less than or equal to 0.3"),
        ]
        for request, field, *words in cases:
            with pytest.raises(grpc.RpcError) as info:
                stub.Detect(request, timeout=30)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert info.value.details().startswith(field), info.value.details()
            assert all(w in info.value.details() for w in words), info.value.details()


def test_grpc_and_query_options_reach_the_collision_check():
    """approach_clearance travels from either transport (and JSON) into the CollisionConfig."""
    cloud = grasps_pb2.Float32Array(shape=[2, 3], data=b"\0" * 24)
    by_grpc = options_from_proto(grasps_pb2.DetectRequest(cloud=cloud, approach_clearance=0.1))
    by_query, _ = options_from_query([("approach_clearance", "0.1"), ("gripper_palm_size", "0.05,0.2,0.06")])
    assert by_grpc.approach_clearance == by_query.approach_clearance == 0.1
    _, config = model_arguments(DetectCall(np.zeros((2, 3), np.float32), None, by_query))
    assert config.collision == CollisionConfig(palm_size=(0.05, 0.2, 0.06), approach_clearance=0.1)
    _, config = model_arguments(DetectCall(np.zeros((2, 3), np.float32), None, options_from_proto(grasps_pb2.DetectRequest())))
    assert config.collision == CollisionConfig()  # unset: the default sweep (0.05)
    off = options_from_proto(grasps_pb2.DetectRequest(collision_check=False, approach_clearance=0.1))
    assert model_arguments(DetectCall(np.zeros((2, 3), np.float32), None, off))[1].collision is None


def test_http_and_grpc_requests_share_one_forward(server, clouds):
    """Requests that overlap in the server share a forward, whichever protocol brought them.

    Both connections are opened before the requests are released together, so they reach
    the predictor within milliseconds; a request the batcher does not yet know about when
    the other is ready runs alone (by design), so a loaded machine gets five tries (three
    were not always enough on the 2-core AMD EPYC in the full suite).
    """
    url, target = server
    (p0, c0), (p1, c1) = clouds[1], clouds[2]
    request = grasps_pb2.DetectRequest(
        cloud=grasps_pb2.Float32Array(shape=list(p1.shape), data=np.ascontiguousarray(p1, "<f4").tobytes()),
        camera_position=grasps_pb2.Vec3(x=c1[0], y=c1[1], z=c1[2]),
        num_centers=2, min_quality=0.0, top_k=10, table_height=0.05,
    )
    params = {**OPTIONS, "camera_position": ",".join(repr(float(v)) for v in c0)}
    body = np.ascontiguousarray(p0, "<f4").tobytes()
    with grpc.insecure_channel(target) as channel, httpx.Client(base_url=url, timeout=120) as client:
        stub = grasps_pb2_grpc.GraspServiceStub(channel)
        stub.GetModel(grasps_pb2.GetModelRequest(), timeout=30)  # connected before the race
        assert client.get("/v1/model").status_code == 200

        def over_http():
            r = client.post("/v1/grasps", params=params, content=body,
                            headers={"content-type": "application/octet-stream"})
            assert r.status_code == 200, r.text
            return r.json()

        for _ in range(5):
            http, rpc = in_parallel(over_http, lambda: stub.Detect(request, timeout=120))
            if http["server_timing"]["batch_requests"] == 2:
                break
    assert http["server_timing"]["batch_requests"] == 2 == rpc.server_timing.batch_requests
    assert http["server_timing"]["batch_neighbourhoods"] == 4
