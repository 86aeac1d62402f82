"""build_neighbourhoods: windows, inner subset of context, index maps, modes and errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from orbitgrasp.model.cloud import NeighbourhoodConfig, build_neighbourhoods
from orbitgrasp.model.cloud._neighbourhoods import _JUMPED, _OK, _SHORT, _context_window
from orbitgrasp.model.errors import (
    InvalidInputError,
    NonFiniteError,
    NotEnoughPointsError,
    ZeroNormalError,
)

TABLE = 0.05


def scene(seed=0, n_table=3000, n_obj=1500):
    """A 5.5 mm-ish table plus a few blobs of object points; float64 numpy."""
    rng = np.random.default_rng(seed)
    table = np.column_stack([rng.random((n_table, 2)) * 0.3, np.full(n_table, TABLE)])
    centres = np.array([[0.08, 0.1, 0.09], [0.2, 0.2, 0.08], [0.15, 0.06, 0.1], [0.1, 0.22, 0.075]])
    obj = centres[rng.integers(0, 4, n_obj)] + rng.normal(0, 0.02, (n_obj, 3))
    obj[:, 2] = np.maximum(obj[:, 2], TABLE + 0.002)
    pts = np.concatenate([table, obj])
    nrm = rng.normal(size=pts.shape)
    return pts, nrm


def test_reference_config_and_validation():
    c = NeighbourhoodConfig()
    assert (c.num_centers, c.inner_radius, c.max_inner) == (10, 0.05, 900)
    assert (c.context_min, c.context_max, c.context_step) == (700, 800, 0.005)
    assert (c.min_center_height, c.fewer_centers) == (0.005, True)  # ours, README "Near the table"
    assert (
        NeighbourhoodConfig.multi_view().context_min,
        NeighbourhoodConfig.multi_view().context_max,
    ) == (800, 900)
    with pytest.raises(InvalidInputError):
        NeighbourhoodConfig(context_min=900, context_max=800)
    with pytest.raises(InvalidInputError):
        NeighbourhoodConfig(context_step=0.0)


def test_windows_subset_and_index_maps():
    pts, nrm = scene()
    nb = build_neighbourhoods(pts, nrm, table_height=TABLE)
    cfg = NeighbourhoodConfig()
    k = nb.num_neighbourhoods
    assert k == 10 and nb.points.dtype == torch.float32 and nb.stats.short == nb.stats.enlarged == 0
    sizes = nb.offsets.diff()
    assert torch.equal(torch.bincount(nb.batch, minlength=k), sizes)
    assert ((sizes >= 700) & (sizes <= 800)).all()
    scene_t = torch.from_numpy(pts.astype(np.float32))
    # Index map back to the scene is exact; the centring is undone by to_world.
    world = scene_t[nb.scene_index]
    torch.testing.assert_close(nb.world_points(), world, atol=1e-6, rtol=0)
    unit = torch.from_numpy((nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32))
    torch.testing.assert_close(nb.normals, unit[nb.scene_index])
    for i in range(k):
        lo, hi = nb.offsets[i].item(), nb.offsets[i + 1].item()
        rows = nb.scene_index[lo:hi]
        assert len(set(rows.tolist())) == hi - lo
        torch.testing.assert_close(nb.points[lo:hi].mean(0), torch.zeros(3), atol=1e-6, rtol=0)
        d_all = (scene_t - nb.centers[i]).norm(dim=1)
        d = d_all[rows]
        # Context = a sphere about the centre: nothing outside it is closer than its farthest point.
        outside = torch.ones(len(pts), dtype=torch.bool)
        outside[rows] = False
        assert d.max() <= d_all[outside].min()
        # Inner = every point within the inner radius (fewer than max_inner here), and a subset.
        inner = nb.inner[lo:hi]
        assert set(rows[inner].tolist()) == set(
            torch.nonzero(d_all <= cfg.inner_radius).squeeze(1).tolist()
        )
        assert inner[: inner.sum()].all()  # inner points first (nearest first order)
        assert (d[1:] >= d[:-1]).all()
    # Centres: FPS among points above the table.
    assert (nb.centers[:, 2] > TABLE + cfg.min_center_height).all()
    torch.testing.assert_close(nb.centers, scene_t[nb.center_index])


def test_deterministic_and_invariant_to_z_rotation_and_translation():
    pts, nrm = scene(seed=1)
    a = build_neighbourhoods(torch.from_numpy(pts), torch.from_numpy(nrm), table_height=TABLE)
    b = build_neighbourhoods(torch.from_numpy(pts), torch.from_numpy(nrm), table_height=TABLE)
    assert torch.equal(a.scene_index, b.scene_index) and a.points.dtype == torch.float64
    c, s = math.cos(1.1), math.sin(1.1)
    rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    shift = torch.tensor([0.4, -0.2, 0.3], dtype=torch.float64)
    perm = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))
    moved = (torch.from_numpy(pts) @ rz.T + shift)[perm]
    m = build_neighbourhoods(moved, torch.from_numpy(nrm)[perm] @ rz.T, table_height=TABLE + 0.3)

    def sets(nb, ids):
        return {
            frozenset(ids[nb.scene_index[nb.batch == i]].tolist())
            for i in range(nb.num_neighbourhoods)
        }

    assert sets(a, torch.arange(len(pts))) == sets(m, perm)
    # Local coordinates rotate with the scene (translation removed by the centring).
    order = {frozenset(a.scene_index[a.batch == i].tolist()): i for i in range(10)}
    for j in range(10):
        rows = perm[m.scene_index[m.batch == j]]
        i = order[frozenset(rows.tolist())]
        la = a.points[a.batch == i]
        key = torch.argsort(a.scene_index[a.batch == i])
        keym = torch.argsort(rows)
        torch.testing.assert_close(m.points[m.batch == j][keym], la[key] @ rz.T)


def test_given_center_object_centric():
    pts, nrm = scene(seed=2)
    nb = build_neighbourhoods(pts, nrm, table_height=TABLE, centers=[[0.15, 0.15, 0.2]])
    assert nb.num_neighbourhoods == 1 and nb.center_index.tolist() == [-1]
    assert 700 <= nb.points.shape[0] <= 800 or nb.stats.jumped == 1


def test_short_cloud_takes_everything():
    pts, nrm = scene(seed=3, n_table=300, n_obj=200)
    nb = build_neighbourhoods(
        pts, nrm, table_height=TABLE, config=NeighbourhoodConfig(num_centers=3)
    )
    assert nb.stats.short == 3 and nb.offsets.diff().tolist() == [500, 500, 500]


def test_jump_over_the_window_takes_context_max():
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(1000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = np.r_[np.full(600, 0.01), np.full(400, 0.1025)]  # 600 up to r = 0.1, all 1000 at 0.105
    pts = np.array([0.5, 0.5, 0.5]) + dirs * radii[:, None]
    nb = build_neighbourhoods(pts, dirs, table_height=0.0, centers=[[0.5, 0.5, 0.5]])
    assert nb.stats.jumped == 1 and nb.points.shape[0] == 800 and nb.inner.sum() == 600


def test_inner_larger_than_window_enlarges_context():
    rng = np.random.default_rng(5)
    pts = rng.normal(0, 0.004, (2000, 3)) + 0.5  # ~2000 points within 2 cm
    nrm = rng.normal(size=(2000, 3))
    nb = build_neighbourhoods(pts, nrm, table_height=0.0, centers=[[0.5, 0.5, 0.5]])
    assert nb.inner.sum() == 900 and nb.points.shape[0] == 900 and nb.stats.enlarged == 1
    assert nb.inner.all()


def _window_by_iteration(sd, r0, step, lo, hi):
    """The reference loop: step the radius until the count is in the window."""

    def count(r):
        return int(np.searchsorted(sd, r, side="right"))

    c = count(r0)
    if lo <= c <= hi:
        return c, _OK
    if c < lo and len(sd) < lo:
        return len(sd), _SHORT
    direction = 1 if c < lo else -1
    j = 1
    while True:
        c = count(r0 + direction * j * step)
        if (direction == 1 and c >= lo) or (direction == -1 and c <= hi):
            return (c, _OK) if lo <= c <= hi else (hi, _JUMPED)
        j += 1


def test_window_search_equals_the_stepping_loop():
    rng = np.random.default_rng(6)
    for _ in range(300):
        n = int(rng.integers(50, 3000))
        sd = np.sort(rng.random(n) ** rng.uniform(0.3, 3) * rng.uniform(0.02, 0.5))
        lo = int(rng.integers(10, 900))
        hi = lo + int(rng.integers(0, 200))
        c, _, status = _context_window(sd, 0.05, 0.005, lo, hi)
        assert (c, status) == _window_by_iteration(sd, 0.05, 0.005, lo, hi)


def test_errors():
    pts, nrm = scene(seed=7, n_obj=5)
    exactly_k = NeighbourhoodConfig(min_center_height=0.01, fewer_centers=False)
    with pytest.raises(NotEnoughPointsError) as e:
        build_neighbourhoods(pts, nrm, table_height=TABLE, config=exactly_k)
    eligible = int((pts[:, 2] > TABLE + 0.01).sum())
    assert (
        eligible < 10
        and (e.value.needed, e.value.got) == (10, eligible)
        and e.value.field == "points"
    )
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteError):
        build_neighbourhoods(bad, nrm, table_height=TABLE)
    with pytest.raises(NonFiniteError):
        build_neighbourhoods(torch.from_numpy(bad), torch.from_numpy(nrm), table_height=TABLE)
    zero = nrm.copy()
    zero[0] = 0
    with pytest.raises(ZeroNormalError):
        build_neighbourhoods(pts, zero, table_height=TABLE)
    with pytest.raises(InvalidInputError):
        build_neighbourhoods(pts, nrm[:-1], table_height=TABLE)
    with pytest.raises(InvalidInputError):
        build_neighbourhoods(pts, nrm, table_height=float("nan"))
    with pytest.raises(InvalidInputError):
        build_neighbourhoods(pts, nrm, table_height=TABLE, centers=np.zeros((2, 2)))
    with pytest.raises(NonFiniteError):
        build_neighbourhoods(pts, nrm, table_height=TABLE, centers=[[0, np.inf, 0]])


def test_fewer_centers_centres_on_every_eligible_point():
    pts, nrm = scene(seed=7, n_obj=5)
    eligible = int((pts[:, 2] > TABLE + 0.01).sum())
    assert 0 < eligible < 10
    hoods = build_neighbourhoods(pts, nrm, table_height=TABLE, config=NeighbourhoodConfig(min_center_height=0.01))
    assert hoods.num_neighbourhoods == eligible
    assert bool((hoods.centers[:, 2] > TABLE + 0.01).all())
    # a lower centre height makes more points eligible, and with none the error stays
    lower = build_neighbourhoods(pts, nrm, table_height=TABLE,
                                 config=NeighbourhoodConfig(min_center_height=-1.0, fewer_centers=True))
    assert lower.num_neighbourhoods == 10
    with pytest.raises(NotEnoughPointsError):
        build_neighbourhoods(pts, nrm, table_height=TABLE,
                             config=NeighbourhoodConfig(min_center_height=5.0, fewer_centers=True))
