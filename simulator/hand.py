"""A floating parallel-jaw hand: loaded from a folder or built in, driven by a constraint.

Two built-in hands: the Franka Panda (boxes matching its collision meshes' bounds) and,
for any other :class:`~orbitgrasp.model.grasp.GripperSpec` (the Robotiq 2F-85), a hand
of boxes built from the spec itself (:func:`box_hand_urdf`): the body is the spec's
``palm_size`` from the flange forward, each finger a ``finger_box[0] x finger_box[1]``
box from the body's front face to the fingertips, its pad on the inner face, sliding
along +-y up to ``max_opening / 2``.

Frames (see :mod:`orbitgrasp.model.grasp` for the hand frame): the URDF link frame of
the hand sits at the flange, z along the approach; the fingers slide along +-y (the
Panda's from ``z = 0.0584``); the tool centre point (TCP) is ``spec.tcp_to_hand_origin``
ahead of the flange along z (0.1025 m for the Panda, 1 cm behind the fingertips; 0.15 m
for the 2F-85). PyBullet reports the centre-of-mass frame (4 cm ahead of the flange for
the Panda); :class:`~.bullet.World` converts, so everything here speaks of link frames
and TCPs.

The fingers are coupled by a gear constraint and both are driven (URDF mimic joints are
not enforced by PyBullet). The hand floats: a fixed constraint to the world, retargeted
step by step, moves it with bounded force, so it stops against obstacles instead of
tunnelling through them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from orbitgrasp.model.grasp import PANDA, GripperSpec

from ._cache import cache_root, write_text_once
from .bullet import World, invert, pose, translation

__all__ = ["HAND_HOME", "Hand", "box_hand_urdf", "box_hand_urdf_text", "builtin_hand_urdf", "resolve_hand_urdf"]

#: Where the hand waits between grasps: high above the workspace, pointing down.
HAND_HOME = pose((0.15, 0.15, 0.8), np.diag([1.0, -1.0, -1.0]))

_FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
_BOX_FINGER_JOINTS = ("finger_joint1", "finger_joint2")

# Geometry of the built-in hand (metres), matching the Panda's collision meshes' bounds:
# palm 6.3 x 20.1 cm wide, reaching 6.6 cm ahead of the flange; fingers 2.1 cm wide,
# 5.4 cm long from their joint origin at z = 0.0584, pads on the inner face (y = 0).
_BUILTIN_URDF = """<?xml version="1.0" ?>
<robot name="panda_hand_builtin">
  <link name="panda_hand">
    <inertial><origin xyz="0 0 0.04"/><mass value="0.81"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <visual><origin xyz="0 0 0.033"/><geometry><box size="0.063 0.201 0.066"/></geometry>
      <material name="grey"><color rgba="0.85 0.85 0.85 1"/></material></visual>
    <collision><origin xyz="0 0 0.033"/><geometry><box size="0.063 0.201 0.066"/></geometry></collision>
  </link>
  <joint name="panda_finger_joint1" type="prismatic">
    <parent link="panda_hand"/><child link="panda_leftfinger"/>
    <origin xyz="0 0 0.0584"/><axis xyz="0 1 0"/>
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>
  <link name="panda_leftfinger">
    <contact><friction_anchor/><stiffness value="30000.0"/><damping value="1000.0"/>
      <spinning_friction value="0.1"/><lateral_friction value="1.0"/></contact>
    <inertial><origin xyz="0 0.01 0.02"/><mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <visual><origin xyz="0 0.0105 0.0269"/><geometry><box size="0.021 0.021 0.0538"/></geometry></visual>
    <collision><origin xyz="0 0.0105 0.0269"/><geometry><box size="0.021 0.021 0.0538"/></geometry></collision>
  </link>
  <joint name="panda_finger_joint2" type="prismatic">
    <parent link="panda_hand"/><child link="panda_rightfinger"/>
    <origin xyz="0 0 0.0584"/><axis xyz="0 -1 0"/>
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>
  <link name="panda_rightfinger">
    <contact><friction_anchor/><stiffness value="30000.0"/><damping value="1000.0"/>
      <spinning_friction value="0.1"/><lateral_friction value="1.0"/></contact>
    <inertial><origin xyz="0 -0.01 0.02"/><mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <visual><origin xyz="0 -0.0105 0.0269"/><geometry><box size="0.021 0.021 0.0538"/></geometry></visual>
    <collision><origin xyz="0 -0.0105 0.0269"/><geometry><box size="0.021 0.021 0.0538"/></geometry></collision>
  </link>
