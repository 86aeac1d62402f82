"""Scene preprocessing: crop, outlier removal, normals, voxels, the pipeline and its counts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from orbitgrasp.model.cloud import (
    PreprocessConfig,
    RadiusOutlierConfig,
    StatisticalOutlierConfig,
    Workspace,
    crop_to_workspace,
    estimate_normals,
    preprocess,
    radius_outlier_mask,
    statistical_outlier_mask,
    voxel_downsample,
)
from orbitgrasp.model.errors import EmptyCloudError, InvalidInputError, NonFiniteError
from orbitgrasp.model.synthetic import synthetic_depth_scene


def plane_with_outliers(seed: int = 0, n_out: int = 12):
    """A 0.24 m square of table (4 mm grid, 0.3 mm noise) at z = 0.05 and isolated outliers."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.0, 0.24, 0.004)
    x, y = np.meshgrid(g, g)
    plane = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.05)], 1)
    plane += rng.normal(0, 0.0003, plane.shape)
    # Outliers 6-20 cm above the plane on a coarse lattice: no other point within 3 cm.
    cells = rng.choice(36, n_out, replace=False)
    out = np.stack(
        [0.02 + 0.04 * (cells % 6), 0.02 + 0.04 * (cells // 6), 0.11 + 0.09 * rng.random(n_out)], 1
    )
    pts = np.concatenate([plane, out])
    is_out = np.zeros(len(pts), bool)
    is_out[len(plane) :] = True
    perm = rng.permutation(len(pts))
    return pts[perm].astype(np.float32), is_out[perm]


def fibonacci_sphere(n: int, radius: float, center):
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = i * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - z * z)
    u = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    return (np.asarray(center) + radius * u).astype(np.float32), u


# ------------------------------------------------------------------ workspace / crop


def test_workspace_benchmark_and_crop_inclusive():
    ws = Workspace.benchmark()
    assert ws.lower == (0.0, 0.0, 0.05) and ws.upper == (0.3, 0.3, 0.35)
    pts = np.array(
        [[0, 0, 0.05], [0.3, 0.3, 0.35], [0.15, 0.15, 0.049], [0.31, 0.1, 0.1], [0.1, 0.1, 0.2]],
        np.float32,
    )
    np.testing.assert_array_equal(crop_to_workspace(pts, ws), [True, True, False, False, True])


def test_workspace_rejects_bad_bounds():
    with pytest.raises(InvalidInputError):
        Workspace(lower=(0, 0, 1), upper=(1, 1, 0))
    with pytest.raises(InvalidInputError):
        Workspace(lower=(0, 0), upper=(1, 1))
    with pytest.raises(dataclasses.FrozenInstanceError):
        Workspace.benchmark().lower = (0, 0, 0)


def test_config_reference_values():
    c = PreprocessConfig()
    assert c.workspace is None and c.voxel_size == 0.0055
    assert (c.statistical.num_neighbors, c.statistical.std_ratio) == (30, 4.0)
    assert (c.radius.radius, c.radius.min_points) == (0.03, 30)
    assert (c.normals.radius, c.normals.max_neighbors) == (0.04, 30)
    b = PreprocessConfig.benchmark(std_ratio=3.0)
    assert b.workspace == Workspace.benchmark() and b.statistical.std_ratio == 3.0
    with pytest.raises(TypeError):
        PreprocessConfig(voxel=0.01)  # unknown keys are an error


# ------------------------------------------------------------------ outliers


def test_statistical_removes_exactly_the_outliers():
    pts, is_out = plane_with_outliers()
    keep = statistical_outlier_mask(pts, 30, 4.0)
    np.testing.assert_array_equal(keep, ~is_out)


def test_radius_removes_exactly_the_outliers():
    pts, is_out = plane_with_outliers(seed=1)
    keep = radius_outlier_mask(pts, 0.03, 30)
    np.testing.assert_array_equal(keep, ~is_out)


def test_radius_matches_brute_force_count():
    rng = np.random.default_rng(2)
    pts = rng.random((400, 3)).astype(np.float32) * 0.2
    d = np.linalg.norm(pts[:, None].astype(np.float64) - pts[None], axis=-1)
    for r, m in [(0.03, 5), (0.05, 12), (0.02, 1)]:
        # m others: the count of the ball includes the point itself (open3d's convention).
        np.testing.assert_array_equal(radius_outlier_mask(pts, r, m), (d <= r).sum(1) >= m + 1)
    assert radius_outlier_mask(pts, 1.0, 399).all()
    assert not radius_outlier_mask(pts, 1.0, 400).any()


def test_statistical_matches_definition():
    rng = np.random.default_rng(3)
    pts = rng.random((300, 3)) ** 3
    d = np.sort(np.linalg.norm(pts[:, None] - pts[None], axis=-1), axis=1)[:, :10]  # self included
    m = d.mean(1)
    np.testing.assert_array_equal(
        statistical_outlier_mask(pts, 10, 1.0), m <= m.mean() + m.std(ddof=1)
    )


def test_statistical_keeps_regular_grid_and_tiny_clouds():
    g = np.stack(np.meshgrid(*[np.arange(6.0)] * 3), -1).reshape(-1, 3) * 0.01
    assert statistical_outlier_mask(g[:1], 30, 1.0).all()
    assert statistical_outlier_mask(np.array([[0, 0, 0], [1, 0, 0.0]]), 30, 0.0).all()


@pytest.mark.parametrize(
    "fn, args, field",
    [
        (statistical_outlier_mask, (0, 1.0), "num_neighbors"),
        (statistical_outlier_mask, (5, -1.0), "std_ratio"),
        (radius_outlier_mask, (0.0, 3), "radius"),
        (radius_outlier_mask, (0.1, 2.5), "min_points"),
        (estimate_normals, (0.1, 2), "max_neighbors"),
        (voxel_downsample, (-0.1,), "voxel_size"),
    ],
)
def test_bad_parameters(fn, args, field):
    with pytest.raises(InvalidInputError) as e:
        fn(np.zeros((5, 3)), *args)
    assert e.value.field == field


# ------------------------------------------------------------------ normals


def test_sphere_normals_radial_and_towards_camera():
    center = np.array([0.15, 0.15, 0.1])
    pts, u = fibonacci_sphere(4000, 0.05, center)
    cam = np.array([0.5, 0.4, 0.6])
    est = estimate_normals(pts, 0.02, 30, cam)
    assert est.normals.dtype == np.float32 and not est.fallback.any()
    np.testing.assert_allclose(np.linalg.norm(est.normals, axis=1), 1.0, atol=1e-5)
    cos = np.abs((est.normals * u).sum(1))
    assert cos.min() > 0.995
    assert ((est.normals * (cam - pts)).sum(1) >= 0).all()
    # Points that see the camera get the outward (radial) normal.
    visible = (u * (cam - pts)).sum(1) > 0.01
    assert ((est.normals[visible] * u[visible]).sum(1) > 0.99).all()


def test_per_point_cameras_orient_each_point_towards_its_own_view():
    center = np.array([0.15, 0.15, 0.1])
    pts, _u = fibonacci_sphere(4000, 0.05, center)
    cams = np.where((pts[:, :1] > center[0]), [[1.0, 0.15, 0.1]], [[-1.0, 0.15, 0.1]])
    est = estimate_normals(pts, 0.02, 30, cams)
    assert ((est.normals * (cams - pts)).sum(1) >= 0).all()
    # Through the pipeline, cameras are filtered along with their points.
    cloud = preprocess(pts, camera_position=cams, config=PreprocessConfig(workspace=None, statistical=None, radius=None, voxel_size=None))
    assert ((cloud.normals * (cams - cloud.points)).sum(1) >= 0).all()
    with pytest.raises(InvalidInputError):
        preprocess(pts, camera_position=cams[:-1])


def test_normals_without_camera_point_up_and_plane_is_z():
    pts, is_out = plane_with_outliers()
    est = estimate_normals(pts[~is_out], 0.04, 30)
    assert (est.normals[:, 2] > 0.99).all()
    est = estimate_normals(pts, 0.04, 30)  # the isolated outliers fall back to +z
    np.testing.assert_array_equal(est.fallback, is_out)
    np.testing.assert_array_equal(est.normals[is_out], np.tile([0, 0, 1.0], (is_out.sum(), 1)))


def test_normal_fallback_towards_camera():
    pts = np.array(
        [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [0, 5, 0]], np.float32
    )  # a line + a loner
    cam = np.array([0.0, 0.0, 10.0])
    est = estimate_normals(pts, 1.5, 30, cam)
    assert est.fallback.all()  # line: rank 1; loner: no neighbours
    want = (cam - pts) / np.linalg.norm(cam - pts, axis=1, keepdims=True)
    np.testing.assert_allclose(est.normals, want, atol=1e-6)


def test_normals_camera_validation():
    with pytest.raises(InvalidInputError) as e:
        estimate_normals(np.zeros((4, 3)), 0.1, 10, camera_position=[1, 2])
    assert e.value.field == "camera_position"
    with pytest.raises(NonFiniteError):
        estimate_normals(np.zeros((4, 3)), 0.1, 10, camera_position=[1, 2, np.nan])


# ------------------------------------------------------------------ voxels


def test_voxel_centroids_match_brute_force():
    rng = np.random.default_rng(4)
    pts = (rng.random((3000, 3)) * 0.1 - 0.03).astype(np.float32)
    nrm = rng.normal(size=(3000, 3)).astype(np.float32)
    grid = voxel_downsample(pts, 0.01, nrm, horizontal_z=True)
    cells = np.floor(pts.astype(np.float64) / 0.01).astype(int)
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(map(tuple, cells)):
        groups.setdefault(c, []).append(i)
    keys = sorted(groups)
    assert len(grid.points) == len(keys) and grid.counts.sum() == 3000
    unit = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    for j, key in enumerate(keys):
        idx = groups[key]
        np.testing.assert_allclose(grid.points[j], pts[idx].mean(0), atol=1e-7)
        s = unit[idx].sum(0)
        np.testing.assert_allclose(grid.normals[j], s / np.linalg.norm(s), atol=1e-5)
        assert grid.counts[j] == len(idx)
        z = unit[idx, 2]
        assert abs(grid.horizontal_z[j]) == pytest.approx(np.abs(z).min(), abs=1e-6)
        assert grid.horizontal_z[j] == pytest.approx(z[np.argmin(np.abs(z))], abs=1e-6)


def test_voxel_independent_of_input_order():
    rng = np.random.default_rng(5)
    pts = (rng.random((5000, 3)) * 0.3).astype(np.float32)
    pts[4900:] = pts[:100]  # exact duplicates with other normals: ties in the canonical order
    nrm = rng.normal(size=(5000, 3)).astype(np.float32)
    a = voxel_downsample(pts, 0.0055, nrm, horizontal_z=True)
    perm = rng.permutation(5000)
    b = voxel_downsample(pts[perm], 0.0055, nrm[perm], horizontal_z=True)
    np.testing.assert_array_equal(a.points, b.points)  # bitwise
    np.testing.assert_array_equal(a.normals, b.normals)
    np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(a.horizontal_z, b.horizontal_z)
    without = voxel_downsample(pts, 0.0055)
    assert without.normals is None and without.horizontal_z is None
    assert voxel_downsample(pts, 0.0055, nrm).horizontal_z is None  # only when asked


def test_voxel_order_is_canonical_when_points_of_a_cell_share_x():
    """The fast sort on (cell, x) is only taken without ties in x inside a cell; with them
    (a cloud on an x-grid, no exact duplicates) the result is still bitwise order-free."""
    rng = np.random.default_rng(6)
    for grid_x in (False, True):  # without ties (the fast sort), with them (the full one)
        pts = (rng.random((4000, 3)) * 0.2).astype(np.float32)
        if grid_x:
            pts[:, 0] = np.round(pts[:, 0] / 0.001) * 0.001  # equal x inside 5.5 mm cells
        nrm = rng.normal(size=(4000, 3)).astype(np.float32)
        a = voxel_downsample(pts, 0.0055, nrm)
        perm = rng.permutation(4000)
        b = voxel_downsample(pts[perm], 0.0055, nrm[perm])
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.normals, b.normals)
        np.testing.assert_array_equal(a.counts, b.counts)
        # and the sums run in the order of a sort on (cell, x, y, z): bitwise its centroids
        cells = np.floor(pts.astype(np.float64) / 0.0055).astype(np.int64)
        order = np.lexsort([pts[:, 2], pts[:, 1], pts[:, 0], cells[:, 2], cells[:, 1], cells[:, 0]])
        c = cells[order]
        starts = np.flatnonzero(np.append(True, (c[1:] != c[:-1]).any(axis=1)))
        sums = np.add.reduceat(pts[order].astype(np.float64), starts, axis=0)
        counts = np.diff(np.append(starts, len(pts)))
        np.testing.assert_array_equal(a.points, (sums / counts[:, None]).astype(np.float32))


