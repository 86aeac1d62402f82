"""Grasps for an arm beside the camera: base frame, waypoints, UR poses (numpy only).

Frames (``T_a_b`` maps coordinates in frame ``b`` to frame ``a``; 4×4 homogeneous,
metres):

- **cloud frame** ``C``: the frame the cloud was sent to the service in (z up); the
  service's grasps are ``T_C_grasp``. With a camera beside the arm it is often a frame
  fixed to the camera's mount, or the world.
- **base** ``B``: the robot's base frame (for a UR, the controller's ``base``). The
  extrinsic ``T_B_C`` (hand-eye calibration) takes grasps there: :func:`to_base_frame`.
- **hand** ``G`` (the service's convention): z = approach direction, y = closing
  direction (along the contact normal), x = y × z, origin = the grasp's tool centre point
  (TCP), between the finger pads, 9.7 mm behind the fingertips for the Panda hand.
- **UR TCP** ``U``: the TCP configured on the controller (Installation › TCP, or
  ``set_tcp(p[...])``), relative to the tool flange. ``movel(p)`` moves ``U`` to ``p``
  in ``B``. The *tool offset* ``T_U_G`` is the hand frame in ``U``: identity when the
  controller's TCP is the grasp TCP with the same axes (z along the approach, y along
  the closing direction); see :func:`ur_pose`.

Rotations: quaternions ``(x, y, z, w)`` with ``w >= 0``; rotation vectors (axis-angle,
UR's ``rx, ry, rz``) ``r = angle * axis`` with ``angle`` in ``[0, π]``, radians.
Functions take one ``(4, 4)`` pose or a stack ``(..., 4, 4)`` where stated, and never
modify their arguments.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple, overload

import numpy as np

from ._types import DetectResponse, Grasp

__all__ = [
    "UR5",
    "UR5E",
    "UR_ARMS",
    "UR_HOME",
    "ReachablePick",
    "URArm",
    "Waypoints",
    "half_turn",
    "invert_transform",
    "pick_poses",
    "pregrasp_waypoints",
    "quaternion_to_rotation",
    "reachable_pick",
    "rotation_to_quaternion",
    "rotation_to_rotvec",
    "rotvec_to_rotation",
    "to_base_frame",
    "transform_points",
    "ur_forward",
    "ur_inverse",
    "ur_nearest_solution",
    "ur_pose",
    "ur_pose_to_matrix",
    "urscript_movel",
    "urscript_pose",
    "wrist_friendly",
]

#: Tolerance for "is a rigid transform" (orthonormality, last row).
_RIGID_ATOL = 1e-5


def _transforms(t: Any, name: str) -> np.ndarray:
    """``(..., 4, 4)`` float64 rigid transforms, checked (``ValueError`` naming ``name``)."""
    m = np.asarray(t, dtype=np.float64)
    if m.ndim < 2 or m.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must be a 4x4 transform (or a stack of them), got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError(f"{name} has non-finite entries")
    if not np.allclose(m[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_ATOL):
        raise ValueError(f"{name}: the last row must be [0, 0, 0, 1]")
    r = m[..., :3, :3]
    eye = np.broadcast_to(np.eye(3), r.shape)
    if not np.allclose(r @ np.swapaxes(r, -1, -2), eye, atol=_RIGID_ATOL) or (np.linalg.det(r) <= 0).any():
        raise ValueError(f"{name}: the rotation part is not a proper rotation (orthonormal, det +1)")
    return m


def invert_transform(t: Any) -> np.ndarray:
    """``T_b_a`` from ``T_a_b``: ``(..., 4, 4)`` -> ``(..., 4, 4)`` (exact for rigid transforms)."""
    m = _transforms(t, "transform")
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ m[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(points: Any, t_a_b: Any) -> np.ndarray:
    """Points ``(N, 3)`` in frame ``b`` -> ``(N, 3)`` float64 in frame ``a``."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    m = _transforms(t_a_b, "T")
    if m.shape != (4, 4):
        raise ValueError(f"T must be one 4x4 transform, got {m.shape}")
    return p @ m[:3, :3].T + m[:3, 3]


