"""The client end to end against a real ``orbitgrasp serve`` (the ``server_url`` fixture):
a simulated scene's depth image -> cloud -> grasps -> waypoints -> executed in PyBullet;
the CLI and the UR5 example against the same server.

These check that the pipeline runs and that a grasp is executed with a recorded outcome,
not that it succeeds (the model's success rate is the benchmark's business).
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from orbitgrasp.model.cloud import Workspace
from orbitgrasp.simulator.bullet import World
from orbitgrasp.simulator.camera import depth_to_points, random_view, render
from orbitgrasp.simulator.execution import GraspOutcome, execute_grasp
from orbitgrasp.simulator.hand import Hand
from orbitgrasp.simulator.objects import ObjectSet
from orbitgrasp.simulator.planners import HttpPlanner
from orbitgrasp.simulator.scene import TABLE_HEIGHT, Scene
from orbitgrasp_client import AsyncOrbitGraspClient, DetectResponse, OrbitGraspClient
from orbitgrasp_client.cli import main as cli_main
from orbitgrasp_client.io import depth_to_cloud, read_cloud
from orbitgrasp_client.robot import (
    pregrasp_waypoints,
    to_base_frame,
    ur_pose,
    ur_pose_to_matrix,
    urscript_pose,
)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "client" / "examples" / "ur5_pick.py"
WORKSPACE = Workspace.benchmark()


@pytest.fixture(scope="module")
def client(server_url):
    with OrbitGraspClient(base_url=server_url, timeout=120) as c:
        yield c


@pytest.fixture(scope="module")
def sim_scene():
    """A packed scene of 3 built-in objects and one rendered view; yields the world too."""
    rng = np.random.default_rng(7)
    world = World()
    scene = Scene(world)
    scene.setup_table()
    scene.generate("packed", ObjectSet.builtin("packed", "test"), 3, rng)
    camera = random_view(rng)
    image = render(world, camera)
    yield world, scene, camera, image
    world.close()


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    keep = np.sort(np.random.default_rng(0).permutation(len(points))[:n])
    return points[keep]


def test_depth_image_to_grasp_executed_in_pybullet(client, sim_scene):
    world, scene, camera, image = sim_scene
    k = camera.intrinsics
    cloud = depth_to_cloud(image.depth, k.fx, k.fy, k.cx, k.cy, t_base_camera=camera.t_world_camera)
    reference, _, _ = depth_to_points(image)  # the simulator's own back-projection
    np.testing.assert_allclose(cloud, reference, atol=1e-12)
    points = _subsample(cloud, 20000).astype(np.float32)
    response = client.detect(
        points,
        camera_position=camera.position,
        workspace={"lower": WORKSPACE.lower, "upper": WORKSPACE.upper},
        table_height=TABLE_HEIGHT,
        num_centers=3,
        min_quality=0.0,
        top_k=5,
    )  # 20k points: the binary body, with the options in the query
    assert 1 <= len(response.grasps) <= 5 and response.table["source"] == "given"
    assert response.model["trained"] is True
    grasp = to_base_frame(response.grasps[0], np.eye(4))  # world = robot base in the simulator
    t_grasp = grasp.pose_matrix()
    assert WORKSPACE.contains(t_grasp[None, :3, 3].astype(np.float32))[0]
    pick = pregrasp_waypoints(t_grasp, approach_distance=0.05, retreat_height=0.1)
    np.testing.assert_allclose(pick.pregrasp[:3, 3], t_grasp[:3, 3] - 0.05 * t_grasp[:3, 2], atol=1e-12)
    # the service's rotations are orthonormal to float32 precision: so is the round trip
    np.testing.assert_allclose(ur_pose_to_matrix(ur_pose(t_grasp)), t_grasp, atol=1e-6)
    assert urscript_pose(t_grasp).startswith("p[")

    hand = Hand(world)
    placed = len(scene.object_bodies())
    result = execute_grasp(world, hand, t_grasp, static_bodies={scene.table}, remove=scene.remove_object)
    assert isinstance(result.outcome, GraspOutcome)
    assert len(scene.object_bodies()) == placed - (1 if result.success else 0)


def test_binary_and_json_bodies_give_identical_answers(client, sim_scene):
    _, _, camera, image = sim_scene
    k = camera.intrinsics
    cloud = depth_to_cloud(image.depth, k.fx, k.fy, k.cx, k.cy, t_base_camera=camera.t_world_camera)
    points = _subsample(cloud[WORKSPACE.contains(cloud.astype(np.float32))], 6000).astype(np.float32)
    options = dict(camera_position=camera.position.astype(np.float32), table_height=TABLE_HEIGHT,
                   num_centers=2, min_quality=0.0, top_k=10, return_point_quality=True)
    binary = client.detect(points, wire_format="binary", **options)
    as_json = client.detect(points, wire_format="json", **options)
    listed = client.detect(points, wire_format="json", array_format="list", **options)
    assert len(binary.grasps) > 0
    assert binary.grasps == as_json.grasps == listed.grasps  # exactly, field by field
    for other in (as_json, listed):
        np.testing.assert_array_equal(other.cloud_points_array(), binary.cloud_points_array())
        np.testing.assert_array_equal(other.point_quality_array(), binary.point_quality_array())


def test_the_async_client_against_the_server(server_url, client, sim_scene):
    _, _, camera, image = sim_scene
    k = camera.intrinsics
    cloud = depth_to_cloud(image.depth, k.fx, k.fy, k.cx, k.cy, t_base_camera=camera.t_world_camera)
    points = _subsample(cloud[WORKSPACE.contains(cloud.astype(np.float32))], 5000).astype(np.float32)
    options = dict(camera_position=camera.position, table_height=TABLE_HEIGHT, num_centers=1, min_quality=0.0)
    alone = client.detect(points, **options)

    async def both():
        async with AsyncOrbitGraspClient(base_url=server_url, timeout=120) as c:
            health = await c.health()
            answers = await asyncio.gather(c.detect(points, **options), c.detect(points, **options))
            return health, answers

    health, answers = asyncio.run(both())
    assert health == {"status": "ok"}
    for out in answers:  # possibly merged into one forward: equal up to float rounding
        np.testing.assert_allclose(out.pose_matrices(), alone.pose_matrices(), atol=1e-6)
        np.testing.assert_allclose(out.qualities(), alone.qualities(), atol=1e-6)


# --------------------------------------------------------------------------- CLI, example


def _synthetic_box() -> tuple[np.ndarray, np.ndarray]:
    """The example script's synthetic box scene: ``(points, camera)``."""
    spec = importlib.util.spec_from_file_location("ur5_pick", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.synthetic_box()


def _box_ply(path: Path) -> np.ndarray:
    """The example's synthetic box, written as a binary PLY (numpy-assembled)."""
    points, _ = _synthetic_box()
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    path.write_bytes(header.encode() + points.astype("<f4").tobytes())
    return points


def test_cli_detect_prints_a_table_and_writes_json(server_url, tmp_path, capsys):
    ply = tmp_path / "box.ply"
    points = _box_ply(ply)
    assert np.array_equal(read_cloud(ply).points, points.astype(np.float64))
    out = tmp_path / "out.json"
    rc = cli_main(["--url", server_url, "detect", str(ply), "--top", "3", "--json", str(out),
                   "--camera", "0.45,-0.1,0.5", "--num-centers", "2", "--min-quality", "0",
                   "--table-height", "0.05", "--wire-format", "binary"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    saved = DetectResponse.model_validate_json(out.read_text())
    assert 1 <= len(saved.grasps) <= 3
    lines = printed.splitlines()
    assert "quality" in lines[1] and len(lines) == 2 + len(saved.grasps)
    assert f"{saved.grasps[0].quality:.3f}" in lines[2]


def test_cli_errors_are_one_line_and_exit_non_zero(server_url, tmp_path):
    exe = Path(sys.executable).parent / "orbitgrasp-client"
    cases = [
        ([str(exe), "--url", server_url, "detect", str(tmp_path / "missing.ply")], "missing.ply"),
        ([str(exe), "--url", "http://127.0.0.1:9", "--retries", "0", "health"], "cannot reach"),
    ]
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((3, 3)))
    cases.append(([str(exe), "--url", server_url, "detect", str(bad), "--num-centers", "0"], "num_centers"))
    for argv, needle in cases:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 1, proc
        assert proc.stdout == "" and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert needle in proc.stderr
    health = subprocess.run([str(exe), "--url", server_url, "health"], capture_output=True, text=True, timeout=60)
    assert health.returncode == 0 and json.loads(health.stdout)["ready"] == {"status": "ready"}


def test_ur5_example_prints_movel_waypoints(server_url, tmp_path):
    run = subprocess.run([sys.executable, str(EXAMPLE), "--url", server_url, "--tool-offset",
                          "0,0,0.15,0,0,-1.5708"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    moves = [line for line in run.stdout.splitlines() if line.startswith("movel(p[")]
    assert len(moves) == 4 and "# pre-grasp" in moves[0] and "# retreat" in moves[3]  # pre-grasp, grasp, lift, retreat
    # offline, from a saved answer
    saved = tmp_path / "saved.json"
    points, camera = _synthetic_box()
    with OrbitGraspClient(base_url=server_url, timeout=120) as c:
        answer = c.detect(points, camera_position=camera, table_height=0.05, min_quality=0.0, num_centers=2)
    saved.write_text(answer.model_dump_json())
    offline = subprocess.run([sys.executable, str(EXAMPLE), "--response", str(saved)],
                             capture_output=True, text=True, timeout=120)
    assert offline.returncode == 0, offline.stderr
    assert sum(line.startswith("movel(p[") for line in offline.stdout.splitlines()) == 4


def test_the_benchmark_s_http_planner_sends_float32_bodies():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return httpx.Response(200, json={"grasps": [], "timing": {}, "model": {"name": "m"}})

    points, camera = _synthetic_box()
    mock = OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler))
    with HttpPlanner("http://test", client=mock, num_centers=2) as planner:
        result = planner.plan(points, camera, table_height=0.05)
    assert len(result.grasps) == 0 and len(seen) == 1
    request = seen[0]
    assert request.headers["content-type"] == "application/octet-stream"
    assert request.url.params["num_centers"] == "2" and request.url.params["table_height"] == "0.05"
    assert len(request.content) % 12 == 0 and 0 < len(request.content) // 12 <= len(points)  # cropped


def test_cli_takes_a_negative_camera_and_ignores_unoriented_normals(server_url, tmp_path):
    exe = Path(sys.executable).parent / "orbitgrasp-client"
    points, _ = _synthetic_box()
    camera = np.array([-0.24, 0.48, 0.32])
    away = points - camera
    away /= np.linalg.norm(away, axis=1, keepdims=True)  # every normal points away from the camera
    ply = tmp_path / "flipped.ply"
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty float x\nproperty float y\n"
              "property float z\nproperty float nx\nproperty float ny\nproperty float nz\nend_header\n")
    ply.write_text(header + "\n".join(" ".join(f"{v:.6f}" for v in row) for row in np.hstack([points, away])))
    command = [str(exe), "--url", server_url, "detect", str(ply), "--top", "3", "--num-centers", "2",
               "--camera", "-0.24,0.48,0.32"]
    given = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert given.returncode == 0, given.stderr
    assert "point away from the camera" in given.stderr and "--ignore-normals" in given.stderr
    ignored = subprocess.run([*command, "--ignore-normals"], capture_output=True, text=True, timeout=300)
    assert ignored.returncode == 0 and ignored.stderr == "", ignored.stderr
    assert "quality" in ignored.stdout.splitlines()[1]


def test_a_client_that_gives_up_stops_the_service_s_work(server_url):
    import time

    from orbitgrasp.model.synthetic import synthetic_depth_scene
    from orbitgrasp_client import APITimeoutError, ServiceUnavailableError

    def rejected() -> float:
        text = httpx.get(f"{server_url}/metrics", timeout=10).text
        return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                   if line.startswith("orbitgrasp_rejected_total{") and ('"deadline"' in line or '"client_gone"' in line))

    scene = synthetic_depth_scene(seed=1)
    before = rejected()
    with OrbitGraspClient(base_url=server_url, timeout=0.5, max_retries=0) as c:
        # 16 neighbourhoods take seconds on a CPU. The client sends its timeout as the request's
        # deadline, so either side may give up first: the client's timeout, or the service's 503.
        with pytest.raises((APITimeoutError, ServiceUnavailableError)) as e:
            c.detect(_subsample(scene.points, 20000), camera_position=scene.camera_position, num_centers=16)
    if isinstance(e.value, ServiceUnavailableError):
        assert "deadline" in str(e.value)
    deadline = time.monotonic() + 60
    while rejected() <= before and time.monotonic() < deadline:
        time.sleep(0.2)
    assert rejected() > before  # abandoned (the X-Request-Timeout deadline or the closed connection)
