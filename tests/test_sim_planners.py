"""The benchmark's planners: the geometric baseline, the in-process model, the HTTP service."""

from __future__ import annotations

import math
from dataclasses import replace

import httpx
import numpy as np
import pytest
import torch

from orbitgrasp.model.cloud import PreprocessConfig
from orbitgrasp.model.collision import CollisionConfig
from orbitgrasp.model.detection import Candidates, DetectionConfig, cloud_collision_filter
from orbitgrasp.model.grasp import PANDA, ROBOTIQ_2F85
from orbitgrasp.model.orbit import table_backoff
from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.model.table import TableNormals
from orbitgrasp.simulator.baseline import BaselineConfig, BaselinePlanner, score_candidates
from orbitgrasp.simulator.planners import (
    GraspPlanner,
    HttpPlanner,
    ModelPlanner,
    PlanResult,
    make_planner,
    service_inputs,
)
from orbitgrasp_client import OrbitGraspClient

TABLE = 0.05
BOX_SIZE = np.array([0.05, 0.03, 0.06])  # x, y, z extents, metres
BOX_XY = np.array([0.15, 0.15])
CAMERA = np.array([0.45, -0.10, 0.50])
CAMERA_BEHIND = np.array([-0.15, 0.40, 0.50])


def box_scene(cameras=(CAMERA,), seed=0, spacing=0.002, noise=0.0003):
    """A table grid and an axis-aligned box; each box face sampled when a camera sees it.

    Returns points ``(N, 3)`` float32 and the camera of every point ``(N, 3)`` (the table
    is given the first camera).
    """
    rng = np.random.default_rng(seed)
    half = BOX_SIZE / 2
    centre = np.array([*BOX_XY, TABLE + half[2]])
    g = np.arange(0.0, 0.3, spacing)
    tx, ty = np.meshgrid(g, g)
    table = np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, TABLE)], 1)
    under = (np.abs(table[:, :2] - BOX_XY) <= half[:2]).all(axis=1)
    parts, cams = [table[~under]], [np.broadcast_to(cameras[0], table[~under].shape)]
    for axis in range(3):
        for sign in (-1.0, 1.0):
            if axis == 2 and sign < 0:
                continue  # the bottom rests on the table
            normal = np.zeros(3)
            normal[axis] = sign
            face_centre = centre + sign * half[axis] * normal
            seen = [c for c in cameras if normal @ (c - face_centre) > 0]
            if not seen:
                continue
            a, b = [i for i in range(3) if i != axis]
            u, v = np.meshgrid(
                np.arange(-half[a], half[a] + 1e-9, spacing), np.arange(-half[b], half[b] + 1e-9, spacing)
            )
            face = np.zeros((u.size, 3))
            face[:, a], face[:, b], face[:, axis] = u.ravel(), v.ravel(), sign * half[axis]
            parts.append(centre + face)
            cams.append(np.broadcast_to(seen[0], face.shape))
    points = np.concatenate(parts)
    points = points + rng.normal(0.0, noise, points.shape)
    return points.astype(np.float32), np.concatenate(cams)


def box_in_hand_frame(position, rotation):
    """The box corners in the hand frame of a grasp: ``(8, 3)``."""
    half = BOX_SIZE / 2
    centre = np.array([*BOX_XY, TABLE + half[2]])
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    corners = centre + signs * half
    return (corners - position) @ rotation


@pytest.fixture(scope="module")
def single_view():
    points, _ = box_scene()
    return points, CAMERA


@pytest.fixture(scope="module")
def baseline_result(single_view):
    points, camera = single_view
    return BaselinePlanner(seed=0).plan(points, camera, table_height=TABLE)


# --------------------------------------------------------------------------- baseline


