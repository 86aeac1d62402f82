"""POST /v1/grasps with JSON against a real uvicorn server on 127.0.0.1 serving the default model."""

from __future__ import annotations

import base64
import json
import math

import httpx
import numpy as np
import pytest

from orbitgrasp.model.collision import CollisionConfig, hand_collision_counts, hand_lowest_z
from orbitgrasp.model.synthetic import synthetic_depth_scene


@pytest.fixture(scope="module")
def cloud():
    scene = synthetic_depth_scene(seed=1)
    keep = np.random.default_rng(0).permutation(len(scene.points))[:20000]
    return scene.points[keep], scene.camera_position


def post(url: str, body, **kwargs) -> httpx.Response:
    # json.dumps writes NaN as the bare token NaN, as some clients do.
    return httpx.post(f"{url}/v1/grasps", content=json.dumps(body), timeout=120,
                      headers={"content-type": "application/json", **kwargs.pop("headers", {})}, **kwargs)


def test_grasps_for_a_scene_cloud(server_url, cloud):
    points, camera = cloud
    # The answer's format is under test: without the hand check (on by default), which on
    # this cloud drops every grasp of the 7 cm sphere the model ranks first (the palm
    # meets its top), so that there are grasps to look at.
    body = {"points": points.tolist(), "camera_position": camera.tolist(), "num_centers": 4,
            "min_quality": 0.0, "top_k": 5, "table_height": 0.05, "return_point_quality": True,
            "collision_check": False}
    r = post(server_url, body, headers={"x-request-id": "scene-1"})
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
    funnel = out["funnel"]
    assert list(funnel) == ["input_points", "points", "candidates", "approach", "table", "target", "quality",
                            "collision", "grasps", "nms", "returned"]
    assert funnel["input_points"] == len(points) and funnel["returned"] == len(out["grasps"])
    assert funnel["candidates"] >= funnel["approach"] >= funnel["table"] >= funnel["collision"] >= funnel["returned"]
    for g in out["grasps"]:
        assert g["width"] == pytest.approx(0.08)
        assert g["object_width"] is None or 0.0 <= g["object_width"] <= g["width"] + 1e-9
    assert any(g["object_width"] is not None for g in out["grasps"])
    assert out["server_timing"]["batch_requests"] >= 1 and out["server_timing"]["batch_neighbourhoods"] >= 4
    assert out["server_timing"]["total"] >= out["timing"]["inference"]
    assert out["table"] == {"height": 0.05, "source": "given"}
    assert out["model"]["trained"] is True  # the bundled model is a trained one
    assert len(out["point_quality"]) == len(out["cloud_points"])
    assert out["request_id"] == "scene-1" == r.headers["x-request-id"]
    assert "inference;dur=" in r.headers["server-timing"]