# --------------------------------------------------------------------------- rotations


def rotation_to_quaternion(r: Any) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` ``(x, y, z, w)``,
    ``w >= 0``. Shepperd's method: accurate for every angle, 0 and π included."""
    m = np.asarray(r, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation must have shape (..., 3, 3), got {m.shape}")
    flat = m.reshape(-1, 3, 3)
    q = np.empty((flat.shape[0], 4))
    diag = np.einsum("nii->ni", flat)
    trace = diag.sum(axis=1)
    case = np.argmax(np.column_stack([trace, diag]), axis=1)
    # Off-diagonal sums and differences: m[i, j] + m[j, i] and m[i, j] - m[j, i].
    def s(i: int, j: int, rows: np.ndarray) -> np.ndarray:
        return flat[rows, i, j] + flat[rows, j, i]

    def d(i: int, j: int, rows: np.ndarray) -> np.ndarray:
        return flat[rows, i, j] - flat[rows, j, i]

    rows = case == 0
    k = 2.0 * np.sqrt(1.0 + trace[rows])  # 4 w
    q[rows] = np.column_stack([d(2, 1, rows) / k, d(0, 2, rows) / k, d(1, 0, rows) / k, k / 4.0])
    for axis in range(3):
        rows = case == axis + 1
        a, b = (axis + 1) % 3, (axis + 2) % 3
        k = 2.0 * np.sqrt(1.0 + 2.0 * diag[rows, axis] - trace[rows])  # 4 q_axis
        out = np.empty((int(rows.sum()), 4))
        out[:, axis] = k / 4.0
        out[:, a] = s(axis, a, rows) / k
        out[:, b] = s(axis, b, rows) / k
        out[:, 3] = d(b, a, rows) / k
        q[rows] = out
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(*m.shape[:-2], 4)


def quaternion_to_rotation(q: Any) -> np.ndarray:
    """Quaternions ``(..., 4)`` ``(x, y, z, w)`` (normalised here) -> ``(..., 3, 3)``."""
    v = np.asarray(q, dtype=np.float64)
    if v.shape[-1] != 4:
        raise ValueError(f"quaternion must have shape (..., 4), got {v.shape}")
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if (norm < 1e-12).any():
        raise ValueError("quaternion of zero length")
    x, y, z, w = np.moveaxis(v / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_to_rotvec(r: Any) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` -> rotation vectors ``(..., 3)``, angle in ``[0, π]``.

    Through the quaternion ``(v, w)``, ``w >= 0``: ``angle = 2 atan2(|v|, w)``, which is
    well conditioned near 0 (``r ≈ 2 v``) and near π (``w ≈ 0``, the axis is ``v``). At
    exactly π, ``r`` and ``-r`` are the same rotation; either may be returned.
    """
    q = rotation_to_quaternion(r)
    v, w = q[..., :3], q[..., 3:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    # angle / s -> 2 / w (1 + s^2 / (3 w^2) + ...) as s -> 0, where w -> 1.
    scale = np.where(small, 2.0 / np.maximum(w, 1e-300), angle / np.where(small, 1.0, s))
    return v * scale


def rotvec_to_rotation(rotvec: Any) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (radians) -> rotation matrices ``(..., 3, 3)``
    (Rodrigues, with the small-angle series below 1e-6 rad)."""
    r = np.asarray(rotvec, dtype=np.float64)
    if r.shape[-1] != 3:
        raise ValueError(f"rotation vector must have shape (..., 3), got {r.shape}")
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    zero = np.zeros(r.shape[:-1])
    k = np.stack(
        [
            np.stack([zero, -r[..., 2], r[..., 1]], -1),
            np.stack([r[..., 2], zero, -r[..., 0]], -1),
            np.stack([-r[..., 1], r[..., 0], zero], -1),
        ],
        -2,
    )
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * k + b * (k @ k)