def test_baseline_grasps_span_the_box_from_above_the_table(baseline_result):
    grasps = baseline_result.grasps
    assert len(grasps) >= 3
    q = grasps.qualities
    assert ((q >= 0) & (q <= 1)).all() and (np.diff(q) <= 1e-12).all()
    assert np.allclose(grasps.widths, PANDA.max_opening)
    tip, depth, half_open = PANDA.tip_ahead_of_tcp, PANDA.finger_depth, PANDA.max_opening / 2
    for i in range(min(5, len(grasps))):
        pos, rot = grasps.positions[i], grasps.rotations[i]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(rot), 1.0)
        assert np.allclose(rot[:, 1], grasps.normals[i], atol=1e-6)  # closing direction = normal
        assert rot[2, 2] < math.cos(math.radians(75.0))  # the approach is not upward
        assert pos[2] > TABLE
        # The finger boxes clear the table: backing off would not move this grasp.
        moved, ok = table_backoff(torch.from_numpy(pos), torch.from_numpy(rot), TABLE)
        assert bool(ok) and np.allclose(moved.numpy(), pos)
        # The closing line spans the box: all of it lies between the finger pads along
        # y, and it overlaps the pads along x (finger width) and z (pad depth).
        corners = box_in_hand_frame(pos, rot)
        assert corners[:, 1].min() > -half_open and corners[:, 1].max() < half_open, i
        assert corners[:, 0].min() < PANDA.finger_box[0] / 2 and corners[:, 0].max() > -PANDA.finger_box[0] / 2
        assert corners[:, 2].min() < tip and corners[:, 2].max() > tip - depth


def test_baseline_prefers_top_down_grasps(baseline_result):
    approach_z = baseline_result.grasps.rotations[:3, 2, 2]
    assert (approach_z < -0.9).all()


def test_baseline_is_deterministic_for_a_seed(single_view, baseline_result):
    points, camera = single_view
    again = BaselinePlanner(seed=0).plan(points, camera, table_height=TABLE).grasps
    other = BaselinePlanner(seed=1).plan(points, camera, table_height=TABLE).grasps
    for name in ("positions", "rotations", "qualities", "scene_index"):
        assert np.array_equal(getattr(again, name), getattr(baseline_result.grasps, name))
    assert len(other) != len(again) or not np.array_equal(other.positions, again.positions)


def test_baseline_reports_stage_timings(baseline_result):
    timing = baseline_result.timing
    assert {"preprocess", "score", "select", "total"} <= set(timing)
    assert all(v >= 0 for v in timing.values()) and timing["total"] >= timing["score"]
    assert baseline_result.info["valid_candidates"] > 0


def test_baseline_scores_an_observed_opposite_face_higher(single_view, baseline_result):
    # Two cameras see all four sides: the antipodal term replaces the occlusion credit.
    points, cams = box_scene(cameras=(CAMERA, CAMERA_BEHIND))
    both = BaselinePlanner(seed=0).plan(points, cams, table_height=TABLE).grasps
    assert len(both) and both.qualities[0] > baseline_result.grasps.qualities[0] + 0.1


def test_baseline_finds_nothing_on_an_empty_table():
    points, _ = box_scene()
    table_only = points[points[:, 2] < TABLE + 0.003]
    result = BaselinePlanner().plan(table_only, CAMERA, table_height=TABLE)
    assert len(result.grasps) == 0 and "error" in result.info


def test_baseline_config_is_checked():
    with pytest.raises(ValueError):
        BaselineConfig(num_contacts=0)
    with pytest.raises(ValueError):
        BaselineConfig(weight_antipodal=0, weight_top_down=0, weight_height=0, weight_support=0)


def test_baseline_on_the_synthetic_depth_scene_plans_above_the_table():
    """(Its speed is a benchmark figure, not a test: ``timing`` reports the stages' seconds.)"""
    scene = synthetic_depth_scene(seed=2)
    result = BaselinePlanner().plan(scene.points, scene.camera_position, table_height=scene.table_height)
    assert len(result.grasps) > 0
    assert (result.grasps.positions[:, 2] > scene.table_height).all()
    assert result.timing["score"] > 0


