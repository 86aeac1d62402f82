"""The detection pipeline's stages, with a stand-in network isolating the pipeline."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from orbitgrasp.model.detection import DetectionConfig, Detector, rotation_nms
from orbitgrasp.model.errors import EmptyCloudError, NonFiniteError
from orbitgrasp.model.so3 import spherical_harmonics
from orbitgrasp.model.synthetic import synthetic_depth_scene


class TopDownPreference(torch.nn.Module):
    """Stand-in network: every point's quality function peaks at the straight-down approach.

    ``f(u) = 4 pi / (L+1)^2 * sum_lm Y_lm(-z) Y_lm(u) - 1`` is a zonal bump around ``-z``
    (rotation-invariant in form, so the pipeline sees a well-defined optimum).
    """

    def __init__(self, lmax: int = 3) -> None:
        super().__init__()
        self.lmax = lmax
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, points, normals, batch):
        down = torch.tensor([0.0, 0.0, -1.0], dtype=points.dtype)
        c = spherical_harmonics(down, self.lmax) * (4 * np.pi / (self.lmax + 1) ** 2) * 4.0
        out = c.expand(points.shape[0], -1).clone()
        out[:, 0] -= 2.0 * np.sqrt(4 * np.pi)  # shift so only near-vertical approaches pass 0.5
        return out


@pytest.fixture(scope="module")
def scene():
    return synthetic_depth_scene(seed=3)


@pytest.fixture(scope="module")
def detector():
    from orbitgrasp.model.cloud import PreprocessConfig

    return Detector(TopDownPreference(), preprocess_config=PreprocessConfig.benchmark())


def test_grasps_are_ranked_valid_poses(detector, scene):
    config = DetectionConfig(table_height=scene.table_height, top_k=25, min_quality=0.5)
    det = detector.detect(scene.points, camera_position=scene.camera_position, config=config, num_centers=5)
    g = det.grasps
    assert 0 < len(g) <= 25
    assert np.all(np.diff(g.qualities) <= 1e-12) and np.all(g.qualities >= 0.5)
    assert np.allclose(np.linalg.det(g.rotations), 1.0, atol=1e-6)
    assert np.allclose(g.rotations[:, :, 1], g.normals, atol=1e-5)  # y = closing = normal
    assert np.allclose(np.einsum("gi,gi->g", g.rotations[:, :, 2], g.normals), 0.0, atol=1e-5)
    # Preferred top-down: the best approaches point mostly downwards.
    assert np.mean(g.rotations[:, 2, 2] < -0.5) > 0.8
    # Poses and quaternions agree.
    q = g.quaternions_xyzw
    _x, y, z, _w = q.T
    r00 = 1 - 2 * (y * y + z * z)
    assert np.allclose(r00, g.rotations[:, 0, 0], atol=1e-6)
    assert np.allclose(g.poses[:, :3, 3], g.positions)
    # The near finger stays clear of the contact, the TCP inside the object side.
    assert np.all(g.positions[:, 2] >= scene.table_height - 1e-9)
    assert set(det.timing) == {"preprocess", "inference", "postprocess"}
    assert det.stats.input == len(scene.points)


def test_filters_change_the_answer_as_documented(detector, scene):
    base = DetectionConfig(table_height=scene.table_height, min_quality=0.0, nms_translation=0.0)
    det = detector.detect(scene.points, camera_position=scene.camera_position, config=base, num_centers=10)
    strict = DetectionConfig(table_height=scene.table_height, min_quality=0.0, nms_translation=0.0,
                             max_approach_angle_deg=20.0)
    det2 = detector.detect(scene.points, camera_position=scene.camera_position, config=strict, num_centers=10)
    angle = np.degrees(np.arccos(np.clip(-det2.grasps.rotations[:, 2, 2], -1, 1)))
    assert len(det2.grasps) <= len(det.grasps) and np.all(angle <= 20.0 + 1e-6)
    nms = DetectionConfig(table_height=scene.table_height, min_quality=0.0, nms_translation=0.02)
    det3 = detector.detect(scene.points, camera_position=scene.camera_position, config=nms, num_centers=10)
    assert len(det3.grasps) < len(det.grasps)
    with_coeffs = detector.detect(scene.points, camera_position=scene.camera_position, config=base, num_centers=10,
                                  return_coefficients=True)
    predicted = ~np.isnan(with_coeffs.point_quality)
    assert predicted.any() and np.all(np.isnan(with_coeffs.coefficients[~predicted]))
    assert np.all(np.isfinite(with_coeffs.coefficients[predicted]))


def test_a_fitted_table_reaches_the_filters_as_a_given_one_does(detector, scene):
    # config.table_height is the given table only; the table used is Detection.table.
    from orbitgrasp.model.orbit import table_backoff
    from orbitgrasp.model.table import TableFitConfig

    fit = DetectionConfig(table_fit=TableFitConfig(), min_quality=0.0, nms_translation=0.0)
    fitted = detector.detect(scene.points, camera_position=scene.camera_position, config=fit, num_centers=5)
    assert fitted.table.source == "fit" and fit.table_height is None
    given = DetectionConfig(table_height=fitted.table.height, min_quality=0.0, nms_translation=0.0)
    same = detector.detect(scene.points, camera_position=scene.camera_position, config=given, num_centers=5)
    assert same.table.source == "given" and len(same.grasps) == len(fitted.grasps) > 0
    np.testing.assert_array_equal(same.grasps.positions, fitted.grasps.positions)
    # Backed off from the fitted table: backing off again would not move a grasp.
    g = fitted.grasps
    moved, clear = table_backoff(torch.from_numpy(g.positions), torch.from_numpy(g.rotations), fitted.table.height)
    assert bool(clear.all()) and np.allclose(moved.numpy(), g.positions)


def test_nms_keeps_the_best_of_duplicates_and_treats_the_half_turn_as_equal():
    r = torch.eye(3, dtype=torch.float64)
    half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
    positions = torch.tensor([[0, 0, 0], [0.001, 0, 0], [0.1, 0, 0], [0.0, 0.002, 0]], dtype=torch.float64)
    rotations = torch.stack([r, r, r, half_turn])
    assert rotation_nms(positions, rotations, 0.01, 30.0).tolist() == [0, 2]
    assert rotation_nms(positions, rotations, 0.0, 30.0).tolist() == [0, 1, 2, 3]


def test_bad_clouds_raise_typed_errors(detector):
    with pytest.raises(NonFiniteError) as e:
        detector.detect(np.array([[0.1, 0.1, np.nan]] * 50, dtype=np.float32))
    assert e.value.field == "points" and e.value.count == 50
    with pytest.raises(EmptyCloudError):
        detector.detect(np.zeros((0, 3), dtype=np.float32))
    with pytest.raises(ValueError):
        DetectionConfig(min_quality=1.5)


def box_surface(size=(0.10, 0.04, 0.06), spacing=0.002):
    """Points and outward normals on the five visible faces of a box standing on z = 0."""
    sx, sy, sz = size
    pts, nrm = [], []
    xs = np.arange(-sx / 2, sx / 2 + 1e-9, spacing)
    ys = np.arange(-sy / 2, sy / 2 + 1e-9, spacing)
    zs = np.arange(0.0, sz + 1e-9, spacing)
    for sign in (-1.0, 1.0):
        x, z = np.meshgrid(xs, zs)
        pts.append(np.stack([x.ravel(), np.full(x.size, sign * sy / 2), z.ravel()], 1))
        nrm.append(np.tile([0.0, sign, 0.0], (x.size, 1)))
        y, z = np.meshgrid(ys, zs)
        pts.append(np.stack([np.full(y.size, sign * sx / 2), y.ravel(), z.ravel()], 1))
        nrm.append(np.tile([sign, 0.0, 0.0], (y.size, 1)))
    x, y = np.meshgrid(xs, ys)
    pts.append(np.stack([x.ravel(), y.ravel(), np.full(x.size, sz)], 1))
    nrm.append(np.tile([0.0, 0.0, 1.0], (x.size, 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def test_object_width_of_a_4_cm_box_between_the_pads():
    from orbitgrasp.model.detection import object_widths

    points, _ = box_surface()
    top_down = np.array([[[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]]])  # columns x, y (closing), z (approach)
    across_x = np.array([[[0, -1.0, 0], [1.0, 0, 0], [0, 0, -1.0]]])  # closing along the 10 cm side
    tcp = np.array([[0.0, 0.0, 0.04]])
    assert abs(object_widths(tcp, top_down, points)[0] - 0.04) < 0.003
    assert abs(object_widths(tcp, across_x, points)[0] - 0.08) < 0.003  # wider than the opening: capped
    assert np.isnan(object_widths(tcp + np.array([0.5, 0, 0]), top_down, points)[0])  # nothing between the pads
    # Points on the table are not the object's.
    table = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 81), np.linspace(-0.2, 0.2, 81), [0.0]), -1).reshape(-1, 3)
    low = np.array([[0.0, 0.0, 0.03]])
    assert abs(object_widths(low, top_down, np.concatenate([points, table]), table_height=0.0)[0] - 0.04) < 0.003


def test_detection_reports_object_width_and_the_funnel(detector):
    points, normals = box_surface()
    points = points + np.array([0.15, 0.15, 0.05])  # in the benchmark workspace, on its table
    config = DetectionConfig(table_height=0.05, min_quality=0.5, collision=None)
    det = detector.detect(points, normals=normals, config=config, num_centers=4)
    g = det.grasps
    assert len(g) > 0 and g.object_widths.shape == (len(g),)
    across_y = np.abs(g.rotations[:, 1, 1]) > 0.95
    assert across_y.any()
    assert np.allclose(g.object_widths[across_y], 0.04, atol=0.004)
    assert np.all(g.widths == config.gripper.max_opening)
    counts = list(det.funnel.as_dict().values())
    assert det.funnel.input_points == len(points) and det.funnel.returned == len(g)
    assert all(a >= b for a, b in itertools.pairwise(counts[2:]))  # orientations, then grasps, only shrink
    assert det.funnel.empty_stage() is None
    # An answer left empty by a stage says which one.
    strict = detector.detect(points, normals=normals, config=DetectionConfig(table_height=0.05, min_quality=1.0),
                             num_centers=4)
    assert len(strict.grasps) == 0 and strict.funnel.empty_stage() == "quality"
    steep = DetectionConfig(table_height=0.05, min_angle_to_up_deg=180.0)
    assert detector.detect(points, normals=normals, config=steep, num_centers=4).funnel.empty_stage() == "approach"


def test_near_table_normals_take_the_tilt_of_their_most_horizontal_one():
    from orbitgrasp.model.errors import InvalidInputError
    from orbitgrasp.model.table import TableNormals, level_normals_near_table

    table = 0.05
    points = np.array([[0, 0, table + 0.005], [0, 0, table + 0.030], [0, 0, table + 0.0005], [0, 0, table + 0.010]])
    normals = np.array([[0.6, 0.0, 0.8], [0.6, 0.0, 0.8], [0.6, 0.0, 0.8], [0.0, 0.0, 1.0]])
    horizontal = np.array([0.1, 0.1, 0.1, 0.1])
    out = level_normals_near_table(points, normals, horizontal, table)
    # in the band: z from the most horizontal normal, x, y rescaled along their own direction
    np.testing.assert_allclose(out[0], [np.sqrt(1 - 0.01), 0.0, 0.1], atol=1e-6)
    # above or below the band, and a normal with no horizontal part: unchanged
    np.testing.assert_array_equal(out[1:], normals[1:].astype(np.float32))
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-6)
    assert normals[0, 2] == 0.8  # the input is left alone
    wide = level_normals_near_table(points, normals, horizontal, table, TableNormals(low=0.0, high=0.04))
    assert wide[1, 2] == pytest.approx(0.1) and wide[2, 2] == pytest.approx(0.1)
    # a taken |z| between nudge and twice it moves nudge towards 0 (the reference code's step)
    tilted = level_normals_near_table(points[:1], normals[:1], np.array([-0.15]), table)
    assert tilted[0, 2] == pytest.approx(-0.05) and np.linalg.norm(tilted[0]) == pytest.approx(1.0)
    kept = level_normals_near_table(points[:1], normals[:1], np.array([-0.15]), table, TableNormals(nudge=0.0))
    assert kept[0, 2] == pytest.approx(-0.15)
    with pytest.raises(InvalidInputError, match="low < high"):
        TableNormals(low=0.02, high=0.01)


def test_table_normals_change_only_the_band_above_a_known_table(detector, scene):
    from orbitgrasp.model.table import TableNormals

    assert DetectionConfig().table_normals == TableNormals()  # on by default
    config = DetectionConfig(table_height=scene.table_height, min_quality=0.0, table_normals=None)
    plain = detector.prepare(scene.points, camera_position=scene.camera_position, config=config, num_centers=5)
    levelled = detector.prepare(
        scene.points, camera_position=scene.camera_position, config=DetectionConfig(
            table_height=scene.table_height, min_quality=0.0), num_centers=5)
    cloud, other = plain.cloud, levelled.cloud
    assert cloud.horizontal_z is None and other.horizontal_z is not None  # kept only when asked
    np.testing.assert_array_equal(cloud.points, other.points)
    height = cloud.points[:, 2] - scene.table_height
    band = (height > 0.001) & (height < 0.015)
    changed = (cloud.normals != other.normals).any(axis=1)
    assert changed.any() and not (changed & ~band).any()
    # a levelled normal has its voxel's most horizontal z (nudged), and its own horizontal direction
    z = other.horizontal_z[changed].astype(np.float64)
    z = np.where((np.abs(z) > 0.1) & (np.abs(z) < 0.2), z - np.sign(z) * 0.1, z)
    np.testing.assert_allclose(other.normals[changed, 2], z, atol=1e-6)
    xy, xy_other = cloud.normals[changed, :2], other.normals[changed, :2]
    cosine = (xy * xy_other).sum(1) / np.linalg.norm(xy, axis=1) / np.linalg.norm(xy_other, axis=1)
    np.testing.assert_allclose(cosine, 1.0, atol=1e-5)
    # without a known table (the lowest point stands in) nothing is levelled
    unknown = detector.prepare(scene.points, camera_position=scene.camera_position, config=DetectionConfig(
        table_normals=TableNormals()), num_centers=5)
    assert unknown.table.source == "lowest"
    np.testing.assert_array_equal(unknown.cloud.normals, cloud.normals)


def _flat_box_cloud(lean: float = 0.45) -> tuple[np.ndarray, np.ndarray]:
    """A table (z = 0.05) with a 4 x 4 x 1.2 cm box on it, 2 mm spacing, and normals as a
    PCA of such a cloud gives them: the sides' lean up by ``lean`` (their z)."""
    table, top = 0.05, 0.062
    g = np.arange(0.0, 0.3001, 0.002)
    tx, ty = np.meshgrid(g, g, indexing="ij")
    plane = np.column_stack([tx.ravel(), ty.ravel(), np.full(tx.size, table)])
    plane = plane[(np.abs(plane[:, 0] - 0.15) > 0.021) | (np.abs(plane[:, 1] - 0.15) > 0.021)]
    s = np.arange(-0.02, 0.0201, 0.002)
    bx, by = np.meshgrid(s, s, indexing="ij")
    lid = np.column_stack([bx.ravel() + 0.15, by.ravel() + 0.15, np.full(bx.size, top)])
    sides, side_normals = [], []
    for z in np.arange(table + 0.002, top - 0.0005, 0.002):
        for axis, sign in itertools.product((0, 1), (-1.0, 1.0)):
            p = np.column_stack([s + 0.15, s + 0.15, np.full(s.size, z)])
            p[:, axis] = 0.15 + sign * 0.02
            n = np.zeros((s.size, 3))
            n[:, axis], n[:, 2] = sign * np.sqrt(1 - lean**2), lean
            sides.append(p), side_normals.append(n)
    points = np.concatenate([plane, lid, *sides])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(plane) + len(lid), 1)), *side_normals])
    return points.astype(np.float32), normals.astype(np.float32)


