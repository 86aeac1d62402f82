"""The gripper and its frame: the one place the hand's conventions are written down.

Hand frame (a right-handed frame attached to the tool centre point, TCP):

- **z = approach**: the direction the hand moves to reach the object (from the
  hand towards the object); a top-down grasp has ``z = -e_z`` in a z-up world.
- **y = closing direction**: the line along which the two fingers move; the orbit
  puts it parallel to the contact normal (``y = n``, the normal pointing out of the
  object).
- **x = y x z**, so ``R = [x, y, z] = [n x r3, n, r3]`` has ``det R = +1``.
- **Origin = TCP**, on the closing line midway between the finger pads, placed
  ``tcp_offset`` from the contact along ``-n`` (into the object), so with the hand
  open one finger rests ``contact_clearance`` outside the contact point.

Units are metres. Poses ``T_world_grasp`` are 4x4 homogeneous matrices, rotations
act on column vectors (see :mod:`orbitgrasp.model.so3`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["GRIPPERS", "PANDA", "ROBOTIQ_2F85", "GripperSpec", "gripper_preset"]


@dataclass(frozen=True)
class GripperSpec:
    """Geometry of a parallel-jaw gripper, in metres (defaults: Franka Panda hand).

    Attributes:
        max_opening: distance between the open finger pads.
        finger_depth: length of the finger pads along the approach.
        contact_clearance: gap between the contact point and the near finger when open.
        finger_box: full extents (x, y, z) in the hand frame of the box each finger is
            checked with against the table; its far end along the approach is at the
            fingertips, ``tip_ahead_of_tcp`` beyond the TCP, and it reaches back towards
            the hand (so it also covers the finger root).
        tip_ahead_of_tcp: distance along the approach from the TCP to the fingertips.
            The Panda's TCP sits 1 cm behind the fingertips, so the closing line passes
            through the contact with 4 cm of pad behind it.
        tcp_to_hand_origin: distance along the approach from the hand's URDF link
            origin (the flange) to the TCP. The Panda: fingertips 0.1122 m ahead of the
            flange, TCP at 0.1025 m (the reference quotes 6.25 cm from the hand's centre
            of mass, which lies 4 cm ahead of the flange).
        palm_size: full extents ``(x, y, z)`` of the hand body, from the flange forward
            along the approach: the collision check's palm box (the Panda: 6.3 x 20.1 x
            6.6 cm, the bounds of its collision meshes).
        table_backoff_step, table_backoff_max: a grasp whose finger boxes reach below
            the table is moved back along ``-z`` in steps of ``table_backoff_step``,
            at most ``table_backoff_max``; beyond that it is rejected.
    """

    max_opening: float = 0.08
    finger_depth: float = 0.05
    contact_clearance: float = 0.008
    finger_box: tuple[float, float, float] = (0.018, 0.009, 0.09)
    tip_ahead_of_tcp: float = 0.0097
    tcp_to_hand_origin: float = 0.1025
    palm_size: tuple[float, float, float] = (0.063, 0.201, 0.066)
    table_backoff_step: float = 0.0005
    table_backoff_max: float = 0.007

    @property
    def tcp_offset(self) -> float:
        """Distance from the contact to the TCP along ``-n``: ``max_opening / 2 - clearance``."""
        return self.max_opening / 2.0 - self.contact_clearance

    def __post_init__(self) -> None:
        if not 0.0 <= self.contact_clearance < self.max_opening / 2.0:
            raise ValueError(
                f"contact_clearance must lie in [0, max_opening / 2), got {self.contact_clearance}"
            )
        if self.table_backoff_step <= 0 or self.table_backoff_max < 0:
            raise ValueError("table_backoff_step must be > 0 and table_backoff_max >= 0")
        for name in ("max_opening", "finger_depth", "tcp_to_hand_origin"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be a positive length, got {getattr(self, name)}")
        for name in ("finger_box", "palm_size"):
            size = tuple(float(v) for v in getattr(self, name))
            if len(size) != 3 or not all(0 < v < math.inf for v in size):
                raise ValueError(f"{name} must be 3 positive lengths, got {getattr(self, name)}")
            object.__setattr__(self, name, size)


#: The Franka Panda hand used by the benchmark (and the training labels).
PANDA = GripperSpec()

#: The Robotiq 2F-85 on a UR5, the paper's robot. Approximations derived from the
#: 2F-85 datasheet and drawings, not a measured model:
#:
#: - ``max_opening`` 0.085: the 85 mm stroke;
#: - ``finger_depth`` 0.038: the grasping depth of the fingertips (the pad is about
#:   37 mm long; the datasheet's finger depth figure is 38-40 mm);
#: - ``finger_box`` 0.022 x 0.012 x 0.093: the pad's 22 mm width (x), a finger about
#:   12 mm thick along the closing direction (y), and the finger from its tip back to
#:   the body's front face, 0.07 m ahead of the flange (z);
#: - ``tcp_to_hand_origin`` 0.150 and ``tip_ahead_of_tcp`` 0.013: fingertips about
#:   163 mm from the flange (closed), TCP at the 0.15 m tool offset usually configured
#:   on the UR controller, 13 mm behind the tips, within the pads;
#: - ``palm_size`` 0.085 x 0.14 x 0.07: the body (housing and finger linkages) about
#:   8.5 cm thick (x), 14 cm across the closing direction (y), 7 cm from the flange (z);
#: - ``contact_clearance`` 0.008: the Panda's, so the TCP sits 3.45 cm from the contact.
#:
#: The real fingers are a four-bar linkage whose tips move a few millimetres along the
#: approach as they close; the model keeps them parallel and fixed in z.
ROBOTIQ_2F85 = GripperSpec(
    max_opening=0.085,
    finger_depth=0.038,
    contact_clearance=0.008,
    finger_box=(0.022, 0.012, 0.093),
    tip_ahead_of_tcp=0.013,
    tcp_to_hand_origin=0.150,
    palm_size=(0.085, 0.14, 0.07),
)

#: The named presets: what ``gripper.preset`` of the service, ``--gripper`` of the
#: benchmark and of the client name.
GRIPPERS: dict[str, GripperSpec] = {"panda": PANDA, "robotiq_2f85": ROBOTIQ_2F85}


def gripper_preset(name: str) -> GripperSpec:
    """The :data:`GRIPPERS` entry called ``name``; ``ValueError`` naming the presets otherwise."""
    try:
        return GRIPPERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown gripper {name!r}: expected one of {', '.join(sorted(GRIPPERS))}") from None
