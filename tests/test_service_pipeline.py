"""The pipeline stages the service relies on (model level, no server): batched prediction,
table fitting, the hand-versus-cloud collision check, target selection, clouds anywhere, and
one forward shared by threads over groups of neighbourhoods (with the service's settings for it)."""

from __future__ import annotations

import itertools
import threading
from dataclasses import replace

import numpy as np
import pytest
import torch

from orbitgrasp.model.cloud import (
    NeighbourhoodConfig,
    PreprocessConfig,
    Workspace,
    build_neighbourhoods,
    preprocess,
)
from orbitgrasp.model.collision import CollisionConfig, hand_boxes, hand_collision_counts
from orbitgrasp.model.config import get_preset
from orbitgrasp.model.detection import (
    DetectionConfig,
    Detector,
    predict_coefficients,
    predict_coefficients_batch,
)
from orbitgrasp.model.errors import EmptyCloudError, InvalidInputError
from orbitgrasp.model.grasp import PANDA
from orbitgrasp.model.network import GraspQualityNet
from orbitgrasp.model.parallel import forward_in_groups, segment_groups
from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.model.table import TableFitConfig, fit_table, resolve_table
from orbitgrasp.model.target import Target
from orbitgrasp.service.settings import Settings


@pytest.fixture(scope="module")
def network():
    torch.manual_seed(0)
    return GraspQualityNet(get_preset("tiny")).eval()


@pytest.fixture(scope="module")
def scene():
    return synthetic_depth_scene(seed=5)


@pytest.fixture(scope="module")
def cloud(scene):
    return preprocess(scene.points, camera_position=scene.camera_position)


def test_one_forward_over_several_clouds_equals_separate_forwards(network, cloud):
    hoods = [
        build_neighbourhoods(cloud.points, cloud.normals, table_height=0.05, config=NeighbourhoodConfig(num_centers=k))
        for k in (1, 3, 2)
    ]
    merged = predict_coefficients_batch(network, hoods)
    for h, m in zip(hoods, merged):
        alone = predict_coefficients(network, h)
        assert m.shape == alone.shape
        # only the inner points' rows are computed, the rest are NaN
        assert torch.equal(m.isnan().any(1), ~h.inner) and not m[h.inner].isnan().any()
        torch.testing.assert_close(m, alone, atol=1e-6, rtol=1e-5, equal_nan=True)
    assert predict_coefficients_batch(network, []) == []


def test_the_table_is_fitted_where_it_is(scene, cloud):
    fit = fit_table(cloud.points, cloud.normals)
    assert fit is not None and fit.source == "fit" and abs(fit.height - scene.table_height) < 0.002
    assert fit.tilt_deg < 2.0 and fit.inliers > 0.1 * len(cloud)
    lifted = fit_table(cloud.points + np.float32([3.0, -2.0, 0.7]), cloud.normals)
    assert abs(lifted.height - (scene.table_height + 0.7)) < 0.002


def test_no_table_falls_back_to_the_lowest_point(cloud):
    above = cloud.points[:, 2] > 0.06  # objects only: no plane holds enough points
    pts, nrm = cloud.points[above], cloud.normals[above]
    assert fit_table(pts, nrm, TableFitConfig(min_fraction=0.5)) is None
    est = resolve_table(pts, nrm, given=None, fit=TableFitConfig(min_fraction=0.5))
    assert est.source == "lowest" and est.height == pytest.approx(float(pts[:, 2].min())) and not est.known
    assert resolve_table(pts, nrm, given=0.01, fit=TableFitConfig()).source == "given"
    with pytest.raises(InvalidInputError):
        resolve_table(pts, nrm, given=float("nan"), fit=None)


def test_a_tilted_plane_is_no_table():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 0.3, size=(3000, 2))
    tilt = np.radians(30)
    pts = np.column_stack([xy[:, 0], xy[:, 1], np.tan(tilt) * xy[:, 0]]).astype(np.float32)
    normals = np.tile([-np.sin(tilt), 0.0, np.cos(tilt)], (3000, 1)).astype(np.float32)
    assert fit_table(pts, normals) is None


def test_hand_collision_counts_points_in_fingers_gap_and_body():
    boxes, halves = hand_boxes(PANDA, CollisionConfig())
    finger_point = boxes[0] + [0.0, 0.0, halves[0, 2] * 0.5]  # inside the +y finger
    between_pads = [0.0, 0.0, PANDA.tip_ahead_of_tcp - 0.01]  # where the object goes: free
    body_point = [0.0, 0.09, -PANDA.tcp_to_hand_origin + 0.03]  # in the hand body
    far = [0.5, 0.5, 0.5]
    identity = np.eye(3)[None]
    origin = np.zeros((1, 3))
    count = lambda p, **kw: int(hand_collision_counts(origin, identity, np.array([p]), **kw)[0])  # noqa: E731
    assert count(finger_point) == 1 and count(body_point) == 1
    assert count(between_pads) == 0 and count(far) == 0
    # a rotated and moved hand carries its boxes along
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([1.0, 2.0, 3.0])
    moved = t + rot @ np.asarray(finger_point)
    assert int(hand_collision_counts(t[None], rot[None], moved[None])[0]) == 1
    # points in the table band are the table's business
    low = np.array([finger_point])
    assert int(hand_collision_counts(origin, identity, low, table_height=finger_point[2] - 0.001)[0]) == 0
    assert count(finger_point, config=CollisionConfig(max_points=0, margin=0.0)) == 1