def test_voxel_cancelling_normals_are_defined():
    pts = np.array([[0.001, 0.001, 0.001], [0.002, 0.002, 0.002]], np.float32)
    g = voxel_downsample(pts, 0.01, np.array([[0, 0, 1.0], [0, 0, -1.0]]))
    assert len(g.points) == 1 and np.isfinite(g.normals).all()
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-6)


# ------------------------------------------------------------------ pipeline


def test_preprocess_counts_every_stage():
    pts, is_out = plane_with_outliers()
    pts = pts + np.float32([0.01, 0.01, 0.01])  # clear of the workspace floor z = 0.05
    far = np.array([[1.0, 1.0, 1.0], [-1.0, 0.1, 0.1]], np.float32)  # cropped away
    cloud = preprocess(
        np.concatenate([pts, far]),
        camera_position=[0.1, 0.1, 0.6],
        config=PreprocessConfig.benchmark(),
    )
    s = cloud.stats
    n = len(pts) + 2
    assert (s.input, s.cropped, s.statistical, s.radius) == (
        n,
        len(pts),
        (~is_out).sum(),
        (~is_out).sum(),
    )
    assert s.voxel == len(cloud) < s.radius and s.normals_estimated and s.normal_fallbacks == 0
    assert cloud.points.dtype == np.float32 and cloud.normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-5)
    assert (cloud.normals[:, 2] > 0.99).all()


