"""The hand-versus-cloud and hand-versus-table checks: the swept approach and the palm."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from orbitgrasp.model.collision import (
    CollisionConfig,
    collision_filter,
    hand_boxes,
    hand_collision_counts,
    hand_lowest_z,
)
from orbitgrasp.model.detection import Candidates, DetectionConfig, cloud_collision_filter
from orbitgrasp.model.errors import InvalidInputError
from orbitgrasp.model.grasp import PANDA

IDENTITY = np.eye(3)[None]
ORIGIN = np.zeros((1, 3))


def _count(point, config: CollisionConfig = CollisionConfig()) -> int:
    return int(hand_collision_counts(ORIGIN, IDENTITY, np.array([point]), config=config)[0])


def test_the_approach_sweep_reaches_back_by_the_clearance() -> None:
    still = CollisionConfig(approach_clearance=0.0)
    rear = -PANDA.tcp_to_hand_origin  # the flange: the hand body's rear face
    behind_body = [0.0, 0.05, rear - 0.03]
    assert _count(behind_body, still) == 0  # not in the hand at the grasp pose
    assert _count(behind_body) == 1  # but on the way there from 5 cm back
    assert _count([0.0, 0.05, rear - 0.06]) == 0  # beyond the default 5 cm
    assert _count([0.0, 0.05, rear - 0.06], CollisionConfig(approach_clearance=0.1)) == 1
    # The object ahead of the fingertips and between the pads is what the hand reaches for.
    for z in (PANDA.tip_ahead_of_tcp - 0.01, PANDA.tip_ahead_of_tcp + 0.03):
        assert _count([0.0, 0.0, z]) == 0


def test_the_clearance_must_be_a_length() -> None:
    with pytest.raises(ValueError, match="approach_clearance"):
        CollisionConfig(approach_clearance=-0.01)


def _corners(gripper=PANDA, config=CollisionConfig()) -> np.ndarray:
    centres, halves = hand_boxes(gripper, config)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    return (centres[:, None, :] + signs[None] * halves[:, None, :]).reshape(-1, 3)


def test_lowest_point_of_the_hand_matches_its_box_corners() -> None:
    rng = np.random.default_rng(0)
    rotations = Rotation.random(200, random_state=1).as_matrix()
    positions = rng.uniform(-0.2, 0.2, size=(200, 3))
    corners = _corners()
    brute = (positions[:, None, :] + np.einsum("gij,cj->gci", rotations, corners))[..., 2].min(axis=1)
    np.testing.assert_allclose(hand_lowest_z(positions, rotations), brute, atol=1e-12)
    # Straight down: the fingertips are lowest, tip_ahead_of_tcp below the TCP.
    down = np.diag([1.0, -1.0, -1.0])[None]
    assert hand_lowest_z(ORIGIN, down)[0] == pytest.approx(-PANDA.tip_ahead_of_tcp)


def _candidates(positions: np.ndarray, rotations: np.ndarray) -> Candidates:
    q = positions.shape[0]
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return Candidates(
        scene_index=torch.arange(q), contacts=t(positions), normals=t(np.tile([0.0, 0.0, 1.0], (q, 1))),
        approaches=t(rotations[:, None, :, 2]), rotations=t(rotations[:, None]), positions=t(positions[:, None]),
        logits=torch.full((q, 1), 3.0), valid=torch.ones(q, 1, dtype=torch.bool),
        coefficients=torch.zeros(q, 9),
    )


def test_a_side_grasp_whose_palm_dips_into_the_table_is_dropped() -> None:
    """An empty cloud: only the table can stop a grasp. A horizontal approach 4 cm above
    the table with the closing direction level clears it (the palm is 6.3 cm thick); with
    the closing direction tilted 20 degrees, the 20 cm wide palm's low corner dips in."""
    tilt = np.radians(20.0)
    z = np.array([1.0, 0.0, 0.0])  # approach along +x
    closing = [np.array([0.0, np.cos(tilt), np.sin(tilt)]), np.array([0.0, 1.0, 0.0])]
    rotations = np.stack([np.column_stack([np.cross(y, z), y, z]) for y in closing])
    positions = np.array([[0.0, 0.0, 0.04], [0.0, 0.0, 0.04]])
    lowest = hand_lowest_z(positions, rotations)
    assert lowest[0] < 0.0 < lowest[1]
    cand = _candidates(positions, rotations)
    out, dropped = cloud_collision_filter(cand, np.zeros((0, 3)), DetectionConfig(), table_height=0.0)
    assert dropped == 1 and out.valid[:, 0].tolist() == [False, True]
    # Without a known table, or with the table filter off, nothing is dropped.
    out, dropped = cloud_collision_filter(cand, np.zeros((0, 3)), DetectionConfig(), table_height=None)
    assert dropped == 0 and out.valid.all()
    out, dropped = cloud_collision_filter(
        cand, np.zeros((0, 3)), DetectionConfig(table_filter=False), table_height=0.0
    )
    assert dropped == 0 and out.valid.all()


