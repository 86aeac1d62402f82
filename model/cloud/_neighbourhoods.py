"""The k neighbourhoods the network sees: inner balls (grasps predicted) inside context spheres.

Reference (brief, section 2): k = 10 FPS centres above the table; the inner ball holds
the points within 5 cm of a centre (at most 900, the nearest); the context is a sphere
about the same centre whose radius starts at the inner radius and is grown or shrunk
in 5 mm steps until it holds 700-800 points (800-900 multi-view); the network input is
mean-centred per neighbourhood. Frames: world, z-up, metres.

How ``inner`` is guaranteed to be a subset of the context: both sets are prefixes of
one list, the scene points sorted by distance to the centre (a stable sort, so ties
go by scene index): the inner ball is its first ``n_inner`` entries and the context its
first ``n_context`` entries. A sphere about the centre *is* such a prefix, and
``n_context`` is raised to ``n_inner`` where the window search ends below it (counted
in :attr:`NeighbourhoodStats.enlarged`; possible because ``max_inner`` may exceed
``context_max``).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import InvalidInputError, NonFiniteError, NotEnoughPointsError
from ._search import farthest_point_sampling
from ._validate import (
    _check_normals_tensor,
    _check_points_tensor,
    validate_normals,
    validate_points,
)

__all__ = ["NeighbourhoodConfig", "NeighbourhoodStats", "Neighbourhoods", "build_neighbourhoods"]


@dataclass(frozen=True)
class NeighbourhoodConfig:
    """Settings of :func:`build_neighbourhoods` (defaults: the single-view reference).

    Attributes:
        num_centers: k, the number of FPS centres (ignored when centres are given).
        inner_radius: radius of the inner ball, metres (0.05).
        max_inner: at most this many inner points, the nearest (900).
        context_min, context_max: the context window in points (700-800; 800-900 multi-view).
        context_step: radius step of the context search, metres (0.005).
        min_center_height: FPS centres are drawn among points higher than
            ``table_height + min_center_height``, metres (0.005; the brief only says
            "above the table", this margin is ours: 1 cm left objects 10-12 mm tall
            with no centre, README "Near the table").
        fewer_centers: where fewer than ``num_centers`` points are that high, centre a
            neighbourhood on each of them (at least one is needed) instead of raising
            :class:`~orbitgrasp.model.errors.NotEnoughPointsError` (on by default: the
            last small object of a pile is still grasped; ``False``: exactly k or an error).
    """

    num_centers: int = 10
    inner_radius: float = 0.05
    max_inner: int = 900
    context_min: int = 700
    context_max: int = 800
    context_step: float = 0.005
    min_center_height: float = 0.005
    fewer_centers: bool = True

    def __post_init__(self) -> None:
        for name in ("num_centers", "max_inner", "context_min", "context_max"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InvalidInputError(f"{name} must be a positive int, got {v!r}", field=name)
        for name in ("inner_radius", "context_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be a positive number, got {v!r}", field=name)
        if not (
            isinstance(self.min_center_height, (int, float))
            and math.isfinite(self.min_center_height)
        ):
            raise InvalidInputError("min_center_height must be finite", field="min_center_height")
        if self.context_min > self.context_max:
            raise InvalidInputError(
                f"context_min={self.context_min} exceeds context_max={self.context_max}",
                field="context_min",
            )

    @classmethod
    def multi_view(cls) -> NeighbourhoodConfig:
        """The multi-view reference: context window 800-900 points."""
        return cls(context_min=800, context_max=900)


@dataclass(frozen=True)
class NeighbourhoodStats:
    """How the context windows were met (numbers of neighbourhoods).

    Attributes:
        jumped: one radius step jumped over the whole window; the context is then the
            ``context_max`` nearest points.
        short: the whole cloud holds fewer than ``context_min`` points; the context is
            then the whole cloud.
        enlarged: the inner ball held more points than the window allowed; the context
            was raised to the inner ball (so it exceeds ``context_max``).
    """

    jumped: int
    short: int
    enlarged: int


@dataclass(frozen=True)
class Neighbourhoods:
    """k neighbourhoods concatenated (ragged batch); all tensors on one device.

    Attributes:
        points: ``(P, 3)`` context points, mean-centred per neighbourhood
            (``world = points + means[batch]``), metres.
        normals: ``(P, 3)`` unit normals (world orientation; centring does not rotate).
        batch: ``(P,)`` int64 neighbourhood id, sorted.
        offsets: ``(k + 1,)`` int64; neighbourhood ``i`` is rows ``offsets[i]:offsets[i+1]``.
        scene_index: ``(P,)`` int64 row of each point in the scene cloud.
        inner: ``(P,)`` bool, in the inner ball (the points grasps are predicted for).
        centers: ``(k, 3)`` centres, world.
        center_index: ``(k,)`` int64 scene row of each centre, ``-1`` for given centres.
        means: ``(k, 3)`` world means that were subtracted.
        context_radius: ``(k,)`` radius of each context sphere (the distance of its
            farthest point when the window was jumped over or the cloud was short).
        stats: :class:`NeighbourhoodStats`.

    Within a neighbourhood, points are ordered by distance to the centre (nearest
    first), so the inner points come first.
    """

    points: Tensor
    normals: Tensor
    batch: Tensor
    offsets: Tensor
    scene_index: Tensor
    inner: Tensor
    centers: Tensor
    center_index: Tensor
    means: Tensor
    context_radius: Tensor
    stats: NeighbourhoodStats

    @property
    def num_neighbourhoods(self) -> int:
        """k."""
        return int(self.centers.shape[0])

    def to_world(self, local: Tensor, batch: Tensor | None = None) -> Tensor:
        """Undo the centring: ``(M, 3)`` local points of neighbourhoods ``batch`` (default:
        :attr:`batch`, i.e. ``local`` row-aligned with :attr:`points`) -> world."""
        b = self.batch if batch is None else batch
        if local.ndim != 2 or local.shape[1] != 3 or b.shape != (local.shape[0],):
            raise InvalidInputError(
                f"local must be (M, 3) with a (M,) batch, got {tuple(local.shape)} "
                f"and {tuple(b.shape)}",
                field="local",
            )
        return local + self.means[b].to(local.dtype)

    def world_points(self) -> Tensor:
        """``(P, 3)`` context points in the world frame."""
        return self.to_world(self.points)

    def to(self, device: torch.device | str) -> Neighbourhoods:
        """A copy with every tensor on ``device``."""
        fields = {k: getattr(self, k) for k in self.__dataclass_fields__}
        return Neighbourhoods(
            **{k: (v.to(device) if isinstance(v, Tensor) else v) for k, v in fields.items()}
        )


_OK, _JUMPED, _SHORT = 0, 1, 2


def _context_window(
    sorted_d: np.ndarray, r0: float, step: float, lo: int, hi: int
) -> tuple[int, float, int]:
    """Context size for one centre: ``(count, radius, status)``.

    ``sorted_d`` ``(N,)`` float64 ascending distances to the centre. The radius is
    ``r0 + j * step`` (growing, ``j >= 1``) or ``r0 - j * step`` (shrinking) for the first
    ``j`` whose ball reaches the window from its side; the step count is solved in closed
    form and then corrected by exact counting, so there is no loop over many steps.
    """
    n = sorted_d.shape[0]

    def count(r: float) -> int:
        return int(np.searchsorted(sorted_d, r, side="right"))

    c = count(r0)
    if lo <= c <= hi:
        return c, r0, _OK
    if c < lo:
        if n < lo:
            return n, float(sorted_d[-1]), _SHORT
        j = max(1, math.ceil((sorted_d[lo - 1] - r0) / step))
        while count(r0 + j * step) < lo:
            j += 1
        while j > 1 and count(r0 + (j - 1) * step) >= lo:
            j -= 1
        r = r0 + j * step
    else:
        j = max(1, math.floor((r0 - sorted_d[hi]) / step) + 1)
        while count(r0 - j * step) > hi:  # terminates: below radius 0 the count is 0
            j += 1
        while j > 1 and count(r0 - (j - 1) * step) <= hi:
            j -= 1
        r = r0 - j * step
    c = count(r)
    if lo <= c <= hi:
        return c, r, _OK
    return hi, float(sorted_d[hi - 1]), _JUMPED


def _as_tensor_cloud(points: Any, normals: Any) -> tuple[Tensor, Tensor]:
    if isinstance(points, Tensor):
        pts = _check_points_tensor(points, "points")
        if not isinstance(normals, Tensor):
            normals = torch.as_tensor(validate_normals(normals, pts.shape[0]), device=pts.device)
        nrm = _check_normals_tensor(normals, pts.shape[0], "normals")
        return pts, nrm.to(device=pts.device, dtype=pts.dtype)
    pts_np = validate_points(points)
    nrm_np = validate_normals(normals, pts_np.shape[0])
    return torch.from_numpy(pts_np), torch.from_numpy(nrm_np)


def _as_centers(centers: Any, like: Tensor) -> Tensor:
    if isinstance(centers, Tensor):
        c = centers.detach().to(device=like.device, dtype=like.dtype)
    else:
        try:
            c = torch.as_tensor(
                np.asarray(centers, dtype=np.float64), dtype=like.dtype, device=like.device
            )
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(
                f"centers must be (k, 3) numbers: {exc}", field="centers"
            ) from exc
    if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] == 0:
        raise InvalidInputError(
            f"centers must have shape (k, 3), k >= 1, got {tuple(c.shape)}", field="centers"
        )
    bad = int((~torch.isfinite(c)).any(dim=1).sum())
    if bad:
        raise NonFiniteError(f"centers has {bad} non-finite rows", field="centers", count=bad)
    return c


def build_neighbourhoods(
    points: Any,
    normals: Any,
    *,
    table_height: float,
    config: NeighbourhoodConfig = NeighbourhoodConfig(),
    centers: Any = None,
) -> Neighbourhoods:
    """Cut the scene cloud into k neighbourhoods (see the module docstring for the rules).

    Args:
        points: ``(N, 3)`` scene points, world frame, metres (numpy/lists -> float32 CPU
            tensors; a tensor keeps its device and floating dtype).
        normals: ``(N, 3)`` normals (normalised here; zero ones are an error).
        table_height: world z of the table plane, metres.
        config: :class:`NeighbourhoodConfig`.
        centers: optional ``(k, 3)`` world centres (object-centric mode, e.g. k = 1 at a
            mask centre); then no FPS and no height rule. Default: FPS among the points
            with ``z > table_height + min_center_height`` (starting at the eligible point
            farthest from their centroid; deterministic).

    Returns:
        :class:`Neighbourhoods`, on the device of ``points``.

    Cost: one ``(k, N)`` distance matrix and row sort on the device; the window search
    runs on the CPU over the sorted distances (one device-to-host copy of ``k * N`` floats).

    Raises:
        InvalidInputError, NonFiniteError, EmptyCloudError, ZeroNormalError: bad input.
        NotEnoughPointsError: fewer eligible points than ``num_centers`` (field ``points``);
            with ``config.fewer_centers``, no eligible point at all.
    """
    if not isinstance(config, NeighbourhoodConfig):
        raise InvalidInputError("config must be a NeighbourhoodConfig", field="config")
    if not (
        isinstance(table_height, numbers.Real)
        and not isinstance(table_height, bool)
        and math.isfinite(table_height)
    ):
        raise InvalidInputError(
            f"table_height must be a finite number, got {table_height!r}", field="table_height"
        )
    pts, nrm = _as_tensor_cloud(points, normals)
    device = pts.device

    if centers is None:
        eligible = torch.nonzero(pts[:, 2] > table_height + config.min_center_height).squeeze(1)
        wanted = config.num_centers
        if config.fewer_centers and 0 < eligible.numel() < wanted:
            wanted = int(eligible.numel())
        if eligible.numel() < wanted:
            raise NotEnoughPointsError(
                f"{eligible.numel()} points lie more than {config.min_center_height} m above the "
                f"table (z = {table_height}), fewer than num_centers={config.num_centers}",
                field="points",
                needed=config.num_centers,
                got=int(eligible.numel()),
            )
        center_index = eligible[farthest_point_sampling(pts[eligible], wanted)]
        ctr = pts[center_index]
    else:
        ctr = _as_centers(centers, pts)
        center_index = torch.full((ctr.shape[0],), -1, dtype=torch.long, device=device)
    k, n = ctr.shape[0], pts.shape[0]

    # Distances centre -> every point, sorted stably (ties by scene index).
    origin = pts.mean(dim=0, keepdim=True)
    dist = torch.cdist(ctr - origin, pts - origin, compute_mode="donot_use_mm_for_euclid_dist")
    sorted_d, order = torch.sort(dist, dim=1, stable=True)
    sd = sorted_d.to(torch.float64).cpu().numpy()

    n_inner = np.minimum(
        [int(np.searchsorted(row, config.inner_radius, side="right")) for row in sd],
        config.max_inner,
    )
    n_ctx, radius, jumped, short, enlarged = [], [], 0, 0, 0
    for i in range(k):
        c, r, status = _context_window(
            sd[i], config.inner_radius, config.context_step, config.context_min, config.context_max
        )
        jumped += status == _JUMPED
        short += status == _SHORT
        if c < n_inner[i]:
            enlarged += 1
            c, r = int(n_inner[i]), float(sd[i, n_inner[i] - 1])
        n_ctx.append(c)
        radius.append(r)

    ctx_count = torch.tensor(n_ctx, dtype=torch.long, device=device)
    inner_count = torch.as_tensor(n_inner, dtype=torch.long, device=device)
    col = torch.arange(n, device=device)[None, :]
    take = col < ctx_count[:, None]  # (k, N), row-major = grouped by neighbourhood, nearest first
    scene_index = order[take]
    inner = (col < inner_count[:, None]).expand(k, n)[take]
    batch = torch.repeat_interleave(torch.arange(k, device=device), ctx_count)
    offsets = torch.zeros(k + 1, dtype=torch.long, device=device)
    offsets[1:] = torch.cumsum(ctx_count, 0)

    world = pts[scene_index]
    sums = torch.zeros(k, 3, dtype=world.dtype, device=device).index_add_(0, batch, world)
    means = sums / ctx_count[:, None].to(world.dtype)
    return Neighbourhoods(
        points=world - means[batch],
        normals=nrm[scene_index],
        batch=batch,
        offsets=offsets,
        scene_index=scene_index,
        inner=inner,
        centers=ctr,
        center_index=center_index,
        means=means,
        context_radius=torch.tensor(radius, dtype=pts.dtype, device=device),
        stats=NeighbourhoodStats(jumped=int(jumped), short=int(short), enlarged=int(enlarged)),
    )
