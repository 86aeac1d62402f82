"""``orbitgrasp_client.robot``: frames, waypoints, UR poses and kinematics; rotations against
scipy; the UR5 example end to end against a live server on a rendered depth image."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from orbitgrasp_client import DetectResponse, Grasp
from orbitgrasp_client.robot import (
    UR5,
    UR5E,
    UR_HOME,
    half_turn,
    invert_transform,
    pick_poses,
    pregrasp_waypoints,
    quaternion_to_rotation,
    reachable_pick,
    rotation_to_quaternion,
    rotation_to_rotvec,
    rotvec_to_rotation,
    to_base_frame,
    transform_points,
    ur_forward,
    ur_inverse,
    ur_nearest_solution,
    ur_pose,
    ur_pose_to_matrix,
    urscript_movel,
    urscript_pose,
    wrist_friendly,
)

EXAMPLE = Path(__file__).resolve().parents[1] / "client" / "examples" / "ur5_pick.py"


def rigid(rotvec, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    t[:3, 3] = translation
    return t


def random_axes(rng, n):
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _grasp(t: np.ndarray, width=0.06, quality=0.7) -> Grasp:
    contact = t[:3, 3] - 0.03 * t[:3, 1]
    return Grasp(pose=t.tolist(), position=tuple(t[:3, 3]),
                 quaternion_xyzw=tuple(Rotation.from_matrix(t[:3, :3]).as_quat()),
                 width=width, quality=quality, contact=tuple(contact), normal=tuple(t[:3, 1]))


# --------------------------------------------------------------------------- rotations

ANGLES = [0.0, 1e-14, 1e-9, 1e-6, 1e-3, 0.5, 1.0, 2.0, 3.0, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9,
          np.pi]  # fmt: skip


@pytest.mark.parametrize("angle", ANGLES)
def test_rotvec_round_trips_at_every_angle_including_0_and_pi(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 2**32)
    axes = np.vstack([np.eye(3), -np.eye(3), random_axes(rng, 20)])
    matrices = Rotation.from_rotvec(axes * angle).as_matrix()
    rv = rotation_to_rotvec(matrices)
    assert rv.shape == (len(axes), 3)
    np.testing.assert_allclose(rotvec_to_rotation(rv), matrices, atol=1e-12)  # back to the matrix
    norms = np.linalg.norm(rv, axis=1)
    assert (norms <= np.pi + 1e-12).all()
    np.testing.assert_allclose(norms, angle, atol=1e-9 if angle > np.pi - 1e-6 else 1e-12)
    ref = Rotation.from_matrix(matrices).as_rotvec()  # the reference (sign free at pi)
    if angle < np.pi - 1e-6:
        np.testing.assert_allclose(rv, ref, atol=1e-12)
    else:
        same = np.minimum(np.linalg.norm(rv - ref, axis=1), np.linalg.norm(rv + ref, axis=1))
        assert same.max() < 1e-8


def test_near_pi_with_a_slightly_non_orthonormal_matrix_stays_accurate():
    r = Rotation.from_rotvec([0.0, np.pi - 1e-7, 0.0]).as_matrix().astype(np.float32).astype(np.float64)
    rv = rotation_to_rotvec(r)
    np.testing.assert_allclose(rotvec_to_rotation(rv), r, atol=1e-6)
    assert abs(np.linalg.norm(rv) - np.pi) < 1e-6


def test_quaternions_match_scipy_and_round_trip():
    rng = np.random.default_rng(0)
    rot = Rotation.random(200, random_state=1)
    m = rot.as_matrix()
    q = rotation_to_quaternion(m)
    ref = rot.as_quat()  # scipy is (x, y, z, w) too
    ref[ref[:, 3] < 0] *= -1
    np.testing.assert_allclose(q, ref, atol=1e-12)
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(quaternion_to_rotation(q), m, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_rotation(-q * 3.0), m, atol=1e-12)  # sign and scale free
    m2 = m.reshape(20, 10, 3, 3)
    assert rotation_to_quaternion(m2).shape == (20, 10, 4)
    assert rotvec_to_rotation(rng.normal(size=(4, 5, 3))).shape == (4, 5, 3, 3)


# --------------------------------------------------------------------------- frames


def test_to_base_frame_composes_and_keeps_grasps_consistent():
    rng = np.random.default_rng(2)
    t_bc = rigid(rng.normal(size=3), rng.normal(size=3))
    t_c_g = rigid(rng.normal(size=3), [0.1, 0.2, 0.05])
    g = _grasp(t_c_g)
    b = to_base_frame(g, t_bc)
    assert isinstance(b, Grasp) and b.width == g.width and b.quality == g.quality
    np.testing.assert_allclose(b.pose_matrix(), t_bc @ t_c_g, atol=1e-12)
    np.testing.assert_allclose(b.position, b.pose_matrix()[:3, 3], atol=1e-12)
    np.testing.assert_allclose(b.normal, b.pose_matrix()[:3, 1], atol=1e-12)  # still the hand y
    np.testing.assert_allclose(b.contact, transform_points([g.contact], t_bc)[0], atol=1e-12)
    np.testing.assert_allclose(quaternion_to_rotation(b.quaternion_xyzw), b.rotation_matrix(), atol=1e-12)
    # poses: one or a stack
    stack = np.stack([t_c_g, t_c_g @ rigid([0, 0, 1.0], [0, 0, 0.01])])
    np.testing.assert_allclose(to_base_frame(stack, t_bc), t_bc @ stack, atol=1e-12)
    np.testing.assert_allclose(to_base_frame(t_c_g, t_bc), t_bc @ t_c_g, atol=1e-12)
    # lists and responses; frames compose; the inverse undoes
    response = DetectResponse(grasps=[g, g])
    assert len(to_base_frame(response, t_bc)) == 2 and to_base_frame([], t_bc) == []
    t2 = rigid(rng.normal(size=3), rng.normal(size=3))
    twice = to_base_frame(to_base_frame([g], t_bc), t2)[0]
    np.testing.assert_allclose(twice.pose_matrix(), (t2 @ t_bc) @ t_c_g, atol=1e-12)
    back = to_base_frame(b, invert_transform(t_bc))
    np.testing.assert_allclose(back.pose_matrix(), t_c_g, atol=1e-12)
    np.testing.assert_allclose(back.contact, g.contact, atol=1e-12)


def test_frames_are_checked():
    bad = np.eye(4)
    bad[0, 0] = 2.0
    for t in (bad, np.eye(3), np.full((4, 4), np.nan), np.diag([1.0, 1.0, -1.0, 1.0])):
        with pytest.raises(ValueError):
            to_base_frame(np.eye(4), t)
    with pytest.raises(ValueError, match="points"):
        transform_points(np.zeros((3, 4)), np.eye(4))


# --------------------------------------------------------------------------- waypoints


def test_pregrasp_backs_off_along_the_approach_and_retreat_lifts():
    t = rigid(Rotation.from_euler("xyz", [0.4, 2.6, 0.3]).as_rotvec(), [0.4, -0.1, 0.12])
    original = t.copy()
    w = pregrasp_waypoints(t, approach_distance=0.08, retreat_height=0.15)
    approach = t[:3, 2]
    np.testing.assert_allclose(w.pregrasp[:3, 3], t[:3, 3] - 0.08 * approach, atol=1e-15)
    np.testing.assert_allclose(w.retreat[:3, 3], t[:3, 3] + [0, 0, 0.15], atol=1e-15)
    for pose in w:
        np.testing.assert_array_equal(pose[:3, :3], t[:3, :3])
    np.testing.assert_array_equal(w.grasp, t)
    np.testing.assert_array_equal(t, original)  # not modified
    assert np.linalg.norm(w.pregrasp[:3, 3] - w.grasp[:3, 3]) == pytest.approx(0.08)
    top_down = rigid([np.pi, 0, 0], [0.3, 0.0, 0.1])  # z down: backing off is going up
    assert pregrasp_waypoints(top_down).pregrasp[2, 3] == pytest.approx(0.2)
    with pytest.raises(ValueError):
        pregrasp_waypoints(t, approach_distance=-0.1)
    with pytest.raises(ValueError):
        pregrasp_waypoints(t, up=(0, 0, 2))


# --------------------------------------------------------------------------- UR


def test_ur_pose_round_trips_and_applies_the_tool_offset():
    rng = np.random.default_rng(4)
    for _ in range(50):
        t_b_g = rigid(rng.normal(size=3), rng.uniform(-0.8, 0.8, 3))
        p = ur_pose(t_b_g)
        assert p.shape == (6,) and np.linalg.norm(p[3:]) <= np.pi + 1e-12
        np.testing.assert_allclose(ur_pose_to_matrix(p), t_b_g, atol=1e-12)
        offset = [0.0, 0.0, 0.15, 0.0, 0.0, -np.pi / 2]  # TCP at the flange, fingers closing along its x
        p_u = ur_pose(t_b_g, tool_offset=offset)
        t_b_u = ur_pose_to_matrix(p_u)
        np.testing.assert_allclose(t_b_u @ ur_pose_to_matrix(offset), t_b_g, atol=1e-12)
        # the flange sits 0.15 m behind the grasp TCP along the approach; hand y = flange x
        np.testing.assert_allclose(t_b_u[:3, 3], t_b_g[:3, 3] - 0.15 * t_b_g[:3, 2], atol=1e-12)
        np.testing.assert_allclose(t_b_u[:3, 0], t_b_g[:3, 1], atol=1e-12)
        np.testing.assert_allclose(ur_pose(t_b_g, tool_offset=ur_pose_to_matrix(offset)), p_u, atol=1e-12)
    stack = np.stack([rigid(rng.normal(size=3), rng.normal(size=3)) for _ in range(3)])
    assert ur_pose(stack).shape == (3, 6)


def test_urscript_strings():
    top_down = rigid([np.pi, 0, 0], [0.4, -0.1, 0.05])
    assert urscript_pose(top_down) == "p[0.400000, -0.100000, 0.050000, 3.141593, 0.000000, 0.000000]"
    assert urscript_pose(np.eye(4), digits=3) == "p[0.000, 0.000, 0.000, 0.000, 0.000, 0.000]"
    assert urscript_movel(np.eye(4), a=0.3, v=0.05, digits=1) == (
        "movel(p[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], a=0.3, v=0.05)"
    )
    with pytest.raises(ValueError):
        ur_pose_to_matrix([0, 0, 0])
    with pytest.raises(ValueError):
        urscript_movel(np.eye(4), v=0)


# --------------------------------------------------------------------------- pick sequence


def test_half_turn_swaps_the_fingers_and_keeps_the_approach():
    t = rigid([0.3, 2.8, -0.4], [0.5, 0.1, 0.2])
    h = half_turn(t)
    np.testing.assert_allclose(h[:3, :3], t[:3, :3] @ Rotation.from_euler("z", np.pi).as_matrix(), atol=1e-15)
    np.testing.assert_array_equal(h[:3, 2:], t[:3, 2:])
    np.testing.assert_array_equal(half_turn(h), t)


def test_wrist_friendly_points_the_hand_x_away_from_the_base():
    rng = np.random.default_rng(5)
    for _ in range(100):
        t = rigid(rng.normal(size=3), [*rng.uniform(-0.8, 0.8, 2), rng.uniform(0.0, 0.3)])
        chosen = wrist_friendly(t)
        assert chosen[:3, 0] @ np.array([*t[:2, 3], 0.0]) >= 0
        np.testing.assert_array_equal(wrist_friendly(half_turn(t)), chosen)  # either half-turn in, one out
        assert any(np.array_equal(chosen, c) for c in (t, half_turn(t)))
    # The robot's base elsewhere: the rule is about the base, not the cloud's origin.
    t = rigid([np.pi, 0, 0], [0.5, 0.0, 0.1])  # top-down, hand x = +x, the TCP 0.5 m along +x
    assert np.array_equal(wrist_friendly(t), t)
    np.testing.assert_array_equal(wrist_friendly(t, t_base_robot=rigid([0, 0, 0], [1.0, 0, 0])), half_turn(t))


def test_pick_poses_are_pregrasp_grasp_lift_retreat():
    t = rigid(Rotation.from_euler("xyz", [0.4, 2.6, 0.3]).as_rotvec(), [0.4, -0.1, 0.12])
    pre, grasp, lift, retreat = pick_poses(t)
    np.testing.assert_array_equal(grasp, t)
    np.testing.assert_allclose(pre[:3, 3], t[:3, 3] - 0.05 * t[:3, 2], atol=1e-15)  # 5 cm back
    np.testing.assert_allclose(lift[:3, 3], t[:3, 3] + [0, 0, 0.10], atol=1e-15)  # 10 cm up
    np.testing.assert_allclose(retreat[:3, 3], lift[:3, 3] - 0.05 * t[:3, 2], atol=1e-15)
    assert all(np.array_equal(p[:3, :3], t[:3, :3]) for p in (pre, lift, retreat))
    assert len(pick_poses(t, pregrasp_distance=0.0, lift_height=0.2, retreat_distance=0.0)) == 4
    with pytest.raises(ValueError):
        pick_poses(t, retreat_distance=-0.01)


# --------------------------------------------------------------------------- UR kinematics


@pytest.mark.parametrize("arm", [UR5, UR5E], ids=lambda a: a.name)
def test_ik_of_fk_gives_the_pose_and_the_joints_back(arm):
    rng = np.random.default_rng(6)
    counts = []
    for _ in range(300):
        q = rng.uniform(-np.pi, np.pi, 6)
        pose = ur_forward(q, arm)
        solutions = ur_inverse(pose, arm)
        counts.append(len(solutions))
        assert 1 <= len(solutions) <= 8
        np.testing.assert_allclose(ur_forward(solutions, arm), np.broadcast_to(pose, (len(solutions), 4, 4)),
                                   atol=1e-9)  # FK(IK(pose)) == pose, every branch
        gap = np.abs(np.angle(np.exp(1j * (solutions - q)))).max(axis=1)
        assert gap.min() < 1e-7  # the joints the pose came from are among the solutions
        np.testing.assert_allclose(ur_nearest_solution(solutions, q, arm), q, atol=1e-7)
    assert max(counts) == 8  # away from the boundaries, the eight branches


@pytest.mark.parametrize("arm", [UR5, UR5E], ids=lambda a: a.name)
def test_poses_out_of_reach_have_no_solution_and_are_filtered(arm):
    far = rigid([np.pi, 0, 0], [2.0, 0.0, 0.1])  # 2 m away: beyond the ~0.85 m reach
    assert ur_inverse(far, arm).shape == (0, 6)
    assert ur_inverse(rigid([np.pi, 0, 0], [0.0, 0.0, 0.3]), arm).shape == (0, 6)  # the wrist inside the base
    near = rigid([np.pi, 0, 0], [0.45, 0.1, 0.1])  # a top-down grasp half a metre away
    assert reachable_pick(far, arm=arm) is None
    pick = reachable_pick(np.stack([far, near]), arm=arm)
    assert pick is not None and pick.index == 1 and pick.joints.shape == (4, 6)
    flange = np.eye(4)
    flange[2, 3] = -0.15  # the default hand: the TCP 0.15 m along the flange's z
    for pose, q in zip(pick.poses, pick.joints):
        np.testing.assert_allclose(ur_forward(q, arm), pose @ flange, atol=1e-9)
    lo, hi = arm.joint_limits
    assert ((pick.joints >= lo) & (pick.joints <= hi)).all()
    assert np.abs(np.diff(pick.joints, axis=0)).max() < 1.0  # one branch along the pick, no wrist flip
    # The robot's base 2 m away: nothing is reachable; moved next to it, the grasp is.
    assert reachable_pick(near, arm=arm, t_world_base=rigid([0, 0, 0], [-1.6, 0, 0])) is None
    assert reachable_pick(near, arm=arm, t_world_base=rigid([0, 0, 0.5], [0.1, -0.3, 0])) is not None


def test_nearest_solution_shifts_by_whole_turns_within_the_limits():
    q = np.array([0.1, -1.0, 1.0, -1.5, -1.5, 3.0])
    ref = np.array([0.0, -1.0, 1.0, -1.5, -1.5, -3.0])
    near = ur_nearest_solution(q[None], ref)
    np.testing.assert_allclose(near, q - [0, 0, 0, 0, 0, 2 * np.pi])  # 3.0 as 3.0 - 2 pi, next to -3.0
    assert ur_nearest_solution(np.zeros((0, 6)), UR_HOME) is None


# --------------------------------------------------------------------------- the UR5 example, end to end

MOVEL = re.compile(
    r"^movel\(p\[(?P<pose>[-\d.]+(?:, [-\d.]+){5})\], a=(?P<a>[\d.]+), v=(?P<v>[\d.]+)\)  # (?P<name>[\w-]+)"
)


def _example():
    spec = importlib.util.spec_from_file_location("ur5_pick", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_reads_vectors_that_start_with_a_minus_sign():
    from orbitgrasp_client.cli import join_vector_values

    args = _example()._parser().parse_args(join_vector_values(["--camera", "-0.24,0.48,0.32"]))
    assert args.camera == "-0.24,0.48,0.32"


@pytest.fixture(scope="module")
def rendered_view():
    """A packed scene of 3 built-in objects rendered by PyBullet: ``(depth, camera)``."""
    from orbitgrasp.simulator.bullet import World
    from orbitgrasp.simulator.camera import random_view, render
    from orbitgrasp.simulator.objects import ObjectSet
    from orbitgrasp.simulator.scene import Scene

    rng = np.random.default_rng(11)
    with World() as world:
        scene = Scene(world)
        scene.setup_table()
        scene.generate("packed", ObjectSet.builtin("packed", "test"), 3, rng)
        camera = random_view(rng)
        image = render(world, camera)
    return image.depth, camera


@pytest.mark.parametrize("arm", [UR5, UR5E], ids=lambda a: a.name)
def test_example_turns_a_depth_image_into_reachable_movel_lines(server_url, rendered_view, tmp_path, capsys, arm):
    from orbitgrasp.simulator.scene import TABLE_HEIGHT

    # server_url: a real server on a free port (conftest's start_server).
    depth, camera = rendered_view
    # The robot stands beside the table, turned to face it: world = T_world_base @ base.
    t_world_base = rigid([0.0, 0.0, np.pi], [0.6, 0.15, 0.0])
    t_base_camera = invert_transform(t_world_base) @ camera.t_world_camera
    np.save(tmp_path / "depth.npy", depth)
    np.save(tmp_path / "t_base_camera.npy", t_base_camera)
    k = camera.intrinsics
    position = t_base_camera[:3, 3]
    rc = _example().main([
        "--url", server_url, "--depth", str(tmp_path / "depth.npy"),
        "--intrinsics", f"{k.fx},{k.fy},{k.cx},{k.cy}", "--t-base-camera", str(tmp_path / "t_base_camera.npy"),
        "--camera", ",".join(f"{v:.6f}" for v in position), "--table-height", str(TABLE_HEIGHT),
        "--arm", arm.name, "--speed", "0.2",
    ])
    out = capsys.readouterr()
    assert rc == 0, out.err
    lines = [m for m in map(MOVEL.match, out.out.splitlines()) if m]
    assert [m["name"] for m in lines] == ["pre-grasp", "grasp", "lift", "retreat"]
    assert [float(m["v"]) for m in lines] == [0.2, 0.1, 0.1, 0.2] and {m["a"] for m in lines} == {"0.5"}
    poses = [ur_pose_to_matrix([float(v) for v in m["pose"].split(", ")]) for m in lines]
    tcp = ur_pose_to_matrix([0, 0, 0.15, 0, 0, 0])  # the example's default controller TCP (the 2F-85's)
    for pose in poses:
        assert len(ur_inverse(pose @ invert_transform(tcp), arm, tolerance=1e-5)) > 0  # within reach
    pre, grasp, lift, _ = poses
    approach = grasp[:3, 2]
    np.testing.assert_allclose(pre[:3, 3], grasp[:3, 3] - 0.05 * approach, atol=2e-6)
    np.testing.assert_allclose(lift[:3, 3], grasp[:3, 3] + [0, 0, 0.10], atol=2e-6)
    # The grasp lies on the table's objects, seen from the base: in front of the robot, above the table.
    world_tcp = t_world_base @ grasp[:, 3]
    assert 0.0 <= world_tcp[0] <= 0.3 and 0.0 <= world_tcp[1] <= 0.3 and world_tcp[2] > TABLE_HEIGHT
    assert "width 85.0 mm" in out.out  # the 2F-85's opening: the service decoded for that gripper