def test_the_collision_stage_checks_the_best_candidates_first() -> None:
    """Six straight-down grasps in a row, one point in the hand of the second: the stage
    checks the ``max_checks`` best scores at or above ``min_score`` (ties in order) and
    drops every other candidate unchecked."""
    down = np.tile(np.diag([1.0, -1.0, -1.0]), (6, 1, 1))
    positions = np.column_stack([np.arange(6) * 0.5, np.zeros(6), np.full(6, 0.1)])
    obstacle = positions[1:2] + np.array([0.0, 0.0, 0.06])  # 6 cm behind the TCP: in the gap behind the pads
    assert hand_collision_counts(positions[1:2], down[1:2], obstacle)[0] == 1
    scores = np.array([0.9, 0.8, 0.7, 0.7, 0.3, -1.0])
    free, collided = collision_filter(scores, positions, down, obstacle, min_score=0.5)
    assert free.tolist() == [True, False, True, True, False, False] and collided == 1
    few = CollisionConfig(max_checks=3)
    free, collided = collision_filter(scores, positions, down, obstacle, min_score=0.0, config=few)
    assert free.tolist() == [True, False, True, False, False, False] and collided == 1
    # Batches: the first (2) leaves the best clear, so no more are checked ...
    batches = CollisionConfig(max_checks=2, max_checks_total=4)
    free, collided = collision_filter(scores, positions, down, obstacle, min_score=0.0, config=batches)
    assert free.tolist() == [True, False, False, False, False, False] and collided == 1
    # ... but where the best two collide, the next two are checked (and no further).
    both = np.concatenate([obstacle, positions[0:1] + np.array([0.0, 0.0, 0.06])])
    free, collided = collision_filter(scores, positions, down, both, min_score=0.0, config=batches)
    assert free.tolist() == [False, False, True, True, False, False] and collided == 2
    free, collided = collision_filter(scores, positions, down, both, min_score=0.0, config=CollisionConfig(max_checks=2))
    assert not free.any() and collided == 2
    with pytest.raises(InvalidInputError, match="max_checks_total"):
        CollisionConfig(max_checks=4, max_checks_total=2)
    # A known table that the straight-down fingertips reach below drops them all.
    free, collided = collision_filter(scores, positions, down, np.zeros((0, 3)), min_score=0.5, table_height=0.095)
    assert not free.any() and collided == 4
    free, _ = collision_filter(
        scores, positions, down, np.zeros((0, 3)), min_score=0.5, table_height=0.095, table_filter=False
    )
    assert free.tolist() == [True, True, True, True, False, False]


def test_collision_counts_match_a_brute_force_count_over_every_point_and_box() -> None:
    """The per-box ball culling finds exactly the points a test of every point against every
    box finds (random hands among random points, a point in two boxes counted once)."""
    rng = np.random.default_rng(3)
    pos = rng.uniform(0.0, 0.3, size=(300, 3))
    rot = Rotation.random(300, random_state=4).as_matrix()
    pts = rng.uniform(-0.05, 0.35, size=(4000, 3))
    config = CollisionConfig(margin=0.002)
    got = hand_collision_counts(pos, rot, pts, config=config, table_height=0.02)
    centres, halves = hand_boxes(PANDA, config)
    kept = pts[pts[:, 2] >= 0.02 + config.table_margin]
    want = np.zeros(len(pos), dtype=np.int64)
    for g in range(len(pos)):
        local = (kept - pos[g]) @ rot[g]
        inside = np.zeros(len(kept), dtype=bool)
        for c, h in zip(centres, halves):
            inside |= (np.abs(local - c) <= h).all(axis=1)
        want[g] = inside.sum()
    assert want.sum() > 1000 and (want == 0).any()
    np.testing.assert_array_equal(got, want)