def palm_wall_scene():
    """The box scene, a contact on the box's +y face and a tall wall only the palm can reach.

    The hand's closing axis is the contact normal (+y) for every approach on the orbit, so
    the fingers and the gap behind the pads stay within ``max_opening / 2 + finger_box[1]``
    of the TCP along y; the wall stands 7 cm from the TCP, inside the 20 cm hand body.
    Returns ``(points, wall, contact (1, 3), normal (1, 3))``.
    """
    points, _ = box_scene()
    contact = np.array([[BOX_XY[0], BOX_XY[1] + BOX_SIZE[1] / 2, TABLE + 0.05]])
    normal = np.array([[0.0, 1.0, 0.0]])
    wall_y = contact[0, 1] - PANDA.tcp_offset + 0.07
    assert PANDA.max_opening / 2 + PANDA.finger_box[1] < 0.07 < PANDA.palm_size[1] / 2
    x, z = np.meshgrid(np.arange(0.0, 0.3, 0.004), np.arange(TABLE, TABLE + 0.3, 0.004))
    wall = np.stack([x.ravel(), np.full(x.size, wall_y), z.ravel()], axis=1)
    return points.astype(np.float64), wall, contact, normal


def baseline_scores(cloud, contact, normal, config):
    above = cloud[cloud[:, 2] > TABLE + config.table_margin()]
    return score_candidates(
        contact, normal, above, np.tile([0.0, 0.0, 1.0], (len(above), 1)),
        table_height=TABLE, scene_top=float(cloud[:, 2].max()), config=config,
        generator=torch.Generator().manual_seed(0),
    )


def as_candidates(scores, contact, normal) -> Candidates:
    """The baseline's poses of one contact as the detector's candidates (all confident)."""
    return Candidates(
        scene_index=torch.zeros(1, dtype=torch.int64),
        contacts=torch.from_numpy(contact).float(),
        normals=torch.from_numpy(normal).float(),
        approaches=scores.rotations[..., 2].float(),
        rotations=scores.rotations.float(),
        positions=scores.positions.float(),
        logits=torch.full((1, scores.valid.shape[1]), 5.0),
        valid=scores.valid.clone(),
        coefficients=torch.zeros(1, 1),
    )


def test_baseline_and_detector_drop_a_grasp_whose_palm_meets_a_wall():
    points, wall, contact, normal = palm_wall_scene()
    walled = np.concatenate([points, wall])
    config = BaselineConfig(orbit_samples=36)
    free = baseline_scores(points, contact, normal, config)
    assert free.valid.any()  # top-down grasps of the box, without the wall
    blocked = baseline_scores(walled, contact, normal, config)
    assert not blocked.valid.any() and blocked.collisions == free.collisions + int(free.valid.sum())
    # The hand body, not the fingers, meets the wall: with a tiny hand body the wall
    # changes nothing.
    small = BaselineConfig(orbit_samples=36, collision=CollisionConfig(palm_size=(1e-3, 1e-3, 1e-3)))
    assert torch.equal(
        baseline_scores(walled, contact, normal, small).valid, baseline_scores(points, contact, normal, small).valid
    )
    # The detector's stage, given the same poses as candidates, keeps and drops the same.
    cand = as_candidates(free, contact, normal)
    kept, collided = cloud_collision_filter(cand, points, DetectionConfig(), table_height=TABLE)
    assert torch.equal(kept.valid, free.valid) and collided == 0
    dropped, collided = cloud_collision_filter(cand, walled, DetectionConfig(), table_height=TABLE)
    assert not dropped.valid.any() and collided == int(free.valid.sum())


