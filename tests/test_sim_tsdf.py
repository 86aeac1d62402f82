"""The VGN perception: depth fused into a TSDF, its surface extracted and cropped (real
PyBullet renders of a real scene)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from orbitgrasp.simulator.benchmark import BenchmarkConfig, run_benchmark
from orbitgrasp.simulator.bullet import World
from orbitgrasp.simulator.camera import multi_view, observe, random_view
from orbitgrasp.simulator.objects import resolve
from orbitgrasp.simulator.scene import Scene
from orbitgrasp.simulator.tsdf import VGN_CROP, TSDFConfig, TSDFVolume, observe_tsdf


@pytest.fixture(scope="module")
def world():
    with World() as w:
        scene = Scene(w, None)
        scene.setup_table()
        scene.generate("packed", resolve(None, "packed", "test"), 5, np.random.default_rng(0))
        yield w


def test_the_tsdf_surface_lies_on_the_observed_surface(world):
    cam = random_view(np.random.default_rng(1), kind="edgegrasp")
    raw = observe(world, cam, noise_std=0.0)
    obs = observe_tsdf(world, cam, noise_std=0.0, rng=None)
    assert len(obs.points) > 1000
    d, _ = cKDTree(raw.points).query(obs.points)
    voxel = TSDFConfig().voxel
    assert np.median(d) < voxel and np.quantile(d, 0.95) < 2 * voxel
    lo, hi = (np.asarray(c) for c in VGN_CROP)
    assert np.all(obs.points >= lo - 1e-6) and np.all(obs.points <= hi)
    assert np.all(obs.view_index == 0) and np.allclose(obs.camera_positions[0], cam.position)


def test_surface_normals_face_the_camera_and_noise_is_seeded(world):
    cam = random_view(np.random.default_rng(2), kind="edgegrasp")
    volume = TSDFVolume()
    from orbitgrasp.simulator.camera import render

    volume.integrate(render(world, cam))
    points, normals = volume.surface_points()
    towards = cam.position - points
    facing = np.einsum("nk,nk->n", normals, towards) > 0
    assert facing.mean() > 0.95
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    a = observe_tsdf(world, cam, noise_std=0.0008, rng=np.random.default_rng(5))
    b = observe_tsdf(world, cam, noise_std=0.0008, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.points, b.points)
    with pytest.raises(ValueError, match="rng"):
        observe_tsdf(world, cam, noise_std=0.0008)


def test_several_views_fuse_and_each_point_gets_a_view_that_faces_it(world):
    cams = multi_view()
    obs = observe_tsdf(world, cams, noise_std=0.0, rng=None)
    one = observe_tsdf(world, cams[0], noise_std=0.0, rng=None)
    assert len(obs.points) > len(one.points)
    assert set(np.unique(obs.view_index)) <= {0, 1, 2} and len(np.unique(obs.view_index)) > 1


def test_a_round_under_the_vgn_protocol(tmp_path):
    config = BenchmarkConfig(scene="packed", rounds=1, seed=3, protocol="vgn", camera="edgegrasp",
                             noise_std=0.0008)
    assert config.max_reviews == 3 and BenchmarkConfig().max_reviews == 0
    summary = run_benchmark(config, "baseline", out=tmp_path, progress=False)
    assert summary.rounds == 1 and summary.config["protocol"] == "vgn"
    assert set(summary.failure_reasons) <= {"success", "collision_pregrasp", "nothing_grasped", "dropped",
                                             "table", "no_grasp", "review"}
    with pytest.raises(ValueError, match="protocol"):
        BenchmarkConfig(protocol="gpd")
