"""Binary transport of POST /v1/grasps: raw little-endian float32 and .npy bodies, options in the query."""

from __future__ import annotations

import io
import pickle

import httpx
import numpy as np
import pytest

from orbitgrasp.model.synthetic import synthetic_depth_scene

OPTIONS = {"num_centers": 2, "min_quality": 0.0, "top_k": 8, "table_height": 0.05}


@pytest.fixture(scope="module")
def scene():
    s = synthetic_depth_scene(seed=3)
    keep = np.random.default_rng(1).permutation(len(s.points))[:12000]
    points = s.points[keep]
    normals = s.normals[keep]
    ok = np.isfinite(normals).all(axis=1)
    return points[ok], normals[ok], s.camera_position


def query(camera, **extra) -> dict:
    return {**OPTIONS, "camera_position": ",".join(repr(float(v)) for v in camera), **extra}


def grasps_of(r: httpx.Response) -> list:
    assert r.status_code == 200, r.text
    return r.json()["grasps"]


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def post_binary(url, content, media, params=None) -> httpx.Response:
    return httpx.post(f"{url}/v1/grasps", content=content, params=params, timeout=120,
                      headers={"content-type": media})


@pytest.fixture(scope="module")
def json_answers(server_url, scene):
    points, normals, camera = scene
    body = {"points": points.tolist(), "camera_position": camera.tolist(), **OPTIONS}
    without = grasps_of(httpx.post(f"{server_url}/v1/grasps", json=body, timeout=120))
    with_normals = grasps_of(httpx.post(f"{server_url}/v1/grasps", json={**body, "normals": normals.tolist()}, timeout=120))
    assert without and with_normals
    return without, with_normals


def test_float32_body_answers_like_json(server_url, scene, json_answers):
    points, normals, camera = scene
    raw = np.ascontiguousarray(points, dtype="<f4").tobytes()
    assert grasps_of(post_binary(server_url, raw, "application/octet-stream", query(camera))) == json_answers[0]
    six = np.ascontiguousarray(np.hstack([points, normals]), dtype="<f4").tobytes()
    got = grasps_of(post_binary(server_url, six, "application/octet-stream", query(camera, columns=6)))
    assert got == json_answers[1]


@pytest.mark.parametrize("dtype", ["<f4", ">f8"])
@pytest.mark.parametrize("fortran", [False, True])
def test_npy_body_answers_like_json(server_url, scene, json_answers, dtype, fortran):
    points, _, camera = scene
    array = points.astype(dtype)
    array = np.asfortranarray(array) if fortran else np.ascontiguousarray(array)
    got = grasps_of(post_binary(server_url, npy_bytes(array), "application/x-npy", query(camera)))
    assert got == json_answers[0]


def test_npy_with_normals(server_url, scene, json_answers):
    points, normals, camera = scene
    got = grasps_of(post_binary(server_url, npy_bytes(np.hstack([points, normals])), "application/x-npy", query(camera)))
    assert got == json_answers[1]


def _object_npy() -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    return buf.getvalue()


def _lying_npy() -> bytes:
    # the header declares 10^9 rows; the body holds one
    good = npy_bytes(np.zeros((1, 3), dtype="<f4"))
    return good.replace(b"(1, 3)", b"(1000000000, 3)")


@pytest.mark.parametrize(
    "content, media, params, field, words",
    [
        (b"", "application/octet-stream", {}, "points", "empty"),
        (b"\x00" * 13, "application/octet-stream", {}, "body", "whole number of rows"),
        (np.full((4, 3), np.nan, "<f4").tobytes(), "application/octet-stream", {}, "points", "NaN"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"columns": 5}, "columns", "3 or 6"),
        (np.zeros((4, 6), "<f4").tobytes(), "application/octet-stream", {"columns": 6}, "normals", "shorter"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"colour": "red"}, "colour", "unknown"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"num_centers": 0}, "num_centers", ">= 1"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"num_centers": "many"}, "num_centers", "integer"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"nms_rotation_deg": 500}, "nms_rotation_deg", "180"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"workspace": "0,0,0"}, "workspace", "6 comma"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"camera_position": "1,2,x"}, "camera_position", ""),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"target_indices": "1,-2"}, "target_indices", "0"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"gripper_max_opening": "-1"}, "gripper_max_opening", "greater than 0"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"approach_clearance": "-0.1"}, "approach_clearance", "greater than or equal to 0"),
        (np.zeros((4, 3), "<f4").tobytes(), "application/octet-stream", {"approach_clearance": "0.5"}, "approach_clearance", "less than or equal to 0.3"),
        (npy_bytes(np.zeros((4, 3), "<f4")), "application/x-npy", {"approach_clearance": "0.5"}, "approach_clearance", "0.3"),
        (_object_npy(), "application/x-npy", {}, "body", "float32 or float64"),
        (pickle.dumps(np.zeros((4, 3))), "application/x-npy", {}, "body", "not a valid .npy"),
        (_lying_npy(), "application/x-npy", {}, "body", "declares"),
        (npy_bytes(np.zeros((4, 4), "<f4")), "application/x-npy", {}, "body", "(N, 3) or (N, 6)"),
        (npy_bytes(np.zeros((4, 3), "<i4")), "application/x-npy", {}, "body", "float32 or float64"),
        (npy_bytes(np.zeros((0, 3), "<f4")), "application/x-npy", {}, "points", "empty"),
        (b"PK\x03\x04 an npz archive", "application/x-npy", {}, "body", "not a valid .npy"),
    ],
)
def test_bad_binary_input_is_a_4xx_naming_the_field(server_url, content, media, params, field, words):
    r = post_binary(server_url, content, media, params)
    assert r.status_code == 422, r.text
    out = r.json()
    assert out["field"] == field, out
    assert words.replace(">= 1", "greater than or equal to 1") in out["detail"], out


def test_a_repeated_query_parameter_is_refused(server_url):
    r = httpx.post(f"{server_url}/v1/grasps?top_k=1&top_k=2", content=np.zeros((4, 3), "<f4").tobytes(),
                   headers={"content-type": "application/octet-stream"})
    assert r.status_code == 422 and r.json()["field"] == "top_k" and "more than once" in r.json()["detail"]


def test_query_parameters_with_a_json_body_are_refused(server_url):
    r = httpx.post(f"{server_url}/v1/grasps?top_k=3", json={"points": [[0.1, 0.1, 0.1]]})
    assert r.status_code == 422 and r.json()["field"] == "top_k"
