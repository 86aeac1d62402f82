"""Batched neighbour search in plain torch: FPS, kNN, radius graphs (CPU and GPU).

Ragged batches. Several independent clouds (segments) are concatenated along the
first axis and described by a sorted segment-id vector ``batch`` ``(N,)`` int64 with
values in ``0..S-1`` (``None`` means one segment). Segment ``s`` occupies rows
``offsets[s]:offsets[s + 1]`` (:func:`segment_offsets`). Queries and points are
matched segment by segment: a query of segment ``s`` only sees points of segment ``s``.

Distances are Euclidean, computed directly from coordinate differences
(``torch.cdist`` without the matrix-product shortcut), so they are accurate to the
dtype's rounding also for points far from the origin. Memory is bounded: the pairwise
distance matrix is built in blocks of at most :data:`BLOCK_ENTRIES` entries (see
:func:`_plan_blocks`), so a 20k-point scene never needs a 20k x 20k matrix.

Determinism: for a given input and device the outputs are fixed. Selected
neighbours are ordered nearest first, exact distance ties by ascending index.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..errors import InvalidInputError, NotEnoughPointsError

__all__ = [
    "BLOCK_ENTRIES",
    "farthest_point_sampling",
    "knn",
    "offsets_to_batch",
    "radius_neighbors",
    "segment_offsets",
]

#: Upper bound on the entries of one block of the pairwise distance matrix (16 MiB in float32).
BLOCK_ENTRIES = 1 << 22


# --------------------------------------------------------------------------- segments


def _check_coords(x: Tensor, field: str) -> None:
    if not isinstance(x, Tensor):
        raise InvalidInputError(
            f"{field} must be a torch.Tensor, got {type(x).__name__}", field=field
        )
    if x.ndim != 2 or x.shape[1] != 3:
        raise InvalidInputError(
            f"{field} must have shape (N, 3), got {tuple(x.shape)}", field=field
        )
    if not x.is_floating_point():
        raise InvalidInputError(f"{field} must be a floating tensor, got {x.dtype}", field=field)


def _check_batch(batch: Tensor | None, n: int, device: torch.device, field: str) -> Tensor:
    """``batch`` validated (int64, shape (n,), sorted, >= 0); zeros when ``None``."""
    if batch is None:
        return torch.zeros(n, dtype=torch.long, device=device)
    if not isinstance(batch, Tensor) or batch.dtype != torch.long or batch.shape != (n,):
        shape = tuple(batch.shape) if isinstance(batch, Tensor) else type(batch).__name__
        raise InvalidInputError(
            f"{field} must be an int64 tensor of shape ({n},), got {shape}", field=field
        )
    if batch.device != device:
        raise InvalidInputError(
            f"{field} is on {batch.device}, the points on {device}", field=field
        )
    if n and (bool((batch[1:] < batch[:-1]).any()) or int(batch[0]) < 0):
        raise InvalidInputError(f"{field} must be sorted and non-negative", field=field)
    return batch


def segment_offsets(batch: Tensor, num_segments: int | None = None) -> Tensor:
    """Start offsets of the segments of a sorted segment-id vector.

    ``(N,) int64 -> (S + 1,) int64`` with ``offsets[0] = 0``, ``offsets[S] = N`` and
    segment ``s`` at rows ``offsets[s]:offsets[s + 1]`` (empty segments allowed).
    ``S = num_segments`` or ``batch.max() + 1`` (0 for an empty ``batch``).
    Inverse: :func:`offsets_to_batch`.
    """
    if not isinstance(batch, Tensor) or batch.ndim != 1:
        raise InvalidInputError("batch must be a 1D int64 tensor", field="batch")
    batch = _check_batch(batch, batch.shape[0], batch.device, "batch")
    n_max = int(batch[-1]) + 1 if batch.numel() else 0
    if num_segments is None:
        num_segments = n_max
    elif num_segments < n_max:
        raise InvalidInputError(
            f"num_segments={num_segments} but batch holds segment id {n_max - 1}",
            field="num_segments",
        )
    counts = torch.bincount(batch, minlength=num_segments)
    out = torch.zeros(num_segments + 1, dtype=torch.long, device=batch.device)
    out[1:] = torch.cumsum(counts, 0)
    return out


def offsets_to_batch(offsets: Tensor) -> Tensor:
    """Inverse of :func:`segment_offsets`: ``(S + 1,) -> (offsets[-1],)`` int64 segment ids."""
    if offsets.ndim != 1 or offsets.numel() == 0 or offsets.dtype != torch.long:
        raise InvalidInputError("offsets must be a non-empty 1D int64 tensor", field="offsets")
    counts = offsets[1:] - offsets[:-1]
    if bool((counts < 0).any()) or int(offsets[0]) != 0:
        raise InvalidInputError("offsets must start at 0 and be non-decreasing", field="offsets")
    ids = torch.arange(counts.numel(), device=offsets.device)
    return torch.repeat_interleave(ids, counts)


def _pair_offsets(
    query: Tensor, points: Tensor, batch_query: Tensor | None, batch_points: Tensor | None
) -> tuple[Tensor, Tensor, list[int], list[int]]:
    """Checked batches and the python offset lists of both sides (same segment count)."""
    _check_coords(query, "query")
    _check_coords(points, "points")
    if query.device != points.device or query.dtype != points.dtype:
        raise InvalidInputError(
            f"query ({query.dtype}, {query.device}) and points ({points.dtype}, {points.device}) "
            "must share dtype and device",
            field="query",
        )
    bq = _check_batch(batch_query, query.shape[0], query.device, "batch_query")
    bp = _check_batch(batch_points, points.shape[0], points.device, "batch_points")
    s = max(int(bq[-1]) + 1 if bq.numel() else 0, int(bp[-1]) + 1 if bp.numel() else 0)
    return bq, bp, segment_offsets(bq, s).tolist(), segment_offsets(bp, s).tolist()


def _plan_blocks(qo: list[int], po: list[int], budget: int) -> list[tuple[int, int, int, int]]:
    """Split the (query, point) pairs of all segments into blocks ``(q0, q1, p0, p1)``.

    Consecutive segments are grouped while ``(q1 - q0) * (p1 - p0) <= budget``; a
    segment too large on its own is split into query chunks of
    ``max(1, budget // n_points)`` rows. Each block covers whole segments' point
    ranges, so every same-segment pair lies in exactly one block; pairs of different
    segments inside a block are masked by the caller.
    """
    blocks: list[tuple[int, int, int, int]] = []
    g = None  # current group: [q0, q1, p0, p1]
    for s in range(len(qo) - 1):
        nq, np_ = qo[s + 1] - qo[s], po[s + 1] - po[s]
        if nq == 0:
            continue
        if nq * max(np_, 1) > budget:
            if g is not None:
                blocks.append(tuple(g))
                g = None
            step = max(1, budget // max(np_, 1))
            for q0 in range(qo[s], qo[s + 1], step):
                blocks.append((q0, min(q0 + step, qo[s + 1]), po[s], po[s + 1]))
            continue
        if g is not None and (qo[s + 1] - g[0]) * max(po[s + 1] - g[2], 1) > budget:
            blocks.append(tuple(g))
            g = None
        if g is None:
            g = [qo[s], qo[s + 1], po[s], po[s + 1]]
        else:
            g[1], g[3] = qo[s + 1], po[s + 1]
    if g is not None:
        blocks.append(tuple(g))
    return blocks


def _block_distances(
    query: Tensor, points: Tensor, bq: Tensor, bp: Tensor, block: tuple[int, int, int, int]
) -> Tensor:
    """Distances ``(q1 - q0, p1 - p0)`` of one block; other-segment pairs are ``inf``."""
    q0, q1, p0, p1 = block
    q, p = query[q0:q1], points[p0:p1]
    # Centre on the block's points: cdist is exact either way, this only limits rounding.
    c = p.mean(dim=0, keepdim=True) if p.shape[0] else q.mean(dim=0, keepdim=True)
    d = torch.cdist(q - c, p - c, compute_mode="donot_use_mm_for_euclid_dist")
    if bool(bq[q0] != bq[q1 - 1]) or (p1 > p0 and bool(bp[p0] != bp[p1 - 1])):
        d = d.masked_fill(bq[q0:q1, None] != bp[None, p0:p1], math.inf)
    return d


def _smallest_sorted(d: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The ``k`` smallest entries per row, nearest first, ties by ascending column."""
    val, idx = torch.topk(d, k, dim=1, largest=False, sorted=True)
    # topk does not promise an order among equal values: re-sort by (value, index).
    idx, perm = torch.sort(idx, dim=1)
    val = val.gather(1, perm)
    val, perm = torch.sort(val, dim=1, stable=True)
    return val, idx.gather(1, perm)


# --------------------------------------------------------------------------- FPS


def farthest_point_sampling(
    points: Tensor,
    num_samples: int | None = None,
    *,
    ratio: float | None = None,
    batch: Tensor | None = None,
    start: int | Tensor | None = None,
) -> Tensor:
    """Farthest point sampling, per segment, in torch (no loop over points).

    In each segment the first sample is the point farthest from the segment's
    centroid (or the given ``start``); each further sample is the point farthest from
    those chosen so far. With the centroid start the chosen set (and its order) is
    invariant to permutation, rotation and translation of the input, up to exact
    distance ties, which are broken by the lowest index (so generically).

    Args:
        points: ``(N, 3)`` floating coordinates (any frame, any device).
        num_samples: samples per segment (each segment must hold at least this many).
        ratio: alternatively, ``ceil(ratio * n_s)`` samples for a segment of ``n_s``
            points, ``0 < ratio <= 1`` (empty segments give none). Exactly one of the two.
        batch: ``(N,)`` sorted int64 segment ids, or ``None`` for one segment.
        start: the first sample of each segment as an index local to the segment: an
            ``int`` for every segment, or ``(S,)`` int64; ``None`` (default): the point
            farthest from the segment's centroid.

    Returns:
        ``(M,)`` int64 indices into ``points``: segment 0's samples first, each segment's
        in selection order.

    Raises:
        InvalidInputError: bad shapes, both or neither of ``num_samples`` / ``ratio``, a
            ``start`` outside its segment.
        NotEnoughPointsError: a segment has fewer than ``num_samples`` points.

    Cost: one iteration per sample over a padded ``(S, max n_s)`` distance array.
    """
    _check_coords(points, "points")
    if (num_samples is None) == (ratio is None):
        raise InvalidInputError("give exactly one of num_samples and ratio", field="num_samples")
    b = _check_batch(batch, points.shape[0], points.device, "batch")
    offsets = segment_offsets(b)
    counts = offsets[1:] - offsets[:-1]
    n_seg = counts.numel()
    if num_samples is not None:
        if num_samples < 0:
            raise InvalidInputError(
                f"num_samples must be >= 0, got {num_samples}", field="num_samples"
            )
        if n_seg and int(counts.min()) < num_samples:
            raise NotEnoughPointsError(
                f"a segment has {int(counts.min())} points, fewer than num_samples={num_samples}",
                field="points",
                needed=num_samples,
                got=int(counts.min()),
            )
        samples = torch.full_like(counts, num_samples)
    else:
        if not 0.0 < ratio <= 1.0:
            raise InvalidInputError(f"ratio must be in (0, 1], got {ratio}", field="ratio")
        samples = torch.ceil(counts.double() * ratio).long().clamp_max(counts)
    if n_seg == 0 or int(samples.max()) == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    m_max = int(samples.max())
    n_max = int(counts.max())

    # Padded layout (S, n_max): local column j of segment s is point offsets[s] + j.
    col = torch.arange(n_max, device=points.device)
    valid = col[None, :] < counts[:, None]
    glob = (offsets[:-1, None] + col[None, :]).clamp_max(points.shape[0] - 1)
    pts = points[glob]  # (S, n_max, 3); padding repeats a real point and is masked below
    pts = pts - (pts * valid[..., None]).sum(1, keepdim=True) / counts.clamp_min(1)[:, None, None]
    flat = pts.reshape(-1, 3)  # row s * n_max + j
    xyz = pts.permute(2, 0, 1).contiguous()  # (3, S, n_max): one contiguous row per coordinate
    neg = torch.tensor(-1.0, dtype=points.dtype, device=points.device)

    # Start: farthest from the centroid (pts is centred, so the largest norm).
    # ``max(dim)`` returns the first maximal index (and is faster than argmax on CPU).
    min_d = torch.where(valid, (pts * pts).sum(-1), neg)
    cur = min_d.max(dim=1).indices if start is None else _check_start(start, counts)
    chosen = torch.empty(n_seg, m_max, dtype=torch.long, device=points.device)
    chosen[:, 0] = cur
    min_d.masked_fill_(valid, math.inf)
    base = torch.arange(n_seg, device=points.device) * n_max
    d = torch.empty_like(min_d)
    tmp = torch.empty_like(min_d)
    taken = float(neg) * 0.5  # below every real distance: a chosen point is never chosen again
    for i in range(1, m_max):
        last = flat.index_select(0, base + cur)  # (S, 3)
        torch.sub(xyz[0], last[:, 0:1], out=d)
        d.mul_(d)
        torch.sub(xyz[1], last[:, 1:2], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.sub(xyz[2], last[:, 2:3], out=tmp)
        d.addcmul_(tmp, tmp)
        torch.minimum(min_d, d, out=min_d)
        min_d.view(-1).index_fill_(0, base + cur, taken)
        cur = min_d.max(dim=1).indices
        chosen[:, i] = cur
    keep = torch.arange(m_max, device=points.device)[None, :] < samples[:, None]
    return (chosen + offsets[:-1, None])[keep]


def _check_start(start: int | Tensor, counts: Tensor) -> Tensor:
    """``start`` as ``(S,)`` int64 local indices, each inside its segment."""
    s = torch.as_tensor(start, dtype=torch.long, device=counts.device)
    if s.ndim == 0:
        s = s.expand(counts.numel())
    if s.shape != counts.shape:
        raise InvalidInputError(
            f"start must be an int or have shape ({counts.numel()},), got {tuple(s.shape)}", field="start"
        )
    if bool(((s < 0) | (s >= counts)).any()):
        raise InvalidInputError(
            f"start must index a point of its segment (0 <= start < n_s), got {s.tolist()[:10]}", field="start"
        )
    return s.contiguous()


# --------------------------------------------------------------------------- kNN


def knn(
    query: Tensor,
    points: Tensor,
    k: int,
    batch_query: Tensor | None = None,
    batch_points: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The ``k`` nearest points of each query, within its segment.

    Args:
        query: ``(Q, 3)`` floating coordinates.
        points: ``(N, 3)`` coordinates, same dtype and device.
        k: neighbours per query, ``>= 1``.
        batch_query, batch_points: sorted int64 segment ids ``(Q,)`` / ``(N,)``, or ``None``.

    Returns:
        ``index`` ``(Q, k)`` int64 into ``points`` and ``distance`` ``(Q, k)`` (query dtype,
        units of the input), nearest first, ties by ascending index. Where a segment has
        fewer than ``k`` points the row is padded with index ``-1`` and distance ``inf``.
        A query that is itself in ``points`` finds itself first (distance 0).
    """
    if not isinstance(k, int) or k < 1:
        raise InvalidInputError(f"k must be a positive int, got {k!r}", field="k")
    bq, bp, qo, po = _pair_offsets(query, points, batch_query, batch_points)
    index = torch.full((query.shape[0], k), -1, dtype=torch.long, device=query.device)
    dist = torch.full((query.shape[0], k), math.inf, dtype=query.dtype, device=query.device)
    for block in _plan_blocks(qo, po, BLOCK_ENTRIES):
        q0, q1, p0, p1 = block
        if p1 == p0:
            continue
        d = _block_distances(query, points, bq, bp, block)
        kk = min(k, p1 - p0)
        val, idx = _smallest_sorted(d, kk)
        idx = torch.where(torch.isfinite(val), idx + p0, torch.full_like(idx, -1))
        index[q0:q1, :kk] = idx
        dist[q0:q1, :kk] = val
    return index, dist


# --------------------------------------------------------------------------- radius


def radius_neighbors(
    query: Tensor,
    points: Tensor,
    radius: float,
    max_neighbors: int,
    batch_query: Tensor | None = None,
    batch_points: Tensor | None = None,
    loop: bool = True,
) -> tuple[Tensor, Tensor]:
    """Edges from every point within ``radius`` of a query (same segment) to that query.

    Args:
        query: ``(Q, 3)`` floating coordinates (the edge targets).
        points: ``(N, 3)`` coordinates (the edge sources), same dtype and device.
        radius: inclusive: pairs with distance ``<= radius`` (units of the input).
        max_neighbors: at most this many edges per query, the nearest ones.
        batch_query, batch_points: sorted int64 segment ids, or ``None``.
        loop: keep pairs ``src == dst``. ``loop=False`` removes them and needs
            ``query`` and ``points`` to be the same set (same shape; index identity).

    Returns:
        ``(src, dst)`` int64 ``(E,)``: ``src`` indexes ``points``, ``dst`` indexes ``query``;
        sorted by ``dst``, and within one query nearest first (ties by ascending ``src``).
    """
    if not isinstance(max_neighbors, int) or max_neighbors < 1:
        raise InvalidInputError(
            f"max_neighbors must be a positive int, got {max_neighbors!r}", field="max_neighbors"
        )
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius >= 0):
        raise InvalidInputError(f"radius must be finite and >= 0, got {radius!r}", field="radius")
    if not loop and query.shape != points.shape:
        raise InvalidInputError(
            "loop=False needs query and points to be the same set (same shape)", field="loop"
        )
    bq, bp, qo, po = _pair_offsets(query, points, batch_query, batch_points)
    srcs: list[Tensor] = []
    dsts: list[Tensor] = []
    for block in _plan_blocks(qo, po, BLOCK_ENTRIES):
        q0, q1, p0, p1 = block
        if p1 == p0:
            continue
        d = _block_distances(query, points, bq, bp, block)
        d = d.masked_fill(d > radius, math.inf)
        if not loop:
            rows = torch.arange(q0, q1, device=d.device)[:, None]
            cols = torch.arange(p0, p1, device=d.device)[None, :]
            d = d.masked_fill(rows == cols, math.inf)
        kk = min(max_neighbors, int(torch.isfinite(d).sum(dim=1).max()))
        if kk == 0:
            continue
        val, idx = _smallest_sorted(d, kk)
        ok = torch.isfinite(val)
        srcs.append((idx + p0)[ok])
        dsts.append(torch.arange(q0, q1, device=d.device)[:, None].expand(-1, kk)[ok])
    if not srcs:
        empty = torch.zeros(0, dtype=torch.long, device=query.device)
        return empty, empty.clone()
    return torch.cat(srcs), torch.cat(dsts)