def test_with_the_check_off_both_planners_keep_the_walled_grasps():
    """``collision=None`` turns the stage off in the baseline as in the detector (the
    collision ablation), and ``approach_clearance=0`` leaves the palm checked at the grasp."""
    points, wall, contact, normal = palm_wall_scene()
    walled = np.concatenate([points, wall])
    free = baseline_scores(points, contact, normal, BaselineConfig(orbit_samples=36))
    off = BaselineConfig(orbit_samples=36, collision=None)
    assert off.table_margin() == CollisionConfig().table_margin
    unchecked = baseline_scores(walled, contact, normal, off)
    assert unchecked.collisions == 0 and unchecked.valid.any()
    # without the check nothing is dropped that the check keeps on the open scene
    assert (unchecked.valid | ~free.valid).all()
    pose_only = BaselineConfig(orbit_samples=36, collision=CollisionConfig(approach_clearance=0.0))
    assert not baseline_scores(walled, contact, normal, pose_only).valid.any()  # the palm is there at the grasp
    cand = as_candidates(unchecked, contact, normal)
    kept, collided = cloud_collision_filter(cand, walled, DetectionConfig(collision=None), table_height=TABLE)
    assert torch.equal(kept.valid, unchecked.valid) and collided == 0


def test_baseline_plans_no_grasp_whose_palm_meets_the_wall():
    # Both cameras: the box's +y face, the wall's side, is observed.
    points, cams = box_scene(cameras=(CAMERA, CAMERA_BEHIND))
    _, wall, _, _ = palm_wall_scene()
    walled = np.concatenate([points, wall]).astype(np.float32)
    walled_cams = np.concatenate([cams, np.broadcast_to(CAMERA_BEHIND, wall.shape)])

    def on_the_wall_face(grasps):
        on_box = np.abs(grasps.contacts[:, :2] - BOX_XY).max(axis=1) < BOX_SIZE.max() / 2 + 0.003
        return int((on_box & (grasps.normals[:, 1] > 0.9)).sum())

    assert on_the_wall_face(BaselinePlanner(seed=0).plan(points, cams, table_height=TABLE).grasps) > 0
    assert on_the_wall_face(BaselinePlanner(seed=0).plan(walled, walled_cams, table_height=TABLE).grasps) == 0


# --------------------------------------------------------------------------- cameras


def test_service_inputs_orient_each_normal_to_its_own_camera():
    points, cams = box_scene(cameras=(CAMERA, CAMERA_BEHIND))
    workspace = PreprocessConfig.benchmark().workspace
    pts, normals, cam = service_inputs(points, cams, workspace)
    kept = workspace.contains(points)
    assert cam is None and np.array_equal(pts, points[kept]) and normals.shape == pts.shape
    assert ((normals * (cams[kept] - pts)).sum(axis=1) >= 0).all()
    one, none, single = service_inputs(points, np.broadcast_to(CAMERA, points.shape), None)
    assert none is None and np.array_equal(single, CAMERA) and np.array_equal(one, points)
    with pytest.raises(ValueError):
        service_inputs(points, cams[:10], workspace)


# --------------------------------------------------------------------------- protocol, factory


def test_the_three_planners_satisfy_the_protocol():
    planners = [BaselinePlanner(), ModelPlanner(), HttpPlanner("http://127.0.0.1:9")]
    for planner in planners:
        assert isinstance(planner, GraspPlanner)
        assert isinstance(planner.name, str) and planner.name
    planners[2].close()


def test_make_planner_parses_specs(tmp_path):
    assert isinstance(make_planner("baseline"), BaselinePlanner)
    assert isinstance(make_planner(" Model "), ModelPlanner)
    http = make_planner("http://127.0.0.1:9")
    assert isinstance(http, HttpPlanner) and http.url == "http://127.0.0.1:9"
    assert isinstance(make_planner("https://grasps.example:8443"), HttpPlanner)
    assert make_planner("baseline", seed=3).seed == 3
    with pytest.raises(FileNotFoundError):
        make_planner(str(tmp_path / "missing.safetensors"))
    for bad in ("", "ftp://x", "weights.pt", "modelx"):
        with pytest.raises(ValueError):
            make_planner(bad)


def _recording_client(sent: list[httpx.Request]) -> OrbitGraspClient:
    """A client whose service answers "no grasps" and keeps every request in ``sent``."""

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append(request)
        return httpx.Response(200, json={"grasps": [], "model": {"name": "m"}, "request_id": "r"})

    return OrbitGraspClient(base_url="http://test", transport=httpx.MockTransport(handler))