def test_rim_fallback_decodes_a_flat_objects_rims_only_where_nothing_else_is_left(detector, scene):
    from orbitgrasp.model.table import RimNormals

    points, normals = _flat_box_cloud()
    assert DetectionConfig().rim_normals == RimNormals()  # the default
    plain_config = DetectionConfig(table_height=0.05, table_normals=None, collision=None, rim_normals=None)
    plain = detector.detect(points, normals=normals, config=plain_config, num_centers=8)
    assert len(plain.grasps) == 0 and not plain.rim_fallback  # the leaning sides' orbits miss straight down
    rims = detector.detect(points, normals=normals, num_centers=8,
                           config=DetectionConfig(table_height=0.05, table_normals=None, collision=None,
                                                  rim_normals=RimNormals()))
    assert rims.rim_fallback and len(rims.grasps) > 0 and rims.funnel.returned == len(rims.grasps)
    g = rims.grasps
    np.testing.assert_allclose(g.normals[:, 2], 0.0, atol=1e-6)  # decoded with horizontal normals
    assert ((g.contacts[:, 2] > 0.051) & (g.contacts[:, 2] < 0.065)).all()
    np.testing.assert_allclose(g.rotations[:, :, 1], g.normals, atol=1e-5)  # closing along them
    assert (g.rotations[:, 2, 2] < -0.9).all()  # the stand-in's straight-down approaches
    np.testing.assert_array_equal(rims.normals, plain.normals)  # the cloud (the network's input) is as it was
    # where the plain decoding finds grasps, the fallback changes nothing
    config = DetectionConfig(table_height=scene.table_height, rim_normals=None)
    base = detector.detect(scene.points, camera_position=scene.camera_position, config=config, num_centers=5)
    same = detector.detect(scene.points, camera_position=scene.camera_position, num_centers=5,
                           config=DetectionConfig(table_height=scene.table_height, rim_normals=RimNormals()))
    assert len(base.grasps) > 0 and not same.rim_fallback
    np.testing.assert_array_equal(same.grasps.positions, base.grasps.positions)
    assert same.funnel == base.funnel
    # always: the rims are decoded so in the first pass
    always = detector.detect(points, normals=normals, num_centers=8,
                             config=DetectionConfig(table_height=0.05, table_normals=None, collision=None,
                                                    rim_normals=RimNormals(fallback=False)))
    assert not always.rim_fallback
    np.testing.assert_array_equal(always.grasps.positions, rims.grasps.positions)