def test_every_option_is_accepted_and_applied(server_url, cloud):
    points, camera = cloud
    body = {
        "points": points.tolist(), "camera_position": camera.tolist(), "num_centers": 3,
        "orbit_samples": 24, "min_quality": 0.0, "top_k": 50,
        "workspace": {"lower": [-1, -1, 0.0], "upper": [1, 1, 1]},
        "nms": {"translation": 0.02, "rotation_deg": 45},
        "max_approach_angle_deg": 60, "table_collision": True, "collision_check": True,
        "gripper": {"max_opening": 0.08, "palm_size": [0.063, 0.201, 0.066]},
        "return_coefficients": True, "return_point_quality": True, "array_format": "base64",
    }
    r = post(server_url, body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["table"]["source"] == "fit" and abs(out["table"]["height"] - 0.05) < 0.003
    cos_limit = math.cos(math.radians(60))
    for g in out["grasps"]:
        assert -np.array(g["pose"])[2, 2] >= cos_limit - 1e-9  # approach within 60 deg of down
    arrays = {k: np.frombuffer(base64.b64decode(out[k]["data"]), "<f4").reshape(out[k]["shape"])
              for k in ("cloud_points", "coefficients", "point_quality")}
    m = arrays["cloud_points"].shape[0]
    assert arrays["coefficients"].shape == (m, 9) and arrays["point_quality"].shape == (m,)
    predicted = ~np.isnan(arrays["coefficients"]).any(axis=1)
    assert predicted.any() and (predicted == ~np.isnan(arrays["point_quality"])).all()


def test_a_target_box_keeps_grasps_on_the_object(server_url, cloud):
    points, camera = cloud
    box = {"lower": [0.05, 0.05, 0.051], "upper": [0.15, 0.15, 0.3]}
    body = {"points": points.tolist(), "camera_position": camera.tolist(), "min_quality": 0.0,
            "top_k": 30, "table_height": 0.05, "target": {"box": box}}
    r = post(server_url, body)
    assert r.status_code == 200, r.text
    grasps = r.json()["grasps"]
    assert grasps and r.json()["server_timing"]["batch_neighbourhoods"] == 1
    contacts = np.array([g["contact"] for g in grasps])
    assert (contacts >= np.array(box["lower"]) - 1e-6).all() and (contacts <= np.array(box["upper"]) + 1e-6).all()


def test_unversioned_path_answers_like_v1(server_url, cloud):
    points, camera = cloud
    body = {"points": points[:8000].tolist(), "camera_position": camera.tolist(), "num_centers": 1,
            "min_quality": 0.0, "table_height": 0.05}
    a = post(server_url, body).json()
    b = httpx.post(f"{server_url}/grasps", json=body, timeout=120).json()
    assert [g["pose"] for g in a["grasps"]] == [g["pose"] for g in b["grasps"]]


TABLE = 0.05
SHELF_BOX = {"lower": [0.12, 0.13, 0.051], "upper": [0.18, 0.17, 0.115]}


def shelf_scene(spacing: float = 0.003) -> np.ndarray:
    """A 5 x 3 x 6 cm box on a table under a shelf 12 cm above its top (table, box faces
    but the bottom, shelf: each a grid, 0.3 mm noise)."""
    rng = np.random.default_rng(0)
    half, xy = np.array([0.025, 0.015, 0.03]), np.array([0.15, 0.15])
    centre = np.array([*xy, TABLE + half[2]])
    tx, ty = np.meshgrid(np.arange(0.0, 0.3, spacing), np.arange(0.0, 0.3, spacing))
    table = np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, TABLE)], 1)
    parts = [table[~(np.abs(table[:, :2] - xy) <= half[:2]).all(axis=1)]]
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1), (2, 1)):
        a, b = [i for i in range(3) if i != axis]
        u, v = np.meshgrid(np.arange(-half[a], half[a] + 1e-9, spacing), np.arange(-half[b], half[b] + 1e-9, spacing))
        face = np.zeros((u.size, 3))
        face[:, a], face[:, b], face[:, axis] = u.ravel(), v.ravel(), sign * half[axis]
        parts.append(centre + face)
    parts.append(np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, TABLE + 2 * half[2] + 0.12)], 1))
    points = np.concatenate(parts)
    return (points + rng.normal(0.0, 0.0003, points.shape)).astype(np.float32)