def test_make_planner_passes_the_gripper_to_every_planner():
    assert make_planner("baseline", gripper=ROBOTIQ_2F85).config.gripper == ROBOTIQ_2F85
    model = make_planner("model", gripper=ROBOTIQ_2F85, config=DetectionConfig(min_quality=0.7))
    assert model.config.gripper == ROBOTIQ_2F85 and model.config.min_quality == 0.7
    with make_planner("http://127.0.0.1:9", gripper=ROBOTIQ_2F85) as http:
        assert http.config.gripper == ROBOTIQ_2F85
    with pytest.raises(ValueError, match="another gripper"):
        make_planner("model", gripper=PANDA, config=DetectionConfig(gripper=ROBOTIQ_2F85))
    with pytest.raises(ValueError, match="a gripper other than its presets"):
        HttpPlanner("http://127.0.0.1:9", config=DetectionConfig(gripper=replace(PANDA, max_opening=0.1)))


def test_http_planner_sends_the_gripper_preset():
    sent: list[httpx.Request] = []
    points, _ = box_scene()
    for gripper in (ROBOTIQ_2F85, PANDA):
        client = _recording_client(sent)
        with HttpPlanner("http://test", config=DetectionConfig(gripper=gripper), client=client) as planner:
            planner.plan(points, CAMERA, table_height=TABLE)
    queries = [dict(r.url.params) for r in sent]
    # always named: the service's default is its model's gripper, which need not be the Panda
    assert queries[0]["gripper_preset"] == "robotiq_2f85" and queries[1]["gripper_preset"] == "panda"


def test_make_planner_loads_a_weights_file(tmp_path):
    from orbitgrasp.model.weights_io import save_weights

    source = ModelPlanner()
    path = save_weights(source.detector.network, tmp_path / "net.safetensors")
    planner = make_planner(str(path))
    assert isinstance(planner, ModelPlanner) and planner.name == "model:net.safetensors"
    assert planner.card["trained"] is True
    ours, theirs = planner.detector.network.state_dict(), source.detector.network.state_dict()
    assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)


def test_model_planner_uses_the_benchmark_crop():
    planner = ModelPlanner()
    assert planner.detector.preprocess_config == PreprocessConfig.benchmark()


def edge_dtypes(planner: ModelPlanner) -> set:
    return {m.edge_dtype for m in planner.detector.network.modules() if hasattr(m, "edge_dtype")}


def test_model_planner_precision_is_the_loaded_networks():
    """fp32 by default (the same grasps on every machine); bf16 edges when asked."""
    assert edge_dtypes(ModelPlanner()) == {None} and ModelPlanner().card["edge_precision"] == "fp32"
    bf16 = ModelPlanner(precision="bf16")
    assert edge_dtypes(bf16) == {torch.bfloat16} and bf16.card["edge_precision"] == "bf16"
    with pytest.raises(ValueError, match="not both"):
        ModelPlanner(bf16.detector, precision="bf16")


def test_http_planner_refuses_options_the_service_lacks():
    with pytest.raises(ValueError, match="nms_translation"):
        HttpPlanner("http://127.0.0.1:9", config=DetectionConfig(nms_translation=0.02))
    with pytest.raises(ValueError, match="table_normals"):
        HttpPlanner("http://127.0.0.1:9", config=DetectionConfig(table_normals=TableNormals(high=0.02)))
    with pytest.raises(ValueError, match="table_normals"):
        HttpPlanner("http://127.0.0.1:9", config=DetectionConfig(table_normals=None))
    with pytest.raises(ValueError):
        HttpPlanner("http://127.0.0.1:9", num_centers=100)
    with pytest.raises(ValueError, match="collision thresholds other than approach_clearance"):
        HttpPlanner("http://127.0.0.1:9", config=DetectionConfig(collision=CollisionConfig(margin=0.01)))
    with pytest.raises(ValueError, match="collision thresholds"):
        HttpPlanner("http://127.0.0.1:9",
                    config=DetectionConfig(collision=CollisionConfig(approach_clearance=0.1, max_points=3)))
    with pytest.raises(ValueError, match=r"approach_clearance must be <= 0\.3"):
        HttpPlanner("http://127.0.0.1:9", config=DetectionConfig(collision=CollisionConfig(approach_clearance=0.5)))


