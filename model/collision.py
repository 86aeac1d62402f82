"""Collision of the hand with the observed cloud: boxes in the hand frame against points.

The hand is a union of axis-aligned boxes in the hand frame of :mod:`orbitgrasp.model.grasp`
(origin at the TCP, z = approach, y = closing direction), built from a
:class:`~orbitgrasp.model.grasp.GripperSpec` and :class:`CollisionConfig`:

- the two finger boxes (``finger_box``), their inner faces at ``|y| = max_opening / 2``
  (the open hand), their far end at the fingertips, ``tip_ahead_of_tcp`` ahead of the TCP;
- the volume between the fingers behind the pads (``|x| <= gap_half_width``,
  ``|y| < max_opening / 2``, from ``finger_depth`` behind the tips back to the finger
  boxes' rear end): an object may sit between the pads, not deeper;
- the hand body (the gripper's ``palm_size``, or the config's override), from the
  flange (``tcp_to_hand_origin`` behind the TCP) forward.

Every box is swept ``approach_clearance`` back along ``-z``: the hand travels to the grasp
along its approach from a pre-grasp that far back, and the union of the hand's poses on
that segment is the boxes extended backwards (a translation along the boxes' own axis).

A grasp collides when more than ``max_points`` cloud points lie inside the (``margin``
inflated) boxes. Points within ``table_margin`` above a known table are the table, and are
ignored here: :func:`hand_lowest_z` checks the same swept boxes against the table plane
exactly (:func:`orbitgrasp.model.orbit.table_backoff` only moves the fingers of the grasp
pose clear; the palm (the Panda's is 20 cm wide) or a pre-grasp below a slightly upward
approach can still reach into the table). Only observed points are obstacles: a finger
entering an object through a face no camera saw is not detected.

:func:`collision_filter` is the stage every planner that filters by collision runs (the
detector's :func:`~orbitgrasp.model.detection.cloud_collision_filter`, the benchmark's
geometric baseline): the most promising candidates checked against the cloud and the table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import InvalidInputError
from .grasp import PANDA, GripperSpec

__all__ = ["CollisionConfig", "collision_filter", "hand_boxes", "hand_collision_counts", "hand_lowest_z"]

#: Scores below this are never checked (the floor of ``min_score``: a candidate scoring 0
#: has no chance).
_MIN_CHECKED_SCORE = 1e-12

#: Grasps per chunk of the point-in-box test (bounds the temporaries to tens of MB).
_CHUNK = 128


@dataclass(frozen=True)
class CollisionConfig:
    """Thresholds of the cloud collision check (lengths in metres).

    Attributes:
        palm_size: full extents ``(x, y, z)`` of the hand body, from the flange forward;
            ``None`` (default): the gripper's own, :attr:`GripperSpec.palm_size`.
        gap_half_width: half-extent along ``x`` of the volume between the fingers behind
            the pads.
        margin: every box is inflated by this on each side.
        max_points: a grasp collides when more points than this lie inside the hand
            (a tolerance for sensor noise).
        table_margin: points less than this above a known table are ignored.
        approach_clearance: the hand is checked on the whole approach segment, from the
            grasp back to a pre-grasp this far along ``-z`` (default 5 cm, the benchmark's
            pre-grasp distance; a robot that approaches from further back may want more).
            0 checks the grasp pose only.
        max_checks: the candidate orientations are checked, the most probable first, in
            batches of this many; the unchecked ones are dropped when the check is on.
        max_checks_total: while a batch leaves no candidate clear, the next is checked,
            up to this many in all (``None``: one batch, ``max_checks``). Where the best
            1024 all collide (a wide box whose best-scored grasps all close across it), a
            clear grasp further down is still found; a cloud where the first batch has one
            costs and returns the same as one batch.
    """

    palm_size: tuple[float, float, float] | None = None
    gap_half_width: float = 0.02
    margin: float = 0.0
    max_points: int = 0
    table_margin: float = 0.004
    approach_clearance: float = 0.05
    max_checks: int = 1024
    max_checks_total: int | None = None

    def __post_init__(self) -> None:
        if self.palm_size is not None:
            size = tuple(float(v) for v in self.palm_size)
            if len(size) != 3 or not all(math.isfinite(v) and v > 0 for v in size):
                raise InvalidInputError(f"palm_size must be 3 positive lengths, got {self.palm_size}", field="palm_size")
            object.__setattr__(self, "palm_size", size)
        for name in ("gap_half_width", "margin", "table_margin", "approach_clearance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InvalidInputError(f"{name} must be finite and >= 0, got {v}", field=name)
        if self.max_points < 0:
            raise InvalidInputError(f"max_points must be >= 0, got {self.max_points}", field="max_points")
        if self.max_checks < 1:
            raise InvalidInputError(f"max_checks must be >= 1, got {self.max_checks}", field="max_checks")
        if self.max_checks_total is not None and self.max_checks_total < self.max_checks:
            raise InvalidInputError(
                f"max_checks_total must be >= max_checks ({self.max_checks}), got {self.max_checks_total}",
                field="max_checks_total",
            )

    @property
    def check_limit(self) -> int:
        """How many candidates may be checked in all (``max_checks_total`` or ``max_checks``)."""
        return self.max_checks if self.max_checks_total is None else self.max_checks_total


def hand_boxes(gripper: GripperSpec = PANDA, config: CollisionConfig = CollisionConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The hand as boxes in the hand frame: ``(centres (B, 3), half_extents (B, 3))``, metres.

    Rows: the two fingers (``+y``, ``-y``), the gap behind the pads, the hand body; every
    half-extent already includes ``config.margin``, and every box reaches
    ``config.approach_clearance`` further back along ``-z`` (the approach sweep).
    """
    fx, fy, fz = gripper.finger_box
    half_open, tip = gripper.max_opening / 2.0, gripper.tip_ahead_of_tcp
    finger_z = tip - fz / 2.0
    gap_front, gap_back = tip - gripper.finger_depth, tip - fz
    px, py, pz = gripper.palm_size if config.palm_size is None else config.palm_size
    flange = -gripper.tcp_to_hand_origin
    centres = np.array(
        [
            [0.0, half_open + fy / 2.0, finger_z],
            [0.0, -(half_open + fy / 2.0), finger_z],
            [0.0, 0.0, (gap_front + gap_back) / 2.0],
            [0.0, 0.0, flange + pz / 2.0],
        ]
    )
    halves = np.array(
        [
            [fx / 2.0, fy / 2.0, fz / 2.0],
            [fx / 2.0, fy / 2.0, fz / 2.0],
            [config.gap_half_width, half_open, max(gap_front - gap_back, 0.0) / 2.0],
            [px / 2.0, py / 2.0, pz / 2.0],
        ]
    )
    sweep = config.approach_clearance
    centres[:, 2] -= sweep / 2.0
    halves[:, 2] += sweep / 2.0
    return centres, halves + config.margin