@pytest.fixture(scope="module")
def detector(network):
    return Detector(network)


def test_collision_check_only_removes_grasps(detector, scene):
    config = DetectionConfig(min_quality=0.0, table_height=scene.table_height, nms_translation=0.0)
    free = detector.detect(scene.points, camera_position=scene.camera_position, config=config, num_centers=3)
    checked = detector.detect(scene.points, camera_position=scene.camera_position, num_centers=3,
                              config=replace(config, collision=CollisionConfig()))
    assert len(checked.grasps) <= len(free.grasps) and checked.collisions > 0
    counts = hand_collision_counts(checked.grasps.positions, checked.grasps.rotations, checked.points,
                                   table_height=scene.table_height)
    assert (counts == 0).all()


def test_a_target_restricts_grasps_to_its_points(detector, scene):
    box = Workspace((0.05, 0.05, 0.055), (0.15, 0.15, 0.3))
    config = DetectionConfig(min_quality=0.0, table_height=scene.table_height)
    by_box = detector.detect(scene.points, camera_position=scene.camera_position, config=config, target=Target(box=box))
    assert len(by_box.grasps) and box.contains(by_box.grasps.contacts.astype(np.float32)).all()
    assert by_box.target.sum() == box.contains(by_box.points).sum()
    idx = np.flatnonzero(box.contains(scene.points))
    by_idx = detector.detect(scene.points, camera_position=scene.camera_position, config=config,
                             target=Target(indices=idx))
    assert by_idx.target[by_box.target].all()  # the indices cover the box's points (and a voxel more)
    assert by_idx.target.sum() <= 1.5 * by_box.target.sum()
    with pytest.raises(InvalidInputError) as info:
        detector.detect(scene.points, target=Target(indices=np.array([len(scene.points)])))
    assert info.value.field == "target.indices"
    with pytest.raises(EmptyCloudError) as info:
        detector.detect(scene.points, target=Target(box=Workspace((5, 5, 5), (6, 6, 6))))
    assert info.value.field == "target"
    with pytest.raises(InvalidInputError):
        Target(box=box, indices=idx)


def test_a_cloud_anywhere_in_space_gives_the_same_grasps_moved(network, scene):
    """Translation invariance end to end (table fitted, no voxel grid, whose cells are anchored at 0).

    Coordinates are first rounded to 2^-20 m so that the shifted cloud is exact in float32.
    """
    keep = np.random.default_rng(0).permutation(len(scene.points))[:12000]
    q = 2.0**-20
    points = (np.round(scene.points[keep].astype(np.float64) / q) * q).astype(np.float32)
    offset = np.array([4.0, -2.0, 1.0])
    detector = Detector(network, preprocess_config=PreprocessConfig(voxel_size=None))
    config = DetectionConfig(min_quality=0.0, top_k=10, table_fit=TableFitConfig())
    here = detector.detect(points, camera_position=scene.camera_position, config=config, num_centers=3)
    there = detector.detect((points + offset).astype(np.float32), camera_position=scene.camera_position + offset,
                            config=config, num_centers=3)
    assert here.table.source == there.table.source == "fit"
    assert there.table.height == pytest.approx(here.table.height + offset[2], abs=1e-5)
    assert len(here.grasps) == len(there.grasps) > 0
    np.testing.assert_allclose(there.grasps.positions - offset, here.grasps.positions, atol=1e-4)
    np.testing.assert_allclose(there.grasps.qualities, here.grasps.qualities, atol=1e-4)


# --------------------------------------------------------------------------- one forward over threads


@pytest.fixture(scope="module")
def hoods(cloud, scene):
    return build_neighbourhoods(cloud.points, cloud.normals, table_height=scene.table_height,
                                config=NeighbourhoodConfig(num_centers=5))


@pytest.mark.parametrize(
    "offsets, groups, expected",
    [
        ([0, 10, 20, 30, 40], 2, [(0, 2), (2, 4)]),
        ([0, 10, 20, 30, 40], 3, [(0, 1), (1, 3), (3, 4)]),  # cuts nearest 13.3 and 26.7 points
        ([0, 30, 31, 32, 60], 2, [(0, 1), (1, 4)]),  # by points, not by segment count
        ([0, 5, 10], 8, [(0, 1), (1, 2)]),  # no more groups than segments
        ([0, 5], 4, [(0, 1)]),
        ([0], 2, []),
        ([0, 0, 0, 10], 2, [(0, 1), (1, 3)]),  # empty segments still belong to a group
    ],
)
def test_segment_groups_are_contiguous_balanced_and_cover_every_segment(offsets, groups, expected):
    ranges = segment_groups(offsets, groups)
    assert ranges == expected
    if ranges:
        assert ranges[0][0] == 0 and ranges[-1][1] == len(offsets) - 1
        assert all(a < b for a, b in ranges) and all(r[1] == s[0] for r, s in itertools.pairwise(ranges))