</robot>
"""


_BOX_LINK = """  <link name="{name}">{contact}
    <inertial><origin xyz="{centre}"/><mass value="{mass}"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial>
    <visual><origin xyz="{centre}"/><geometry><box size="{size}"/></geometry></visual>
    <collision><origin xyz="{centre}"/><geometry><box size="{size}"/></geometry></collision>
  </link>
"""

# The fingers' contact parameters, the Panda URDF's.
_FINGER_CONTACT = """
    <contact><friction_anchor/><stiffness value="30000.0"/><damping value="1000.0"/>
      <spinning_friction value="0.1"/><lateral_friction value="1.0"/></contact>"""

_FINGER_JOINT = """  <joint name="{name}" type="prismatic">
    <parent link="hand"/><child link="{child}"/>
    <origin xyz="0 0 {z:.6g}"/><axis xyz="0 {sign} 0"/>
    <limit effort="20" lower="0.0" upper="{upper:.6g}" velocity="0.2"/>
  </joint>
"""


def _xyz(*values: float) -> str:
    return " ".join(f"{v:.6g}" for v in values)


def box_hand_urdf_text(spec: GripperSpec, name: str = "box_hand") -> str:
    """The URDF of a hand of boxes with the geometry of ``spec`` (see the module docstring).

    Links ``hand`` (the body, at the flange), ``left_finger`` and ``right_finger``; joints
    ``finger_joint1`` (+y) and ``finger_joint2`` (-y), each at ``max_opening / 2`` when open.
    """
    px, py, pz = spec.palm_size
    fx, fy, _ = spec.finger_box
    tip = spec.tcp_to_hand_origin + spec.tip_ahead_of_tcp  # fingertips ahead of the flange
    length = tip - pz
    if length <= 0:
        raise ValueError(f"the fingertips ({tip} m) must lie ahead of the body's front face ({pz} m)")
    parts = [f'<?xml version="1.0" ?>\n<robot name="{name}">\n']
    parts.append(_BOX_LINK.format(name="hand", contact="", centre=_xyz(0, 0, pz / 2), mass=0.81,
                                  size=_xyz(px, py, pz)))
    for joint, child, sign in (("finger_joint1", "left_finger", 1), ("finger_joint2", "right_finger", -1)):
        parts.append(_FINGER_JOINT.format(name=joint, child=child, z=pz, sign=sign, upper=spec.max_opening / 2))
        parts.append(_BOX_LINK.format(name=child, contact=_FINGER_CONTACT, centre=_xyz(0, sign * fy / 2, length / 2),
                                      mass=0.1, size=_xyz(fx, fy, length)))
    parts.append("</robot>\n")
    return "".join(parts)


def _cached(text: str, stem: str, cache_dir: Path | None) -> Path:
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    return write_text_once(cache_root(cache_dir) / "hand" / f"{stem}-{digest}.urdf", text)


def box_hand_urdf(spec: GripperSpec, cache_dir: Path | None = None) -> Path:
    """Write (once, atomically) and return :func:`box_hand_urdf_text` of ``spec``."""
    return _cached(box_hand_urdf_text(spec), "box_hand", cache_dir)


def builtin_hand_urdf(cache_dir: Path | None = None, spec: GripperSpec = PANDA) -> Path:
    """Write (once, atomically) and return the built-in hand's URDF: the Panda's, or for
    any other ``spec`` the hand of boxes built from it (:func:`box_hand_urdf`)."""
    if spec != PANDA:
        return box_hand_urdf(spec, cache_dir)
    return _cached(_BUILTIN_URDF, "panda_hand_builtin", cache_dir)


def resolve_hand_urdf(hand: str | None, objects: str | Path | None, spec: GripperSpec = PANDA) -> Path | None:
    """The hand URDF to load: ``hand`` if given (``"builtin"``: ``None``, the built-in
    hand), else, for the Panda, ``<objects>/panda/hand.urdf`` when that exists, else
    ``None`` (the built-in hand of ``spec``)."""
    if hand is not None:
        return None if hand == "builtin" else Path(hand)
    if spec == PANDA and objects is not None and (Path(objects) / "panda" / "hand.urdf").exists():
        return Path(objects) / "panda" / "hand.urdf"
    return None


class Hand:
    """The floating hand in a :class:`World`.

    Args:
        world: the world to load the hand into (call again after ``world.reset()``).
        spec: gripper geometry (opening, TCP offset); defaults to the Panda.
        urdf: a hand URDF with the Panda's finger joint names
            (``../shared/objects/panda/hand.urdf`` layout) or those of
            :func:`box_hand_urdf`; ``None`` uses the built-in hand of ``spec``.
        finger_force: maximum force of each finger's drive (N).
        max_force: maximum force of the constraint that carries the hand (N).
    """

    def __init__(
        self,
        world: World,
        spec: GripperSpec = PANDA,
        urdf: Path | str | None = None,
        *,
        finger_force: float = 20.0,
        max_force: float = 300.0,
    ) -> None:
        self.world = world
        self.spec = spec
        self.urdf = Path(urdf) if urdf is not None else builtin_hand_urdf(spec=spec)
        self.finger_force = finger_force
        self.max_force = max_force
        self.t_link_tcp = translation((0.0, 0.0, spec.tcp_to_hand_origin))
        self.t_tcp_link = invert(self.t_link_tcp)
        self.body = world.load_urdf(self.urdf, HAND_HOME @ self.t_tcp_link)
        self.joints = self._finger_joints()
        for j in self.joints:
            world.set_dynamics(self.body, j, lateralFriction=0.75, spinningFriction=0.05)
        self.constraint = world.fix_to_world(self.body, HAND_HOME @ self.t_tcp_link)
        world.gear(self.body, self.joints[0], self.joints[1], ratio=-1.0, erp=0.1, max_force=50.0)
        self._target = HAND_HOME.copy()
        self.open()

    def _finger_joints(self) -> tuple[int, int]:
        for names in (_FINGER_JOINTS, _BOX_FINGER_JOINTS):
            try:
                return tuple(self.world.joint_index(self.body, n) for n in names)  # type: ignore[return-value]
            except KeyError:
                continue
        raise KeyError(f"{self.urdf}: no finger joints named {_FINGER_JOINTS} or {_BOX_FINGER_JOINTS}")

    # -- fingers ----------------------------------------------------------------------
    def open(self, width: float | None = None) -> None:
        """Set both fingers to ``width`` (default: fully open) at once, and hold them there."""
        w = self.spec.max_opening if width is None else float(np.clip(width, 0.0, self.spec.max_opening))
        for j in self.joints:
            self.world.reset_joint(self.body, j, w / 2.0)
            self.world.drive_joint(self.body, j, w / 2.0, self.finger_force)

    def close(self, duration: float = 0.5) -> None:
        """Drive both fingers shut for ``duration`` seconds of simulated time."""
        for j in self.joints:
            self.world.drive_joint(self.body, j, 0.0, self.finger_force)
        self.world.step(round(duration / self.world.dt))

    def opening(self) -> float:
        """Current distance between the finger pads (metres)."""
        return sum(self.world.joint_position(self.body, j) for j in self.joints)

    # -- motion -----------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """Measured ``T_world_tcp``."""
        return self.world.link_pose(self.body) @ self.t_link_tcp

    def teleport(self, t_world_tcp: np.ndarray) -> None:
        """Put the TCP at ``t_world_tcp`` at once (no physics) and hold it there."""
        self._target = t_world_tcp.copy()
        t_link = t_world_tcp @ self.t_tcp_link
        self.world.set_link_pose(self.body, t_link)
        self.world.move_constraint(self.constraint, self.body, t_link, self.max_force)

    def home(self) -> None:
        """Back to :data:`HAND_HOME`, fingers open."""
        self.teleport(HAND_HOME)
        self.open()

    def move_linear(self, target_position: np.ndarray, *, step: float = 0.002, speed: float = 0.10) -> None:
        """Move the TCP in a straight line to ``target_position`` (world, metres), keeping
        its orientation: waypoints every ``step`` metres, each held for ``step / speed`` s."""
        start = self._target[:3, 3].copy()
        delta = np.asarray(target_position, dtype=np.float64) - start
        n = max(1, int(np.linalg.norm(delta) / step))
        steps_per_waypoint = max(1, int(np.linalg.norm(delta) / n / speed / self.world.dt))
        for i in range(1, n + 1):
            self._target[:3, 3] = start + delta * (i / n)
            self.world.move_constraint(self.constraint, self.body, self._target @ self.t_tcp_link, self.max_force)
            self.world.step(steps_per_waypoint)

    # -- contacts ---------------------------------------------------------------------
    def touching(self) -> set[int]:
        """Bodies the hand (palm or fingers) touches now."""
        return {c.body_b for c in self.world.contacts(self.body)}

    def collides_now(self) -> bool:
        """Whether the hand intersects anything at its current pose, without stepping."""
        self.world.perform_collision_detection()
        return bool(self.world.contacts(self.body))

    def held_body(self) -> int | None:
        """The body both fingers touch (the lowest id if several), else ``None``."""
        left = {c.body_b for c in self.world.contacts(self.body, link_a=self.joints[0])}
        right = {c.body_b for c in self.world.contacts(self.body, link_a=self.joints[1])}
        both = sorted((left & right) - {self.body})
        return both[0] if both else None