def hand_collision_counts(
    positions: np.ndarray,
    rotations: np.ndarray,
    obstacles: np.ndarray,
    *,
    gripper: GripperSpec = PANDA,
    config: CollisionConfig = CollisionConfig(),
    table_height: float | None = None,
) -> np.ndarray:
    """Cloud points inside the hand of each grasp.

    Args:
        positions: ``(G, 3)`` TCPs, world frame, metres.
        rotations: ``(G, 3, 3)`` hand frames (columns ``x, y, z``).
        obstacles: ``(M, 3)`` observed world points.
        gripper, config: the hand and the thresholds.
        table_height: z of a known table; points below ``table_height + table_margin``
            are ignored. ``None``: every point counts.

    Returns:
        ``(G,)`` int64 counts; a grasp collides where the count exceeds ``config.max_points``.
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    pts = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
    g = pos.shape[0]
    counts = np.zeros(g, dtype=np.int64)
    if table_height is not None:
        pts = pts[pts[:, 2] >= table_height + config.table_margin]
    if g == 0 or pts.shape[0] == 0:
        return counts
    centres, halves = hand_boxes(gripper, config)
    # Each box is tested only against the points in its circumscribed ball (a point inside
    # the box lies within |half extents| of its centre; 1 nm of slack covers rounding), not
    # against every point within reach of the whole hand: half the work for the same counts.
    radii = np.linalg.norm(halves, axis=1) + 1e-9
    world_centres = pos[:, None, :] + np.einsum("gij,bj->gbi", rot, centres)  # (G, B, 3)
    tree = cKDTree(pts)
    m = pts.shape[0]
    for lo in range(0, g, _CHUNK):
        hi = min(lo + _CHUNK, g)
        hits = []  # (grasp, point) pairs inside some box, as grasp * m + point
        for b, (c, h) in enumerate(zip(centres, halves)):
            near = tree.query_ball_point(world_centres[lo:hi, b], radii[b], return_sorted=False)
            sizes = np.fromiter((len(r) for r in near), dtype=np.int64, count=hi - lo)
            if sizes.sum() == 0:
                continue
            owner = np.repeat(np.arange(lo, hi), sizes)
            index = np.concatenate([np.asarray(r, dtype=np.int64) for r in near])
            # Hand-frame coordinates: R^T (p - t), as rows (p - t) @ R.
            local = np.einsum("ni,nij->nj", pts[index] - pos[owner], rot[owner])
            inside = (np.abs(local - c) <= h).all(axis=1)
            hits.append(owner[inside] * m + index[inside])
        if hits:
            pairs = np.unique(np.concatenate(hits))  # a point in two boxes counts once
            counts += np.bincount(pairs // m, minlength=g)
    return counts


def hand_lowest_z(
    positions: np.ndarray,
    rotations: np.ndarray,
    *,
    gripper: GripperSpec = PANDA,
    config: CollisionConfig = CollisionConfig(),
) -> np.ndarray:
    """World z of the lowest point of the hand's boxes (:func:`hand_boxes`) for each grasp.

    Args:
        positions: ``(G, 3)`` TCPs, world frame, metres.
        rotations: ``(G, 3, 3)`` hand frames (columns ``x, y, z``).

    Returns:
        ``(G,)`` metres. The hand, swept over its approach, stays above a table at height
        ``h`` where this is ``>= h``.
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    centres, halves = hand_boxes(gripper, config)
    up = rot[:, 2, :]  # (G, 3): world z of each hand axis
    centre_z = pos[:, 2:3] + up @ centres.T  # (G, B)
    reach = np.abs(up) @ halves.T  # (G, B): a box's vertical half-extent
    return (centre_z - reach).min(axis=1)