def test_preprocess_equals_the_chain_of_stages():
    """The shared neighbour table of preprocess gives what the stage functions give one by one."""
    scene = synthetic_depth_scene(seed=1)
    cfg = PreprocessConfig.benchmark()
    cloud = preprocess(scene.points, camera_position=scene.camera_position, config=cfg)
    p = scene.points[crop_to_workspace(scene.points, cfg.workspace)]
    p = p[statistical_outlier_mask(p, 30, 4.0)]
    p = p[radius_outlier_mask(p, 0.03, 30)]
    est = estimate_normals(p, 0.04, 30, scene.camera_position)
    grid = voxel_downsample(p, 0.0055, est.normals)
    np.testing.assert_array_equal(cloud.points, grid.points)
    np.testing.assert_array_equal(cloud.normals, grid.normals)
    assert cloud.stats.radius == len(p)
    assert cloud.stats.cropped > cloud.stats.statistical > cloud.stats.radius  # both filters act
    assert 2000 < len(cloud) < 6000  # the brief: about 4k-6k after downsampling
    # Table voxels (away from objects) have normals close to +z.
    table = (cloud.points[:, 2] < 0.052) & (cloud.points[:, 0] < 0.04)
    assert table.sum() > 50 and np.median(cloud.normals[table, 2]) > 0.99


