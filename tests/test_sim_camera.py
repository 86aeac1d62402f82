"""Cameras and observations in real PyBullet (DIRECT): projection, viewpoints, noise, ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from orbitgrasp.simulator.bullet import World, invert, pose
from orbitgrasp.simulator.camera import (
    MULTI_VIEW_POSITIONS,
    Camera,
    Intrinsics,
    depth_to_points,
    look_at,
    multi_view,
    observe,
    random_view,
    render,
)
from orbitgrasp.simulator.objects import ObjectSet
from orbitgrasp.simulator.scene import TABLE_HEIGHT, Scene

BOX_SIZE = np.array([0.10, 0.06, 0.04])
BOX_URDF = """<?xml version="1.0"?>
<robot name="box">
  <link name="base_link">
    <inertial><mass value="0.0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
    <visual><geometry><box size="{0} {1} {2}"/></geometry></visual>
    <collision><geometry><box size="{0} {1} {2}"/></geometry></collision>
  </link>
</robot>
"""
# a box standing on one edge-ish: rotated about a tilted axis, above the table
T_WORLD_BOX = pose(
    (0.14, 0.16, 0.12), np.array([0.2, -0.3, 0.4, 0.84]) / np.linalg.norm([0.2, -0.3, 0.4, 0.84])
)


@pytest.fixture(params=[True, False], ids=["egl", "tiny"])
def world(request: pytest.FixtureRequest):
    w = World(egl=request.param)
    yield w
    w.close()


@pytest.fixture
def box_world(world: World, tmp_path: Path):
    """The world with the table and a static box of known size and pose."""
    urdf = tmp_path / "box.urdf"
    urdf.write_text(BOX_URDF.format(*BOX_SIZE))
    scene = Scene(world, cache_dir=tmp_path / "cache")
    table = scene.setup_table()
    box = world.load_urdf(urdf, T_WORLD_BOX, fixed=True)
    return world, table, box


def _box_distance(points: np.ndarray) -> np.ndarray:
    """Unsigned distance of world points to the box's surface (metres)."""
    t = invert(T_WORLD_BOX)
    q = np.abs(points @ t[:3, :3].T + t[:3, 3]) - BOX_SIZE / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return np.abs(outside + inside)


def _box_corners() -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    local = signs * BOX_SIZE / 2
    return local @ T_WORLD_BOX[:3, :3].T + T_WORLD_BOX[:3, 3]


CAMERAS = {
    "front": look_at((0.55, 0.10, 0.40), (0.15, 0.15, 0.08)),
    "high": look_at((0.20, 0.05, 0.60), (0.14, 0.16, 0.10)),
    "rolled": look_at((-0.15, 0.40, 0.35), (0.15, 0.15, 0.10), up=(1.0, 1.0, 0.0)),
}


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_back_projection_lands_on_box_and_table(box_world, name: str) -> None:
    world, table, box = box_world
    k = Intrinsics(cx=330.0, cy=230.0)  # an off-centre principal point tests the shift terms
    cam = Camera(k, CAMERAS[name])
    image = render(world, cam)
    assert image.depth.dtype == np.float32 and image.segmentation.dtype == np.int32
    assert image.depth.shape == image.segmentation.shape == (480, 640)
    points, index, bodies = depth_to_points(image)
    on_box = points[bodies == box]
    d = _box_distance(on_box)
    tol = 1e-3 if world.egl else 1e-4  # the EGL z-buffer is coarser
    assert len(on_box) > 2000
    assert np.quantile(d, 0.99) < tol and d.max() < 2e-3
    # the silhouette's area: pixels of the box vs. the projected corners' hull
    uv, depth = cam.project(_box_corners())
    assert (depth > 0).all()
    area = ConvexHull(uv).volume
    assert len(on_box) == pytest.approx(area, rel=0.03)
    # the box's pixels are where the projection says
    v, u = np.divmod(index[bodies == box], k.width)
    assert np.allclose([u.mean(), v.mean()], uv.mean(axis=0), atol=15)
    on_table = points[bodies == table]
    assert np.abs(on_table[:, 2] - TABLE_HEIGHT).max() < (1e-3 if world.egl else 2e-5)
    assert np.array_equal(image.segmentation.reshape(-1)[index], bodies)