def collision_filter(
    scores: np.ndarray,
    positions: np.ndarray,
    rotations: np.ndarray,
    obstacles: np.ndarray,
    *,
    min_score: float,
    gripper: GripperSpec = PANDA,
    config: CollisionConfig = CollisionConfig(),
    table_height: float | None = None,
    table_filter: bool = True,
) -> tuple[np.ndarray, int]:
    """Which candidate grasps keep the hand clear of the observed cloud and of the table.

    The ``config.max_checks`` candidates of highest score at or above ``min_score`` (ties
    in candidate order) are checked, and while a batch leaves none clear the next
    ``max_checks``, up to ``config.max_checks_total``: the hand's boxes, swept along the approach
    (:func:`hand_boxes`), may hold at most ``config.max_points`` cloud points
    (:func:`hand_collision_counts`; points within ``table_margin`` above a known table are
    the table's) and, where ``table_height`` is known and ``table_filter`` is on, their
    lowest corner must stay at or above the table (:func:`hand_lowest_z`). Every other
    candidate is dropped unchecked.

    Args:
        scores: ``(G,)`` how promising each candidate is (a success probability, a
            quality); candidates already ruled out carry a score below ``min_score``.
        positions: ``(G, 3)`` TCPs, world frame, metres.
        rotations: ``(G, 3, 3)`` hand frames (columns ``x, y, z``).
        obstacles: ``(M, 3)`` observed world points.
        min_score: candidates scoring less are not checked (at least 1e-12 is asked).
        gripper, config: the hand and the thresholds.
        table_height: z of a known table (given or fitted); ``None``: no table.
        table_filter: check the swept hand against a known table.

    Returns:
        ``(free, collided)``: ``(G,)`` bool, the checked candidates whose hand is clear,
        and how many checked candidates collided.
    """
    score = np.asarray(scores).reshape(-1)
    eligible = np.flatnonzero(score >= max(min_score, _MIN_CHECKED_SCORE))
    ranked = eligible[np.argsort(-score[eligible], kind="stable")][: config.check_limit]
    all_pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    all_rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    free = np.zeros(score.shape[0], dtype=bool)
    collided = 0
    for lo in range(0, ranked.shape[0], config.max_checks):
        checked = ranked[lo : lo + config.max_checks]
        pos, rot = all_pos[checked], all_rot[checked]
        counts = hand_collision_counts(pos, rot, obstacles, gripper=gripper, config=config, table_height=table_height)
        clear = counts <= config.max_points
        if table_height is not None and table_filter:
            clear &= hand_lowest_z(pos, rot, gripper=gripper, config=config) >= table_height
        free[checked[clear]] = True
        collided += int((~clear).sum())
        if clear.any():
            break
    return free, collided