def test_a_longer_approach_clearance_only_removes_grasps(server_url):
    """The swept hand only grows with the clearance: never more grasps (NMS off and no cap
    reached, so the count is that of the points with a free orientation), and under a shelf
    the clearance matters: grasps free at 0 hit the shelf when swept 15 cm back."""
    points = shelf_scene()
    body = {"points": points.tolist(), "camera_position": [0.45, -0.1, 0.5], "num_centers": 1,
            "target": {"box": SHELF_BOX}, "min_quality": 0.0, "top_k": 1000, "nms": {"translation": 0.0},
            "table_height": TABLE, "collision_check": True, "return_point_quality": True, "array_format": "list"}
    answers = {}
    for clearance in (0.0, 0.05, 0.15):
        r = post(server_url, {**body, "approach_clearance": clearance})
        assert r.status_code == 200, r.text
        answers[clearance] = r.json()
    counts = [len(answers[c]["grasps"]) for c in (0.0, 0.05, 0.15)]
    assert counts[0] >= counts[1] >= counts[2] and counts[0] < 1000, counts
    assert post(server_url, body).json()["grasps"] == answers[0.05]["grasps"]  # the default

    swept = CollisionConfig(approach_clearance=0.15)

    def hits_when_swept(out: dict) -> np.ndarray:
        positions = np.array([g["position"] for g in out["grasps"]]).reshape(-1, 3)
        rotations = np.array([g["pose"] for g in out["grasps"]]).reshape(-1, 4, 4)[:, :3, :3]
        cloud = np.array(out["cloud_points"])
        inside = hand_collision_counts(positions, rotations, cloud, config=swept, table_height=TABLE) > 0
        return inside | (hand_lowest_z(positions, rotations, config=swept) < TABLE)

    assert not hits_when_swept(answers[0.15]).any()
    assert hits_when_swept(answers[0.0]).any(), "the shelf no longer meets any grasp's approach"


OK = [[0.1, 0.1, 0.1]]


@pytest.mark.parametrize(
    "body, field, words",
    [
        ({"points": [[0.1, 0.1, float("nan")]] * 10}, "points", "finite"),
        ({"points": [[0.1, 0.1, float("inf")]] * 10}, "points", "finite"),
        ({"points": [[0.1, 0.1, 1e39]] * 10}, "points", "float32"),
        ({"points": []}, "points", "at least 1"),
        ({"points": [[0.1, 0.2]]}, "points", ""),
        ({"points": [["a", 0.2, 0.3]]}, "points", "number"),
        ({"points": {"x": 1}}, "points", ""),
        ({"points": OK, "colour": "red"}, "colour", "not permitted"),
        ({"normals": OK}, "points", "required"),
        ({"points": OK, "num_centers": 0}, "num_centers", "greater than or equal to 1"),
        ({"points": OK, "num_centers": 65}, "num_centers", "less than or equal to 64"),
        ({"points": OK, "top_k": 1001}, "top_k", "1000"),
        ({"points": OK, "min_quality": 1.5}, "min_quality", "1"),
        ({"points": OK, "nms": {"rotation_deg": 200}}, "nms.rotation_deg", "180"),
        ({"points": OK, "nms": {"radius": 1}}, "nms.radius", "not permitted"),
        ({"points": OK, "max_approach_angle_deg": 0}, "max_approach_angle_deg", "greater than 0"),
        ({"points": OK, "array_format": "hex"}, "array_format", "list"),
        ({"points": OK, "workspace": {"lower": [1, 1, 1], "upper": [0, 0, 0]}}, "workspace", "exceeds"),
        ({"points": OK, "target": {}}, "target", "exactly one"),
        ({"points": OK, "target": {"indices": [-1]}}, "target.indices", "greater than or equal to 0"),
        ({"points": OK * 3, "normals": [[0, 0, 1.0]]}, "normals", "(3, 3)"),
        ({"points": OK * 3, "normals": [[0, 0, 0]] * 3}, "normals", "shorter"),
        ({"points": OK, "gripper": {"max_opening": -0.1}}, "gripper.max_opening", "greater than 0"),
        ({"points": OK, "camera_position": [0, 0]}, "camera_position", ""),
        ({"points": OK, "table_height": "low"}, "table_height", "number"),
        ({"points": OK, "approach_clearance": -0.1}, "approach_clearance", "greater than or equal to 0"),
        ({"points": OK, "approach_clearance": 0.5}, "approach_clearance", "less than or equal to 0.3"),
        ({"points": OK, "approach_clearance": float("nan")}, "approach_clearance", "finite"),
    ],
)
def test_bad_input_is_a_422_naming_the_field_and_the_limit(server_url, body, field, words):
    r = post(server_url, body)
    assert r.status_code == 422, r.text
    out = r.json()
    assert out["field"].startswith(field), out
    assert words in out["detail"], out
    assert out["request_id"] == r.headers["x-request-id"]