# --------------------------------------------------------------------------- base frame


@overload
def to_base_frame(grasps: Grasp, t_base_camera: Any) -> Grasp: ...
@overload
def to_base_frame(grasps: DetectResponse | Sequence[Grasp], t_base_camera: Any) -> list[Grasp]: ...
@overload
def to_base_frame(grasps: np.ndarray, t_base_camera: Any) -> np.ndarray: ...


def to_base_frame(grasps: Any, t_base_camera: Any) -> Any:
    """Grasps in the cloud's frame ``C`` -> the robot base frame ``B``.

    Args:
        grasps: a :class:`Grasp`, a sequence of them or a :class:`DetectResponse` (->
            ``list[Grasp]``), or poses ``T_C_grasp`` ``(4, 4)`` / ``(G, 4, 4)`` (-> the same
            shape, ``T_B_grasp``).
        t_base_camera: ``T_B_C`` ``(4, 4)``, the cloud frame's pose in the base frame
            (the camera extrinsic when the cloud was sent in the camera's frame).

    A grasp's pose, position, contact and normal are transformed (its quaternion
    recomputed, ``w >= 0``); width and quality are frame-free.
    """
    t = _transforms(t_base_camera, "t_base_camera")
    if t.shape != (4, 4):
        raise ValueError(f"t_base_camera must be one 4x4 transform, got {t.shape}")
    if isinstance(grasps, Grasp):
        return _grasp_to(grasps, t)
    if isinstance(grasps, DetectResponse):
        return [_grasp_to(g, t) for g in grasps.grasps]
    if isinstance(grasps, Sequence) and all(isinstance(g, Grasp) for g in grasps):
        return [_grasp_to(g, t) for g in grasps]
    poses = _transforms(grasps, "grasps")
    return t @ poses


def _grasp_to(g: Grasp, t: np.ndarray) -> Grasp:
    pose = t @ g.pose_matrix()
    r = t[:3, :3]
    return Grasp(
        pose=pose.tolist(),
        position=tuple(pose[:3, 3]),
        quaternion_xyzw=tuple(rotation_to_quaternion(pose[:3, :3])),
        width=g.width,
        quality=g.quality,
        contact=tuple(r @ np.asarray(g.contact) + t[:3, 3]),
        normal=tuple(r @ np.asarray(g.normal)),
    )


# --------------------------------------------------------------------------- waypoints


class Waypoints(NamedTuple):
    """The three poses of a pick, each ``(4, 4)`` ``T_B_grasp`` (hand frame), in order."""

    pregrasp: np.ndarray
    """The grasp backed off by ``approach_distance`` along the approach (hand -z)."""
    grasp: np.ndarray
    """The grasp: close the gripper here."""
    retreat: np.ndarray
    """The grasp lifted by ``retreat_height`` along ``up``, same orientation."""