def test_preprocess_given_normals_are_carried_not_estimated():
    pts, is_out = plane_with_outliers()
    rng = np.random.default_rng(6)
    given = rng.normal(size=pts.shape)
    cfg = PreprocessConfig(voxel_size=None, normals=None)
    cloud = preprocess(pts, normals=given, config=cfg)
    assert not cloud.stats.normals_estimated and cloud.stats.normal_fallbacks == 0
    want = given[~is_out] / np.linalg.norm(given[~is_out], axis=1, keepdims=True)
    np.testing.assert_allclose(cloud.normals, want, atol=1e-6)
    np.testing.assert_array_equal(cloud.points, pts[~is_out])


def test_preprocess_disabled_stages_keep_counts():
    pts, _ = plane_with_outliers()
    cfg = PreprocessConfig(statistical=None, radius=None, voxel_size=None)
    cloud = preprocess(pts, config=cfg)
    s = cloud.stats
    assert s.input == s.cropped == s.statistical == s.radius == s.voxel == len(pts)
    assert s.normal_fallbacks == 12  # the isolated outliers


def test_preprocess_errors():
    pts, _ = plane_with_outliers()
    with pytest.raises(EmptyCloudError) as e:
        preprocess(pts + 10.0, config=PreprocessConfig.benchmark())
    assert "crop" in str(e.value)
    with pytest.raises(EmptyCloudError) as e:
        preprocess(pts[:20], config=PreprocessConfig(statistical=None))
    assert "radius outlier" in str(e.value)
    with pytest.raises(InvalidInputError) as e:
        preprocess(pts, config=PreprocessConfig(normals=None))
    assert e.value.field == "config.normals"
    with pytest.raises(InvalidInputError) as e:
        preprocess(pts, normals=np.ones((3, 3)))
    assert e.value.field == "normals"
    with pytest.raises(InvalidInputError) as e:
        preprocess(pts, config=PreprocessConfig(radius=RadiusOutlierConfig(radius=-1.0)))
    assert e.value.field == "radius"
    with pytest.raises(InvalidInputError):
        preprocess(
            pts, config=PreprocessConfig(statistical=StatisticalOutlierConfig(num_neighbors=0))
        )
    with pytest.raises(NonFiniteError):
        preprocess(np.full((4, 3), np.nan))


