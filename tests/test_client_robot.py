"""``orbitgrasp_client.robot``: frames, waypoints, UR poses; rotations against scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from orbitgrasp_client import DetectResponse, Grasp
from orbitgrasp_client.robot import (
    invert_transform,
    pregrasp_waypoints,
    quaternion_to_rotation,
    rotation_to_quaternion,
    rotation_to_rotvec,
    rotvec_to_rotation,
    to_base_frame,
    transform_points,
    ur_pose,
    ur_pose_to_matrix,
    urscript_movel,
    urscript_pose,
)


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
