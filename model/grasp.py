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

from dataclasses import dataclass

__all__ = ["PANDA", "GripperSpec"]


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


#: The Franka Panda hand used by the benchmark.
PANDA = GripperSpec()