def test_intrinsics_and_look_at() -> None:
    k = Intrinsics()
    np.testing.assert_array_equal(k.matrix, [[450, 0, 320], [0, 450, 240], [0, 0, 1]])
    eye, target = np.array([0.5, 0.2, 0.4]), np.array([0.15, 0.15, 0.1])
    t = look_at(eye, target)
    r = t[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(t[:3, 3], eye)
    np.testing.assert_allclose(r[:, 2], (target - eye) / np.linalg.norm(target - eye))
    assert abs(r[2, 0]) < 1e-12  # x (right) is horizontal
    assert r[2, 1] < 0  # y points down in the image
    cam = Camera(k, t)
    uv, depth = cam.project(target[None])
    np.testing.assert_allclose(uv[0], [k.cx, k.cy], atol=1e-9)
    assert depth[0] == pytest.approx(np.linalg.norm(target - eye))
    with pytest.raises(ValueError):
        look_at((0, 0, 1), (0, 0, 0))
    with pytest.raises(ValueError):
        look_at((0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError):
        Camera(k, np.eye(3))


def test_gl_matrices_match_the_pinhole_model() -> None:
    k = Intrinsics(width=640, height=480, fx=460.0, fy=440.0, cx=310.0, cy=250.0)
    cam = Camera(k, look_at((0.5, 0.1, 0.4), (0.15, 0.15, 0.1)), near=0.01, far=2.0)
    rng = np.random.default_rng(0)
    points = rng.uniform([0.0, 0.0, 0.05], [0.3, 0.3, 0.3], size=(50, 3))
    uv, depth = cam.project(points)
    clip = np.c_[points, np.ones(50)] @ (cam.projection_gl() @ cam.view_gl()).T
    ndc = clip[:, :3] / clip[:, 3:]
    # continuous GL image coordinates with pixel centres at integers, row 0 on top
    np.testing.assert_allclose((ndc[:, 0] + 1) / 2 * k.width - 0.5, uv[:, 0], atol=1e-9)
    np.testing.assert_allclose((1 - ndc[:, 1]) / 2 * k.height - 0.5, uv[:, 1], atol=1e-9)
    z_buffer = (ndc[:, 2] + 1) / 2
    n, f = cam.near, cam.far
    np.testing.assert_allclose(f * n / (f - (f - n) * z_buffer), depth, rtol=1e-9)


def test_multi_view_tilt_and_coverage() -> None:
    cams = multi_view()
    assert len(cams) == 3
    for cam, position in zip(cams, MULTI_VIEW_POSITIONS):
        np.testing.assert_allclose(cam.position, position)
        axis = cam.t_world_camera[:3, 2]
        tilt = np.degrees(np.arccos(-axis[2]))
        assert tilt == pytest.approx(72.0, abs=0.01)
        assert cam.t_world_camera[2, 1] < 0  # image up is world up
        k = cam.intrinsics
        assert k.fx == k.fy == 450.0
        for p in [(0.15, 0.15, 0.15), (0.15, 0.15, TABLE_HEIGHT)]:
            uv, depth = cam.project(np.array([p]))
            assert depth[0] > 0.2
            assert 0 <= uv[0, 0] < k.width and 0 <= uv[0, 1] < k.height, (position, p, uv)


@pytest.mark.parametrize(
    "kind, r_range, theta_range, height, fx",
    [
        ("orbitgrasp", (0.45, 0.6), (np.pi / 4, np.pi / 2.4), 0.15, 450.0),
        ("edgegrasp", (0.6, 0.75), (np.pi / 4, np.pi / 3), 0.25, 540.0),
    ],
)
def test_random_view_ranges(kind, r_range, theta_range, height, fx) -> None:
    rng = np.random.default_rng(0)
    target = np.array([0.15, 0.15, height])
    rs, thetas, phis = [], [], []
    for _ in range(300):
        cam = random_view(rng, kind=kind)
        assert cam.intrinsics.fx == cam.intrinsics.fy == fx
        assert (cam.intrinsics.width, cam.intrinsics.height) == (640, 480)
        assert (cam.near, cam.far) == (0.01, 2.0)
        offset = cam.position - target
        r = np.linalg.norm(offset)
        rs.append(r)
        thetas.append(np.arccos(offset[2] / r))
        phis.append(np.arctan2(offset[1], offset[0]))
        uv, _ = cam.project(target[None])
        np.testing.assert_allclose(uv[0], [320.0, 240.0], atol=1e-6)
    for values, (lo, hi) in [(rs, r_range), (thetas, theta_range), (phis, (0.0, np.pi))]:
        v = np.array(values)
        assert v.min() >= lo - 1e-9 and v.max() <= hi + 1e-9
        span = hi - lo  # the whole range is used
        assert v.min() < lo + 0.1 * span and v.max() > hi - 0.1 * span
    with pytest.raises(ValueError):
        random_view(rng, kind="vgn")
    a = random_view(np.random.default_rng(5))
    b = random_view(np.random.default_rng(5))
    np.testing.assert_array_equal(a.t_world_camera, b.t_world_camera)


def test_observation_noise(box_world) -> None:
    world, _, _ = box_world
    cams = [Camera(Intrinsics(), t) for t in CAMERAS.values()]
    clean = observe(world, cams, noise_std=0.0)
    noisy = observe(world, cams, noise_std=0.0005, rng=np.random.default_rng(3))
    assert clean.points.dtype == np.float32 and clean.points.shape == noisy.points.shape
    delta = noisy.points.astype(np.float64) - clean.points
    assert delta.std(axis=0) == pytest.approx([0.0005] * 3, rel=0.02)
    assert np.abs(delta.mean(axis=0)).max() < 2e-5
    np.testing.assert_array_equal(clean.bodies, noisy.bodies)
    assert clean.camera_positions.shape == (3, 3)
    np.testing.assert_allclose(clean.camera_positions, [c.position for c in cams])
    counts = np.bincount(clean.view_index, minlength=3)
    assert (counts > 0).all() and counts.sum() == len(clean.points)
    np.testing.assert_allclose(
        clean.point_camera_positions, clean.camera_positions[clean.view_index]
    )
    with pytest.raises(ValueError, match="rng"):
        observe(world, cams, noise_std=0.001)
    single = observe(world, cams[0], noise_std=0.0)
    assert len(single.cameras) == 1 and len(single.points) == counts[0]


def test_nothing_in_view_or_beyond_far(box_world) -> None:
    world, _, _ = box_world
    sky = Camera(Intrinsics(width=64, height=48), look_at((0.15, 0.15, 0.5), (0.15, 0.16, 2.0)))
    image = render(world, sky)
    assert (image.depth == 0).all() and (image.segmentation == -1).all()
    short = Camera(
        Intrinsics(width=64, height=48), look_at((0.15, 0.15, 0.6), (0.15, 0.16, 0.0)), far=0.3
    )
    image = render(world, short)
    assert (image.depth == 0).all() and (image.segmentation == -1).all()
    assert len(depth_to_points(image)[0]) == 0
    assert observe(world, short, noise_std=0.0).points.shape == (0, 3)


def test_segmentation_ids_match_scene_bodies(tmp_path: Path) -> None:
    with World() as world:
        scene = Scene(world, cache_dir=tmp_path)
        objects = ObjectSet.builtin("pile", "test", count=12, cache_dir=tmp_path)
        scene.generate("pile", objects, 5, np.random.default_rng(4))
        obs = observe(world, multi_view(), noise_std=0.0)
        bodies = set(scene.object_bodies())
        seen = set(np.unique(obs.bodies).tolist())
        assert seen <= bodies | {scene.table}
        assert bodies <= seen  # three views see every object
        for b in bodies:  # each object's points lie in its bounding box
            lo, hi = world.aabb(b)
            p = obs.points[obs.bodies == b]
            assert ((p >= lo - 2e-3) & (p <= hi + 2e-3)).all()


@pytest.mark.parametrize("egl", [True, False], ids=["egl", "tiny"])
@pytest.mark.parametrize("first", ["removed", "present"])
def test_a_reloaded_mesh_is_drawn_at_its_own_scale(tmp_path: Path, egl: bool, first: str) -> None:
    """The EGL renderer keeps the first visual mesh of a file for later bodies of any
    scale; the world must draw each body at its own (as physics simulates it)."""
    urdf = ObjectSet.builtin("packed", "train", count=1, cache_dir=tmp_path).models[0].urdf
    camera = Camera(Intrinsics(), look_at((0.45, 0.15, 0.45), (0.18, 0.18, 0.05)))

    def drawn_extent(world: World, body: int) -> np.ndarray:
        obs = observe(world, [camera], noise_std=0.0)
        p = obs.points[obs.bodies == body]
        assert len(p) > 100
        return p.max(axis=0) - p.min(axis=0)

    extents = {}
    for case in ("alone", first):
        with World(egl=egl) as world:
            scene = Scene(world, cache_dir=tmp_path)
            scene.setup_table()
            if case != "alone":
                other = scene.add_object(urdf, pose((0.06, 0.30, 0.10)), 0.6)
                if case == "removed":
                    scene.remove_object(other)
            body = scene.add_object(urdf, pose((0.18, 0.18, 0.10)), 0.9)
            extents[case] = drawn_extent(world, body)
            world.reset()  # after a reset the first load of a file is drawn as loaded
            scene = Scene(world, cache_dir=tmp_path)
            scene.setup_table()
            again = scene.add_object(urdf, pose((0.18, 0.18, 0.10)), 0.9)
            np.testing.assert_allclose(drawn_extent(world, again), extents["alone"], atol=1e-3)
    np.testing.assert_allclose(extents[first], extents["alone"], atol=1e-3)