@pytest.mark.parametrize("workers", [2, 3, 8])
def test_groups_give_the_whole_pass_up_to_rounding(network, hoods, workers):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            whole = network(hoods.points, hoods.normals, hoods.batch)
            grouped = forward_in_groups(network, hoods.points, hoods.normals, hoods.batch, workers)
        by_batch = predict_coefficients_batch(network, [hoods], workers=workers)[0]
    finally:
        torch.set_num_threads(threads)
    assert grouped.shape == whole.shape
    torch.testing.assert_close(grouped, whole, atol=1e-5, rtol=1e-5)
    inner = hoods.inner
    assert by_batch[~inner].isnan().all()  # rows outside the inner balls are not computed
    torch.testing.assert_close(by_batch[inner], whole[inner], atol=1e-5, rtol=1e-5)


def test_groups_run_in_separate_threads_and_keep_the_grad_mode(hoods):
    seen: list[tuple[str, bool]] = []

    def net(points, normals, batch):
        seen.append((threading.current_thread().name, torch.is_grad_enabled()))
        return points.sum(1, keepdim=True) + batch[:, None]  # per point: the group's local segment id

    with torch.no_grad():
        out = forward_in_groups(net, hoods.points, hoods.normals, hoods.batch, 2)
    assert len(seen) == 2 and len({name for name, _ in seen}) == 2 and not any(g for _, g in seen)
    # each group saw its own segments numbered from 0, and the rows come back in order
    offsets = hoods.offsets.tolist()
    for s0, s1 in segment_groups(offsets, 2):
        rows = slice(offsets[s0], offsets[s1])
        local = out[rows, 0] - hoods.points[rows].sum(1)
        torch.testing.assert_close(local, (hoods.batch[rows] - s0).float())


def test_an_error_in_any_group_is_raised_after_all_groups_stop(hoods):
    done = []

    def net(points, normals, batch):
        if int(batch.numel()) and points.data_ptr() != hoods.points.data_ptr():  # not the first group
            raise RuntimeError("group failed")
        done.append(1)
        return points[:, :1]

    with pytest.raises(RuntimeError, match="group failed"):
        forward_in_groups(net, hoods.points, hoods.normals, hoods.batch, 2)
    assert done == [1]


def test_a_detector_with_forward_workers_gives_the_same_grasps(network, scene):
    config = DetectionConfig(table_height=scene.table_height, min_quality=0.0, collision=None)
    plain = Detector(network).detect(scene.points, camera_position=scene.camera_position, config=config, num_centers=4)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        split = Detector(network, forward_workers=2).detect(
            scene.points, camera_position=scene.camera_position, config=config, num_centers=4
        )
    finally:
        torch.set_num_threads(threads)
    assert len(plain.grasps) == len(split.grasps) > 0
    np.testing.assert_allclose(split.grasps.qualities, plain.grasps.qualities, atol=1e-5)
    np.testing.assert_allclose(split.grasps.positions, plain.grasps.positions, atol=1e-6)
    with pytest.raises(ValueError, match="forward_workers"):
        Detector(network, forward_workers=0)


def test_service_compute_threads(monkeypatch):
    monkeypatch.setattr("orbitgrasp.service.settings.usable_cores", lambda: 4)
    assert Settings().compute_threads() == (4, 1)  # a group per core, one intra-op thread each
    assert Settings(forward_workers=1).compute_threads() == (1, None)  # torch's own default
    assert Settings(forward_workers=2, torch_threads=3).compute_threads() == (2, 3)
    assert Settings(device="cuda").compute_threads() == (1, None)
    monkeypatch.setattr("orbitgrasp.service.settings.usable_cores", lambda: 1)
    assert Settings().compute_threads() == (1, None)


def test_map_in_threads_shares_the_items_and_raises_once_every_thread_stopped():
    from orbitgrasp.model.parallel import map_in_threads

    seen, names = [], set()

    def fn(i):
        names.add(threading.current_thread().name)
        seen.append(i)
        if i == 3:
            raise ValueError("item 3")

    with pytest.raises(ValueError, match="item 3"):
        map_in_threads(fn, range(10), 2, "test")
    # the caller took 0, 2, 4, 6, 8; the pool thread 1, 3 and stopped there
    assert sorted(seen) == [0, 1, 2, 3, 4, 6, 8] and len(names) == 2
    seen.clear()
    map_in_threads(lambda i: seen.append(i), range(9), 3, "test")
    assert sorted(seen) == list(range(9))
    seen.clear()
    map_in_threads(lambda i: seen.append(i), [7], 4, "test")
    assert seen == [7]
