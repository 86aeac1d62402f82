"""FPS, kNN and radius graphs against brute-force numpy; segments, determinism, invariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import orbitgrasp.model.cloud._search as nbmod
from orbitgrasp.model.cloud import (
    farthest_point_sampling,
    knn,
    offsets_to_batch,
    radius_neighbors,
    segment_offsets,
)
from orbitgrasp.model.errors import InvalidInputError, NotEnoughPointsError
from orbitgrasp.model.so3 import random_rotations

SIZES = [37, 1, 0, 120, 64]  # ragged, with a one-point and an empty segment


def make_batch(sizes):
    return torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))


def cloud(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.2).to(dtype)


def segments(batch):
    off = segment_offsets(batch).tolist()
    return [(off[s], off[s + 1]) for s in range(len(off) - 1)]


# ------------------------------------------------------------------ segments


def test_offsets_roundtrip_and_checks():
    b = make_batch(SIZES)
    off = segment_offsets(b)
    assert off.tolist() == [0, 37, 38, 38, 158, 222]
    assert torch.equal(offsets_to_batch(off), b)
    assert segment_offsets(b, num_segments=7).tolist()[-2:] == [222, 222]
    with pytest.raises(InvalidInputError):
        segment_offsets(torch.tensor([0, 2, 1]))
    with pytest.raises(InvalidInputError):
        segment_offsets(b, num_segments=2)
    with pytest.raises(InvalidInputError):
        offsets_to_batch(torch.tensor([0, 3, 2]))


# ------------------------------------------------------------------ FPS


def fps_reference(p: np.ndarray, m: int) -> list[int]:
    start = int(np.argmax(np.linalg.norm(p - p.mean(0), axis=1)))
    chosen, d = [start], np.linalg.norm(p - p[start], axis=1)
    for _ in range(m - 1):
        d[chosen] = -1
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(p - p[nxt], axis=1))
    return chosen


def test_fps_matches_brute_force_per_segment():
    sizes = [37, 5, 120, 64]
    b = make_batch(sizes)
    p = cloud(sum(sizes))
    idx = farthest_point_sampling(p, 5, batch=b)
    want = []
    for lo, hi in segments(b):
        want += [lo + i for i in fps_reference(p[lo:hi].numpy(), 5)]
    assert idx.tolist() == want


def test_fps_ratio_counts_and_segments():
    b = make_batch(SIZES)
    p = cloud(len(b), seed=1)
    idx = farthest_point_sampling(p, ratio=0.3, batch=b)
    counts = torch.bincount(b[idx], minlength=len(SIZES)).tolist()
    assert counts == [int(np.ceil(0.3 * s)) for s in SIZES]
    assert torch.all(b[idx][1:] >= b[idx][:-1])  # grouped by segment
    assert len(set(idx.tolist())) == len(idx)
    full = farthest_point_sampling(p[:37], ratio=1.0)
    assert sorted(full.tolist()) == list(range(37))


def test_fps_duplicates_never_repeat():
    p = torch.zeros(10, 3)
    assert sorted(farthest_point_sampling(p, 10).tolist()) == list(range(10))


def test_fps_invariant_to_permutation_rotation_translation():
    p = cloud(500, seed=2)
    ref = set(farthest_point_sampling(p, 50).tolist())
    perm = torch.randperm(500, generator=torch.Generator().manual_seed(0))
    got = perm[farthest_point_sampling(p[perm], 50)]
    assert set(got.tolist()) == ref
    rot = random_rotations(1, generator=torch.Generator().manual_seed(1))[0]
    moved = p @ rot.T + torch.tensor([0.3, -1.0, 2.0], dtype=p.dtype)
    assert set(farthest_point_sampling(moved, 50).tolist()) == ref
    assert torch.equal(farthest_point_sampling(p, 50), farthest_point_sampling(p, 50))


def test_fps_errors():
    p = cloud(10)
    with pytest.raises(NotEnoughPointsError) as e:
        farthest_point_sampling(p, 11)
    assert (e.value.needed, e.value.got) == (11, 10)
    with pytest.raises(InvalidInputError):
        farthest_point_sampling(p, 3, ratio=0.5)
    with pytest.raises(InvalidInputError):
        farthest_point_sampling(p, ratio=0.0)
    with pytest.raises(InvalidInputError):
        farthest_point_sampling(p[:, :2], 3)
    with pytest.raises(InvalidInputError):
        farthest_point_sampling(p, 3, batch=torch.tensor([1, 0] * 5))


# ------------------------------------------------------------------ kNN


def brute_knn(q, p, bq, bp, k):
    d = np.linalg.norm(q[:, None] - p[None], axis=-1)
    d[bq[:, None] != bp[None]] = np.inf
    order = np.lexsort((np.broadcast_to(np.arange(len(p)), d.shape), d), axis=1)[:, :k]
    dist = np.take_along_axis(d, order, 1)
    return np.where(np.isfinite(dist), order, -1), dist


@pytest.mark.parametrize("block", [nbmod.BLOCK_ENTRIES, 50])
def test_knn_matches_brute_force_with_segments(block, monkeypatch):
    monkeypatch.setattr(nbmod, "BLOCK_ENTRIES", block)  # 50: forces many small blocks
    bp = make_batch(SIZES)
    bq = make_batch([10, 3, 4, 20, 0])
    p, q = cloud(len(bp), seed=3), cloud(len(bq), seed=4)
    idx, dist = knn(q, p, 8, bq, bp)
    want_i, want_d = brute_knn(q.numpy(), p.numpy(), bq.numpy(), bp.numpy(), 8)
    assert idx.shape == dist.shape == (37, 8)
    np.testing.assert_array_equal(idx.numpy(), want_i)
    np.testing.assert_allclose(dist.numpy(), want_d, rtol=1e-12, atol=1e-14)
    # Segment of one point (query segment 1) and empty point segment (2): padding.
    assert (idx[10:13, 1:] == -1).all() and torch.isinf(dist[10:13, 1:]).all()
    assert (idx[13:17] == -1).all() and torch.isinf(dist[13:17]).all()


def test_knn_self_first_and_invariance():
    p = cloud(300, seed=5)
    idx, dist = knn(p, p, 6)
    assert torch.equal(idx[:, 0], torch.arange(300)) and (dist[:, 0] == 0).all()
    rot = random_rotations(1, generator=torch.Generator().manual_seed(2))[0]
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(3))
    moved = (p @ rot.T + 0.5)[perm]
    idx2, dist2 = knn(moved, moved, 6)
    back = perm[idx2]  # point ids of the moved cloud's neighbours, rows in moved order
    inv = torch.argsort(perm)
    assert [set(r) for r in back[inv].tolist()] == [set(r) for r in idx.tolist()]
    torch.testing.assert_close(dist2[inv], dist)


def test_knn_float32_and_errors():
    p = cloud(200, seed=6, dtype=torch.float32)
    _, dist = knn(p, p, 4)
    assert dist.dtype == torch.float32
    _, want_d = brute_knn(p.double().numpy(), p.double().numpy(), np.zeros(200), np.zeros(200), 4)
    np.testing.assert_allclose(dist.numpy(), want_d, atol=1e-6)
    with pytest.raises(InvalidInputError):
        knn(p, p, 0)
    with pytest.raises(InvalidInputError):
        knn(p, p.double(), 3)
    with pytest.raises(InvalidInputError):
        knn(p, p, 3, batch_points=torch.zeros(199, dtype=torch.long))


# ------------------------------------------------------------------ radius


def brute_radius(q, p, bq, bp, r, max_n, loop=True):
    d = np.linalg.norm(q[:, None] - p[None], axis=-1)
    ok = (d <= r) & (bq[:, None] == bp[None])
    if not loop:
        np.fill_diagonal(ok, False)
    src, dst = [], []
    for j in range(len(q)):
        cand = np.flatnonzero(ok[j])
        cand = cand[np.lexsort((cand, d[j, cand]))][:max_n]
        src += cand.tolist()
        dst += [j] * len(cand)
    return src, dst


@pytest.mark.parametrize("block", [nbmod.BLOCK_ENTRIES, 70])
@pytest.mark.parametrize("max_n", [1000, 5])
def test_radius_matches_brute_force(block, max_n, monkeypatch):
    monkeypatch.setattr(nbmod, "BLOCK_ENTRIES", block)
    bp = make_batch(SIZES)
    bq = make_batch([10, 3, 4, 20, 9])
    p, q = cloud(len(bp), seed=7), cloud(len(bq), seed=8)
    src, dst = radius_neighbors(q, p, 0.06, max_n, bq, bp)
    ws, wd = brute_radius(q.numpy(), p.numpy(), bq.numpy(), bp.numpy(), 0.06, max_n)
    assert src.tolist() == ws and dst.tolist() == wd
    assert len(ws) > 50


def test_radius_loop_and_limits():
    p = cloud(400, seed=9)
    b = np.zeros(400)
    src, dst = radius_neighbors(p, p, 0.05, 1000, loop=False)
    ws, wd = brute_radius(p.numpy(), p.numpy(), b, b, 0.05, 1000, loop=False)
    assert src.tolist() == ws and dst.tolist() == wd
    assert not (src == dst).any()
    src, dst = radius_neighbors(p, p, 0.05, 3)
    assert torch.bincount(dst, minlength=400).max() <= 3
    first = torch.ones_like(dst, dtype=torch.bool)
    first[1:] = dst[1:] != dst[:-1]
    assert torch.equal(src[first], dst[first])  # nearest first: each query's own point
    s0, d0 = radius_neighbors(p, p, 0.0, 10)
    assert torch.equal(s0, torch.arange(400)) and torch.equal(d0, torch.arange(400))
    with pytest.raises(InvalidInputError):
        radius_neighbors(p[:10], p, 0.05, 10, loop=False)
    with pytest.raises(InvalidInputError):
        radius_neighbors(p, p, -1.0, 10)
    with pytest.raises(InvalidInputError):
        radius_neighbors(p, p, 0.1, 0)


def test_radius_invariant_and_deterministic():
    p = cloud(300, seed=10)
    edges = set(zip(*[t.tolist() for t in radius_neighbors(p, p, 0.04, 1000)], strict=True))
    rot = random_rotations(1, generator=torch.Generator().manual_seed(4))[0]
    perm = torch.randperm(300, generator=torch.Generator().manual_seed(5))
    moved = (p @ rot.T - 0.7)[perm]
    s, d = radius_neighbors(moved, moved, 0.04, 1000)
    assert set(zip(perm[s].tolist(), perm[d].tolist(), strict=True)) == edges
    a = radius_neighbors(p, p, 0.04, 7)
    b = radius_neighbors(p, p, 0.04, 7)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_blocks_bound_memory_for_a_20k_scene():
    qo, po = [0, 20000], [0, 20000]
    blocks = nbmod._plan_blocks(qo, po, nbmod.BLOCK_ENTRIES)
    assert all((q1 - q0) * (p1 - p0) <= nbmod.BLOCK_ENTRIES for q0, q1, p0, p1 in blocks)
    assert sum(q1 - q0 for q0, q1, _, _ in blocks) == 20000
    off = [0, 30, 30, 900, 2000, 20000]
    blocks = nbmod._plan_blocks(off, off, 1 << 20)
    covered = [q for q0, q1, _, _ in blocks for q in range(q0, q1)]
    assert covered == list(range(20000))
    assert all((q1 - q0) * (p1 - p0) <= 1 << 20 for q0, q1, p0, p1 in blocks)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_gpu_matches_cpu():
    b = make_batch(SIZES)
    p = cloud(len(b), seed=11, dtype=torch.float32)
    pc, bc = p.cuda(), b.cuda()
    assert torch.equal(
        farthest_point_sampling(pc, ratio=0.3, batch=bc).cpu(),
        farthest_point_sampling(p, ratio=0.3, batch=b),
    )
    assert torch.equal(knn(pc, pc, 5, bc, bc)[0].cpu(), knn(p, p, 5, b, b)[0])
    for x, y in zip(
        radius_neighbors(pc, pc, 0.05, 16, bc, bc),
        radius_neighbors(p, p, 0.05, 16, b, b),
        strict=True,
    ):
        assert torch.equal(x.cpu(), y)
