"""What every grasp planner shares: its protocol, its result and its empty answer.

:mod:`orbitgrasp.simulator.planners` (the model and service planners, the factory) and
:mod:`orbitgrasp.simulator.baseline` (the geometric baseline) both stand on this module
and on nothing of each other's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from orbitgrasp.model.detection import Grasps
from orbitgrasp.model.errors import EmptyCloudError, NotEnoughPointsError

__all__ = ["NOTHING_TO_PLAN", "GraspPlanner", "PlanResult", "empty_grasps"]

#: The errors that mean "nothing to grasp in this cloud" (an empty crop, too few points
#: above the table) rather than a bug: planners answer them with no grasps.
NOTHING_TO_PLAN = (EmptyCloudError, NotEnoughPointsError)


@dataclass
class PlanResult:
    """What a planner returns for one cloud.

    Attributes:
        grasps: ranked grasps, best first (possibly none).
        timing: seconds per stage; every planner reports ``total``.
        info: planner-specific details: ``planner`` (its name); ``error`` when nothing
            could be planned; ``cloud_points``, the size of the preprocessed cloud, where
            known; the model card, preprocessing counts, ...
    """

    grasps: Grasps
    timing: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class GraspPlanner(Protocol):
    """The benchmark's view of a planner."""

    name: str

    def plan(
        self, points: np.ndarray, camera_position: np.ndarray, *, table_height: float
    ) -> PlanResult:
        """Grasps for ``points`` ``(N, 3)`` float32 (world, z-up, metres).

        ``camera_position`` is ``(3,)`` or ``(N, 3)`` (per point); ``table_height`` is
        the world z of the table plane: grasps keep their finger boxes above it.
        """
        ...


def empty_grasps() -> Grasps:
    """A :class:`Grasps` with no rows (the answer when nothing was found)."""
    return Grasps(
        positions=np.zeros((0, 3)),
        rotations=np.zeros((0, 3, 3)),
        widths=np.zeros(0),
        qualities=np.zeros(0),
        contacts=np.zeros((0, 3)),
        normals=np.zeros((0, 3)),
        scene_index=np.zeros(0, dtype=np.int64),
    )