def test_horizontal_rims_keep_top_faces_and_points_outside_the_band():
    from orbitgrasp.model.errors import InvalidInputError
    from orbitgrasp.model.table import RimNormals, horizontal_rims

    table = 0.05
    contacts = torch.tensor([[0, 0, table + 0.008], [0, 0, table + 0.010], [0, 0, table + 0.030],
                             [0, 0, table + 0.0005], [0, 0, table + 0.005]], dtype=torch.float64)
    normals = torch.tensor([[0.0, -0.8, 0.6], [0.1, 0.0, 0.995], [0.8, 0.0, 0.6], [0.8, 0.0, 0.6],
                            [0.0, 0.0, -1.0]], dtype=torch.float64)
    out, rim = horizontal_rims(contacts, normals, table, RimNormals(below=0.7))
    assert rim.tolist() == [True, False, False, False, False]
    torch.testing.assert_close(out[0], torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(out[1:], normals[1:])  # a top face, above and below the band, no horizontal part
    assert not horizontal_rims(contacts, normals, table, RimNormals(below=0.5))[1].any()
    for bad in ({"below": 0.0}, {"below": 1.0}, {"low": 0.02, "high": 0.01}):
        with pytest.raises(InvalidInputError, match="rim"):
            RimNormals(**bad)
