"""Executing one grasp with the floating hand, and the protocol's success check.

The benchmark and the training labels use this one function, so a label means exactly
what the benchmark measures:

1. teleport the open hand to the pregrasp, ``pregrasp_distance`` back along the approach;
   any contact there is a failure (``collision_pregrasp``) and nothing in the scene moves;
2. move to the grasp in 2 mm steps (contact allowed: the fingers may push);
3. close the fingers for 0.5 s;
4. retreat 0.1 m: straight up in world z when the approach is more than 60 degrees from
   vertical, else back along the approach;
5. success when the hand still touches something and the opening is more than 10% of the
   maximum; the held body is the one both fingers touch.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .bullet import World
from .hand import Hand

__all__ = ["ExecutionConfig", "GraspOutcome", "GraspResult", "execute_grasp"]


class GraspOutcome(str, enum.Enum):
    """Why a grasp ended the way it did (the CSV logs' ``reason`` column)."""

    SUCCESS = "success"
    COLLISION_PREGRASP = "collision_pregrasp"  # the open hand intersects something 5 cm back
    NOTHING_GRASPED = "nothing_grasped"  # the fingers closed (almost) fully
    DROPPED = "dropped"  # no contact left after the retreat
    TABLE = "table"  # only the table is touched after the retreat


@dataclass(frozen=True)
class ExecutionConfig:
    """Timing and distances of one grasp (metres, seconds); defaults are the protocol's."""

    pregrasp_distance: float = 0.05
    step: float = 0.002
    speed: float = 0.10
    close_duration: float = 0.5
    retreat_distance: float = 0.10
    side_grasp_angle_deg: float = 60.0
    min_opening_fraction: float = 0.10


@dataclass(frozen=True)
class GraspResult:
    """What happened: ``outcome``, the measured ``opening`` (m) after the retreat, and the
    ``body`` held (``None`` unless successful)."""

    outcome: GraspOutcome
    opening: float
    body: int | None

    @property
    def success(self) -> bool:
        return self.outcome is GraspOutcome.SUCCESS


def execute_grasp(
    world: World,
    hand: Hand,
    t_world_grasp: np.ndarray,
    *,
    static_bodies: frozenset[int] | set[int] = frozenset(),
    remove_held: bool = True,
    remove: Callable[[int], None] | None = None,
    config: ExecutionConfig = ExecutionConfig(),
) -> GraspResult:
    """Execute the grasp ``T_world_grasp`` (TCP pose, hand frame of :mod:`orbitgrasp.model.grasp`).

    Args:
        static_bodies: bodies that never count as held (the table).
        remove_held: remove the held body on success (the protocol), before the hand
            goes home.
        remove: how to remove it (e.g. a scene's bookkeeping method); default
            :meth:`World.remove`.

    The hand ends at home, open. Other bodies are left where physics put them.
    """
    t_grasp = np.asarray(t_world_grasp, dtype=np.float64)
    approach = t_grasp[:3, 2]
    t_pregrasp = t_grasp.copy()
    t_pregrasp[:3, 3] = t_grasp[:3, 3] - config.pregrasp_distance * approach

    hand.open()
    hand.teleport(t_pregrasp)
    if hand.collides_now():
        hand.home()
        return GraspResult(GraspOutcome.COLLISION_PREGRASP, hand.spec.max_opening, None)

    hand.move_linear(t_grasp[:3, 3], step=config.step, speed=config.speed)
    hand.close(config.close_duration)

    angle_from_down = np.degrees(np.arccos(np.clip(-approach[2], -1.0, 1.0)))
    if angle_from_down > config.side_grasp_angle_deg:
        retreat = t_grasp[:3, 3] + np.array([0.0, 0.0, config.retreat_distance])
    else:
        retreat = t_grasp[:3, 3] - config.retreat_distance * approach
    hand.move_linear(retreat, step=config.step, speed=config.speed)

    opening = hand.opening()
    touching = hand.touching() - {hand.body}
    if opening <= config.min_opening_fraction * hand.spec.max_opening:
        outcome, body = GraspOutcome.NOTHING_GRASPED, None
    elif not touching:
        outcome, body = GraspOutcome.DROPPED, None
    elif not (touching - set(static_bodies)):
        outcome, body = GraspOutcome.TABLE, None
    else:
        held = hand.held_body()
        if held is None or held in static_bodies:
            held = min(touching - set(static_bodies))
        outcome, body = GraspOutcome.SUCCESS, held
        if remove_held:
            (remove or world.remove)(held)
    hand.home()
    return GraspResult(outcome, opening, body)