def test_requests_the_pipeline_refuses_are_422_too(server_url, cloud):
    points, _ = cloud
    few = {"points": [[0.1, 0.1, 0.1]] * 50, "num_centers": 1}  # all removed as outliers
    r = post(server_url, few)
    assert r.status_code == 422 and r.json()["field"] == "points"
    out_of_range = {"points": points.tolist(), "target": {"indices": [len(points)]}}
    r = post(server_url, out_of_range)
    assert r.status_code == 422 and r.json()["field"] == "target.indices", r.text
    assert str(len(points)) in r.json()["detail"]
    bad_gripper = {"points": points.tolist(), "gripper": {"max_opening": 0.01, "contact_clearance": 0.02}}
    r = post(server_url, bad_gripper)
    assert r.status_code == 422 and r.json()["field"] == "gripper", r.text
    empty_target = {"points": points.tolist(), "target": {"box": {"lower": [5, 5, 5], "upper": [6, 6, 6]}}}
    r = post(server_url, empty_target)
    assert r.status_code == 422 and r.json()["field"] == "target", r.text


@pytest.mark.parametrize("content", [b"{not json", b"[1, 2, 3]", b"", b"\xff\xfe", b'{"points": [[1,2,3]]'])
def test_malformed_json_is_a_422(server_url, content):
    r = httpx.post(f"{server_url}/v1/grasps", content=content, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["detail"]


def test_unsupported_content_type_is_a_415(server_url):
    r = httpx.post(f"{server_url}/v1/grasps", content=b"points", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and "application/octet-stream" in r.json()["detail"]


def test_an_empty_answer_says_which_stage_left_nothing(server_url, cloud):
    points, camera = cloud
    body = {"points": points[:3000].tolist(), "camera_position": camera.tolist(), "num_centers": 1,
            "min_quality": 1.0, "table_height": 0.05}
    r = post(server_url, body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["grasps"] == []
    funnel = out["funnel"]
    assert funnel["candidates"] > 0 and funnel["quality"] == 0 and funnel["returned"] == 0


def test_grpc_answers_carry_the_funnel_and_object_widths(cloud):
    import grpc
    from conftest import free_port, start_server, stop_server

    from orbitgrasp.service._proto import grasps_pb2, grasps_pb2_grpc

    points, camera = cloud
    port = free_port()
    proc, url = start_server("--grpc-port", str(port), env={"ORBITGRASP_WARM_UP": "false"})
    try:
        body = {"points": points.tolist(), "camera_position": camera.tolist(), "num_centers": 2,
                "min_quality": 0.0, "top_k": 5, "table_height": 0.05, "collision_check": False}
        http = post(url, body).json()
        arr = np.ascontiguousarray(points, dtype="<f4")
        request = grasps_pb2.DetectRequest(
            cloud=grasps_pb2.Float32Array(shape=list(arr.shape), data=arr.tobytes()),
            camera_position=grasps_pb2.Vec3(x=camera[0], y=camera[1], z=camera[2]),
            num_centers=2, min_quality=0.0, top_k=5, table_height=0.05, collision_check=False,
        )
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            reply = grasps_pb2_grpc.GraspServiceStub(channel).Detect(request, timeout=120)
    finally:
        stop_server(proc)
    funnel = {f.name: v for f, v in reply.funnel.ListFields()}
    assert {k: v for k, v in http["funnel"].items() if v} == funnel
    widths = [g.object_width if g.HasField("object_width") else None for g in reply.grasps]
    assert widths == pytest.approx([g["object_width"] for g in http["grasps"]])