def test_http_planner_sends_the_approach_clearance():
    sent: list[httpx.Request] = []
    points, _ = box_scene()
    for collision in (CollisionConfig(approach_clearance=0.1), CollisionConfig(), None):
        client = _recording_client(sent)
        with HttpPlanner("http://test", config=DetectionConfig(collision=collision), client=client) as planner:
            assert len(planner.plan(points, CAMERA, table_height=TABLE).grasps) == 0
    queries = [dict(r.url.params) for r in sent]
    assert queries[0]["approach_clearance"] == "0.1" and queries[0]["collision_check"] == "true"
    assert queries[1]["approach_clearance"] == "0.05"
    assert "approach_clearance" not in queries[2] and queries[2]["collision_check"] == "false"


# --------------------------------------------------------------------------- model vs service


@pytest.fixture(scope="module")
def scene_cloud():
    scene = synthetic_depth_scene(seed=1)
    keep = np.random.default_rng(0).permutation(len(scene.points))[:20000]
    return scene.points[keep], scene.camera_position


def test_http_planner_matches_model_planner(server_url, scene_cloud):
    points, camera = scene_cloud
    config = DetectionConfig(min_quality=0.0, top_k=25)
    local = ModelPlanner(config=config, num_centers=3).plan(points, camera, table_height=TABLE)
    with HttpPlanner(server_url, config=config, num_centers=3, return_point_quality=True) as http:
        remote = http.plan(points, camera, table_height=TABLE)
    assert isinstance(local, PlanResult) and isinstance(remote, PlanResult)
    a, b = local.grasps, remote.grasps
    assert len(a) == len(b) > 0
    for name in ("positions", "rotations", "contacts", "normals"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=1e-5, err_msg=name)
    np.testing.assert_allclose(b.qualities, a.qualities, atol=1e-5)
    np.testing.assert_allclose(b.widths, a.widths)
    assert np.array_equal(b.scene_index, a.scene_index)
    assert remote.info["cloud_points"] == local.info["cloud_points"] == len(remote.info["cloud"])
    assert {"preprocess", "inference", "request", "total"} <= set(remote.timing)
    assert remote.info["model"]["trained"] is True


def test_both_model_planners_find_nothing_on_an_empty_table(server_url):
    rng = np.random.default_rng(0)
    flat = rng.uniform([0.0, 0.0, TABLE], [0.3, 0.3, TABLE + 0.002], (3000, 3)).astype(np.float32)
    for planner in (ModelPlanner(num_centers=3), HttpPlanner(server_url, num_centers=3)):
        result = planner.plan(flat, CAMERA, table_height=TABLE)
        assert len(result.grasps) == 0 and "num_centers" in result.info["error"]
    outside = flat + np.float32(1.0)  # everything outside the workspace
    for planner in (ModelPlanner(), HttpPlanner(server_url)):
        result = planner.plan(outside, CAMERA, table_height=TABLE)
        assert len(result.grasps) == 0 and "crop" in result.info["error"]


def test_http_planner_matches_model_planner_with_one_camera_per_point(server_url):
    points, cams = box_scene(cameras=(CAMERA, CAMERA_BEHIND), spacing=0.003)
    config = DetectionConfig(min_quality=0.0, top_k=10)
    local = ModelPlanner(config=config, num_centers=2).plan(points, cams, table_height=TABLE)
    remote = HttpPlanner(server_url, config=config, num_centers=2).plan(points, cams, table_height=TABLE)
    a, b = local.grasps, remote.grasps
    assert len(a) == len(b) > 0
    for name in ("positions", "rotations", "contacts", "normals", "qualities"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=1e-5, err_msg=name)