def pregrasp_waypoints(
    t_base_grasp: Any,
    *,
    approach_distance: float = 0.1,
    retreat_height: float = 0.1,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> Waypoints:
    """Pre-grasp, grasp and retreat poses for one grasp ``(4, 4)`` in the base frame.

    The arm moves linearly from ``pregrasp`` to ``grasp`` (along the approach, hand z),
    closes, and lifts straight up (``up``, base frame, unit) to ``retreat``: lifting
    rather than backing out along a tilted approach keeps the object from dragging over
    its neighbours. For a top-down grasp both are the same direction.

    Args:
        approach_distance: metres from pre-grasp to grasp, >= 0.
        retreat_height: metres from grasp to retreat, >= 0.
        up: the base frame's up direction.
    """
    t = _transforms(t_base_grasp, "t_base_grasp")
    if t.shape != (4, 4):
        raise ValueError(f"t_base_grasp must be one 4x4 pose, got {t.shape}")
    if not (approach_distance >= 0.0 and retreat_height >= 0.0):
        raise ValueError("approach_distance and retreat_height must be >= 0")
    u = np.asarray(up, dtype=np.float64)
    if u.shape != (3,) or not np.isclose(np.linalg.norm(u), 1.0, atol=1e-6):
        raise ValueError(f"up must be a unit 3-vector, got {up}")
    pregrasp, retreat = t.copy(), t.copy()
    pregrasp[:3, 3] -= approach_distance * t[:3, 2]
    retreat[:3, 3] += retreat_height * u
    return Waypoints(pregrasp, t.copy(), retreat)


# --------------------------------------------------------------------------- UR


def ur_pose_to_matrix(pose: Any) -> np.ndarray:
    """A UR pose ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in radians) -> ``(4, 4)``."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (6,) or not np.isfinite(p).all():
        raise ValueError(f"a UR pose is 6 finite numbers [x, y, z, rx, ry, rz], got {pose!r}")
    t = np.eye(4)
    t[:3, :3] = rotvec_to_rotation(p[3:])
    t[:3, 3] = p[:3]
    return t


def _tool_offset(tool_offset: Any) -> np.ndarray:
    if tool_offset is None:
        return np.eye(4)
    m = np.asarray(tool_offset, dtype=np.float64)
    if m.shape == (6,):
        return ur_pose_to_matrix(m)
    t = _transforms(m, "tool_offset")
    if t.shape != (4, 4):
        raise ValueError(f"tool_offset must be a 4x4 transform or 6 numbers, got shape {m.shape}")
    return t


def ur_pose(t_base_grasp: Any, *, tool_offset: Any = None) -> np.ndarray:
    """The UR pose ``[x, y, z, rx, ry, rz]`` that brings the hand frame to ``t_base_grasp``.

    Args:
        t_base_grasp: ``(4, 4)`` (or ``(..., 4, 4)``) hand poses ``T_B_G`` in the base frame.
        tool_offset: ``T_U_G``, the hand frame (grasp TCP, hand axes) in the UR TCP frame,
            as a ``(4, 4)`` transform or a UR pose ``[x, y, z, rx, ry, rz]``; ``None``:
            identity, i.e. the controller's TCP is set to the grasp TCP with z along the
            approach and y along the closing direction. Example: the controller's TCP is
            at the flange (``p[0, 0, 0, 0, 0, 0]``) and the grasp TCP lies 0.15 m along
            the flange's z with the fingers closing along the flange's x: ``tool_offset =
            [0, 0, 0.15, 0, 0, -pi/2]`` (hand y = UR x, hand z = UR z).

    Returns:
        ``(6,)`` (or ``(..., 6)``) float64: the pose of the UR TCP ``T_B_U = T_B_G
        inv(T_U_G)`` in metres and a rotation vector in radians (angle in ``[0, π]``), as
        ``movel`` takes it.
    """
    t = _transforms(t_base_grasp, "t_base_grasp")
    t_b_u = t @ invert_transform(_tool_offset(tool_offset))
    return np.concatenate([t_b_u[..., :3, 3], rotation_to_rotvec(t_b_u[..., :3, :3])], axis=-1)


def urscript_pose(t_base_grasp: Any, *, tool_offset: Any = None, digits: int = 6) -> str:
    """``"p[x, y, z, rx, ry, rz]"`` (URScript pose literal) of :func:`ur_pose`, one pose;
    ``digits`` decimals (6: micrometres and microradians)."""
    p = ur_pose(t_base_grasp, tool_offset=tool_offset)
    if p.shape != (6,):
        raise ValueError("urscript_pose takes one 4x4 pose")
    rounded = np.round(p, digits) + 0.0  # + 0.0: no "-0.000000"
    return "p[" + ", ".join(f"{v:.{digits}f}" for v in rounded) + "]"


def urscript_movel(
    t_base_grasp: Any, *, tool_offset: Any = None, a: float = 0.5, v: float = 0.1, digits: int = 6
) -> str:
    """``"movel(p[...], a=..., v=...)"``: a linear move of the UR TCP to :func:`urscript_pose`,
    tool acceleration ``a`` (m/s²) and speed ``v`` (m/s)."""
    if not (a > 0 and v > 0):
        raise ValueError("a and v must be > 0")
    return f"movel({urscript_pose(t_base_grasp, tool_offset=tool_offset, digits=digits)}, a={a:g}, v={v:g})"


# --------------------------------------------------------------------------- pick sequence


def half_turn(t_base_grasp: Any) -> np.ndarray:
    """The same parallel-jaw grasp with the fingers swapped: ``T @ Rz(π)`` (hand x and y
    negated, approach and TCP unchanged). ``(..., 4, 4)`` -> ``(..., 4, 4)``."""
    t = _transforms(t_base_grasp, "t_base_grasp").copy()
    t[..., :3, :2] *= -1.0
    return t


def wrist_friendly(t_base_grasp: Any, *, t_base_robot: Any = None) -> np.ndarray:
    """Of a grasp ``T`` and its :func:`half_turn`, the one whose hand x axis points away from
    the robot: ``(4, 4)`` -> ``(4, 4)``.

    A parallel gripper grasps the same with either finger on either side, and the two
    poses differ by π about the approach, which is joint 6 of a UR (with the flange x
    along the hand x, as with a 2F-85 mounted straight). The rule: with ``u`` the
    horizontal direction from the robot base's origin (``t_base_robot``, default: the
    frame of ``t_base_grasp``) to the TCP, keep the pose whose hand x has ``x · u >= 0``;
    when ``x`` is (nearly, ``|x · u| < 1e-6``) perpendicular to ``u``, or the TCP is
    above the base's origin, the one whose x points down (``x_z <= 0``), then along the
    base's +y. The same grasp always gives the same answer, and neighbouring grasps do
    not swap the wrist back and forth. :func:`reachable_pick` tries the other half-turn
    when this one is out of the arm's reach.
    """
    t = _transforms(t_base_grasp, "t_base_grasp")
    if t.shape != (4, 4):
        raise ValueError(f"t_base_grasp must be one 4x4 pose, got {t.shape}")
    base = np.eye(4) if t_base_robot is None else _transforms(t_base_robot, "t_base_robot")
    local = invert_transform(base) @ t  # the grasp in the robot's base frame
    x, p = local[:3, 0], local[:3, 3]
    horizontal = np.array([p[0], p[1], 0.0])
    norm = np.linalg.norm(horizontal)
    for score in (x @ horizontal / norm if norm > 1e-9 else 0.0, -x[2], x[1]):
        if abs(score) >= 1e-6:
            return t.copy() if score > 0 else half_turn(t)
    return t.copy()


def pick_poses(
    t_base_grasp: Any,
    *,
    pregrasp_distance: float = 0.05,
    lift_height: float = 0.10,
    retreat_distance: float = 0.05,
    up: Sequence[float] = (0.0, 0.0, 1.0),
) -> list[np.ndarray]:
    """``[pregrasp, grasp, lift, retreat]``: the hand poses ``(4, 4)`` of one pick, in the
    base frame, each with the grasp's orientation.

    - ``pregrasp``: ``pregrasp_distance`` back along the approach (hand -z): the arm
      moves from there linearly to the grasp;
    - ``grasp``: close the gripper here;
    - ``lift``: ``lift_height`` straight up (``up``) from the grasp, with the object;
    - ``retreat``: ``retreat_distance`` further back along the approach from the lift,
      away from the neighbours (straight up again for a top-down grasp).

    Distances in metres, each >= 0 (see :func:`pregrasp_waypoints`).
    """
    if not retreat_distance >= 0.0:
        raise ValueError("retreat_distance must be >= 0")
    w = pregrasp_waypoints(t_base_grasp, approach_distance=pregrasp_distance, retreat_height=lift_height, up=up)
    retreat = w.retreat.copy()
    retreat[:3, 3] -= retreat_distance * w.grasp[:3, 2]
    return [w.pregrasp, w.grasp, w.retreat, retreat]


# --------------------------------------------------------------------------- UR kinematics


class URArm(NamedTuple):
    """A Universal Robots arm's standard Denavit-Hartenberg parameters (metres, radians)
    and joint limits: ``T_base_flange = A1 ... A6``, ``A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.

    The base frame is the controller's ``base`` (the frame of ``movel`` poses; ROS's
    ``base_link`` is this frame turned by π about z), the last frame the tool flange
    (``tool0``), z out of the flange.
    """

    name: str
    d: tuple[float, float, float, float, float, float]
    a: tuple[float, float, float, float, float, float]
    alpha: tuple[float, float, float, float, float, float]
    joint_limits: tuple[float, float] = (-2.0 * np.pi, 2.0 * np.pi)


_UR_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
#: UR5 (CB3) and UR5e, the DH parameters Universal Robots publishes; every joint ±360°.
UR5 = URArm("ur5", (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823), (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0), _UR_ALPHA)
UR5E = URArm("ur5e", (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996), (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0), _UR_ALPHA)
UR_ARMS = {"ur5": UR5, "ur5e": UR5E}


def _dh(q: np.ndarray, d: float, a: float, alpha: float) -> np.ndarray:
    """``(..., 4, 4)`` DH transforms for joint angles ``q`` ``(...)``."""
    c, s = np.cos(q), np.sin(q)
    ca, sa = np.cos(alpha), np.sin(alpha)
    t = np.zeros((*np.shape(q), 4, 4))
    t[..., 0, 0], t[..., 0, 1], t[..., 0, 2], t[..., 0, 3] = c, -s * ca, s * sa, a * c
    t[..., 1, 0], t[..., 1, 1], t[..., 1, 2], t[..., 1, 3] = s, c * ca, -c * sa, a * s
    t[..., 2, 1], t[..., 2, 2], t[..., 2, 3] = sa, ca, d
    t[..., 3, 3] = 1.0
    return t


def ur_forward(q: Any, arm: URArm = UR5) -> np.ndarray:
    """Joint angles ``(..., 6)`` (radians) -> ``T_base_flange`` ``(..., 4, 4)``."""
    joints = np.asarray(q, dtype=np.float64)
    if joints.shape[-1:] != (6,):
        raise ValueError(f"q must have shape (..., 6), got {joints.shape}")
    t = np.broadcast_to(np.eye(4), (*joints.shape[:-1], 4, 4)).copy()
    for i in range(6):
        t = t @ _dh(joints[..., i], arm.d[i], arm.a[i], arm.alpha[i])
    return t


def _wrap(angle: np.ndarray | float) -> np.ndarray:
    """Angles to ``(-π, π]``."""
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=np.float64), 2.0 * np.pi)


def ur_inverse(t_base_flange: Any, arm: URArm = UR5, *, tolerance: float = 1e-6) -> np.ndarray:
    """Every joint solution ``(K, 6)``, ``K <= 8``, each angle in ``(-π, π]``, that puts the
    flange at ``t_base_flange`` ``(4, 4)``: the closed form for the UR's geometry (three
    parallel axes, an offset wrist), after Hawkins, "Analytic inverse kinematics for the
    Universal Robots UR-5/UR-10 arms" (2013): ``q1`` from the wrist centre, ``q5`` and
    ``q6`` from the flange's axes, then ``q2, q3`` as a planar two-link arm and ``q4``
    the rest of the planar rotation.

    Branches: shoulder left/right (``q1``), wrist up/down (``q5``), elbow up/down (``q3``).
    Solutions whose forward kinematics miss the pose by more than ``tolerance`` (metres,
    and radians of each axis) are dropped; an unreachable pose gives ``(0, 6)``. At the
    wrist singularity (``sin q5 = 0``, joints 4 and 6 aligned) ``q6 = 0`` is taken.
    Each angle may also be driven as ``q ± 2π`` within the joint limits
    (:func:`ur_nearest_solution` chooses).
    """
    t = _transforms(t_base_flange, "t_base_flange")
    if t.shape != (4, 4):
        raise ValueError(f"t_base_flange must be one 4x4 pose, got {t.shape}")
    _, _, _, d4, _, d6 = arm.d
    a2, a3 = arm.a[1], arm.a[2]
    p06 = t[:3, 3]
    p05 = p06 - d6 * t[:3, 2]
    r05 = float(np.hypot(p05[0], p05[1]))
    if r05 < abs(d4):
        return np.zeros((0, 6))
    t60 = invert_transform(t)
    out: list[list[float]] = []
    for s1 in (1.0, -1.0):
        q1 = np.arctan2(p05[1], p05[0]) + s1 * np.arccos(d4 / r05) + np.pi / 2
        c1, sn1 = np.cos(q1), np.sin(q1)
        c5 = (p06[0] * sn1 - p06[1] * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        for s5 in (1.0, -1.0):
            q5 = s5 * np.arccos(np.clip(c5, -1.0, 1.0))
            sn5 = np.sin(q5)
            if abs(sn5) < 1e-9:
                q6 = 0.0
            else:
                q6 = np.arctan2((-t60[1, 0] * sn1 + t60[1, 1] * c1) / sn5, (t60[0, 0] * sn1 - t60[0, 1] * c1) / sn5)
            t01 = _dh(np.float64(q1), arm.d[0], arm.a[0], arm.alpha[0])
            t45 = _dh(np.float64(q5), arm.d[4], arm.a[4], arm.alpha[4])
            t56 = _dh(np.float64(q6), arm.d[5], arm.a[5], arm.alpha[5])
            t14 = invert_transform(t01) @ t @ invert_transform(t45 @ t56)
            # Joints 2-4 are a planar arm in frame 1's xy plane: origin 4 at
            # a2 (cos q2, sin q2) + a3 (cos(q2 + q3), sin(q2 + q3)).
            p14 = t14[:3, 3]
            c3 = (p14[0] ** 2 + p14[1] ** 2 - a2**2 - a3**2) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9:
                continue
            for s3 in (1.0, -1.0):
                q3 = s3 * np.arccos(np.clip(c3, -1.0, 1.0))
                q2 = np.arctan2(p14[1], p14[0]) - np.arctan2(a3 * np.sin(q3), a2 + a3 * np.cos(q3))
                t12 = _dh(np.float64(q2), arm.d[1], arm.a[1], arm.alpha[1])
                t23 = _dh(np.float64(q3), arm.d[2], arm.a[2], arm.alpha[2])
                t34 = invert_transform(t12 @ t23) @ t14
                q4 = np.arctan2(t34[1, 0], t34[0, 0])
                out.append([q1, q2, q3, q4, q5, q6])
    if not out:
        return np.zeros((0, 6))
    q = _wrap(np.asarray(out))
    error = ur_forward(q, arm) - t
    good = (np.abs(error[:, :3, :]).max(axis=(1, 2)) <= tolerance)
    return q[good]


def ur_nearest_solution(solutions: Any, q_near: Any, arm: URArm = UR5) -> np.ndarray | None:
    """Of the IK ``solutions`` ``(K, 6)``, each joint shifted by a multiple of 2π within
    ``arm.joint_limits`` to lie nearest ``q_near`` ``(6,)``, the one nearest ``q_near``
    (largest joint move smallest, then the sum of moves); ``None`` when there is none."""
    sols = np.asarray(solutions, dtype=np.float64).reshape(-1, 6)
    ref = np.asarray(q_near, dtype=np.float64)
    if ref.shape != (6,):
        raise ValueError(f"q_near must have shape (6,), got {ref.shape}")
    if sols.shape[0] == 0:
        return None
    lo, hi = arm.joint_limits
    shifted = ref + _wrap(sols - ref)  # each joint within π of the reference
    shifted = np.where(shifted > hi, shifted - 2 * np.pi, np.where(shifted < lo, shifted + 2 * np.pi, shifted))
    inside = ((shifted >= lo - 1e-9) & (shifted <= hi + 1e-9)).all(axis=1)
    if not inside.any():
        return None
    shifted = shifted[inside]
    moves = np.abs(shifted - ref)
    best = np.lexsort((moves.sum(axis=1), moves.max(axis=1)))[0]
    return shifted[best]


#: A UR's usual pose above the table, looking down (radians): a reference for
#: :func:`ur_nearest_solution`.
UR_HOME = (0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)


class ReachablePick(NamedTuple):
    """A grasp an arm can execute: its rank among the candidates, the pick's hand poses
    (:func:`pick_poses`, base frame of the robot's ``movel``), and a joint solution for
    each pose ``(4, 6)`` (radians)."""

    index: int
    poses: list[np.ndarray]
    joints: np.ndarray


def reachable_pick(
    t_world_grasps: Any,
    *,
    arm: URArm = UR5,
    t_world_base: Any = None,
    t_flange_grasp: Any = None,
    q_near: Sequence[float] = UR_HOME,
    **pick: float,
) -> ReachablePick | None:
    """The first grasp (in the order given, best first) whose whole pick the arm reaches.

    Args:
        t_world_grasps: hand poses ``(4, 4)`` or ``(G, 4, 4)`` in the cloud's frame ``W``.
        arm: :data:`UR5` or :data:`UR5E`.
        t_world_base: ``T_W_B``, the robot base (the controller's ``base``) in ``W``;
            default identity.
        t_flange_grasp: ``T_flange_G``, the hand frame in the flange frame; default the
            Robotiq 2F-85 mounted straight: 0.15 m along the flange's z, the fingers
            closing along its y (identity rotation).
        q_near: joints the arm starts from; each pose's solution is the one nearest the
            previous pose's (the first: nearest ``q_near``).
        pick: :func:`pick_poses` distances (``pregrasp_distance``, ``lift_height``,
            ``retreat_distance``).

    Each grasp is first taken with :func:`wrist_friendly`'s half-turn, then with the
    other. Returns ``None`` when no grasp's pre-grasp, grasp, lift and retreat all have
    an IK solution within the joint limits.
    """
    poses = _transforms(t_world_grasps, "t_world_grasps").reshape(-1, 4, 4)
    t_w_b = np.eye(4) if t_world_base is None else _transforms(t_world_base, "t_world_base")
    if t_flange_grasp is None:
        t_f_g = np.eye(4)
        t_f_g[2, 3] = 0.15
    else:
        t_f_g = _transforms(t_flange_grasp, "t_flange_grasp")
    t_b_w = invert_transform(t_w_b)
    t_g_f = invert_transform(t_f_g)
    start = np.asarray(q_near, dtype=np.float64)
    for index, t_w_g in enumerate(poses):
        t_b_g = t_b_w @ t_w_g
        first = wrist_friendly(t_b_g)
        for candidate in (first, half_turn(first)):
            sequence = pick_poses(candidate, **pick)
            joints, q = [], start
            for pose in sequence:
                q = ur_nearest_solution(ur_inverse(pose @ t_g_f, arm), q, arm)
                if q is None:
                    break
                joints.append(q)
            else:
                return ReachablePick(index, sequence, np.asarray(joints))
    return None