def test_synthetic_scene_outliers_far_from_surfaces_are_removed():
    scene = synthetic_depth_scene(seed=2)
    cloud = preprocess(
        scene.points,
        camera_position=scene.camera_position,
        config=PreprocessConfig(voxel_size=None),
    )
    removed = cloud.stats.input - cloud.stats.radius
    assert 0.7 * scene.is_outlier.sum() < removed <= scene.is_outlier.sum()


def test_searches_break_exact_ties_by_at_most_a_nanometre():
    """Exact duplicates made k-d tree searches quadratic; the searched coordinates carry a
    fixed sub-nanometre jitter: distinct, deterministic, and the filters' counts unchanged."""
    from orbitgrasp.model.cloud._preprocess import _TIE_BREAK, _search_coordinates

    pts = np.zeros((1000, 3), np.float32)
    a, b = _search_coordinates(pts), _search_coordinates(pts)
    assert np.array_equal(a, b) and np.abs(a).max() <= _TIE_BREAK
    assert len(np.unique(a, axis=0)) == len(a)
    cloud = preprocess(np.zeros((20000, 3), np.float32))  # all one point: one voxel
    assert cloud.points.shape == (1, 3) and np.allclose(cloud.points, 0.0, atol=1e-6)


def test_knn_table_is_the_brute_force_one_before_and_after_a_filter():
    """The one k-NN table of :func:`preprocess` (a sliding-midpoint k-d tree, then
    ``subset`` after the filters) holds exactly the brute-force neighbours, in order."""
    from orbitgrasp.model.cloud._preprocess import _Knn

    scene = synthetic_depth_scene(seed=4)
    pts = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:1500]]
    k = 12

    def brute(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # s: the tie-broken coordinates searched
        d = np.linalg.norm(s[:, None] - s[None], axis=-1)
        idx = np.argsort(d, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(d, idx, axis=1), idx

    knn = _Knn(pts, k)
    d, i = brute(knn.search)
    np.testing.assert_array_equal(knn.index, i)
    np.testing.assert_allclose(knn.dist, d, rtol=0, atol=1e-15)
    keep = np.random.default_rng(1).random(len(pts)) > 0.2
    sub = knn.subset(keep)
    d, i = brute(knn.search[keep])  # a filtered cloud keeps its points' coordinates
    np.testing.assert_array_equal(sub.index, i)
    np.testing.assert_allclose(sub.dist, d, rtol=0, atol=1e-15)


def test_knn_column_is_the_subset_tables_column():
    """ROR reads one column of the SOR survivors' table without building it
    (``_Knn.column``): the same distances as ``subset``, also when fewer points than
    ``k`` survive."""
    from orbitgrasp.model.cloud._preprocess import _Knn

    scene = synthetic_depth_scene(seed=5)
    pts = scene.points[np.random.default_rng(2).permutation(len(scene.points))[:2000]]
    knn = _Knn(pts, 9)
    rng = np.random.default_rng(3)
    for keep in (rng.random(2000) > 0.3, np.ones(2000, bool), np.arange(2000) < 6):
        sub = knn.subset(keep)
        for j in (0, 4, min(8, sub.k - 1)):
            np.testing.assert_array_equal(knn.column(keep, j), sub.dist[:, j])
