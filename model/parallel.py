"""Work shared by several CPU threads: one forward pass over groups of neighbourhoods, and
:func:`map_in_threads` for numpy work that releases the GIL (the preprocessing's normals).

The network treats every neighbourhood (segment of the ragged batch) on its own, so a
batch can be cut between segments and each group run as its own forward, in its own
thread; the outputs are concatenated back in order. On CPU the default preset's
operations are small (latency-bound: edge chunks of a few thousand rows), and torch's
intra-op threads barely share them: on 2 cores of an Intel Xeon (AMX), a k = 10 forward
took 1.87 s on one intra-op thread, 1.89 s on two, and 1.15 s as two groups of five
neighbourhoods on two threads with one intra-op thread each. Run it with
``torch.set_num_threads(1)``; with more intra-op threads each group's operations
compete for the same cores.

The groups' outputs equal a whole-batch pass up to float rounding (their edge chunks
and matmul row blocks differ: 4.8e-7 of unit-scale outputs measured), not bitwise.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from typing import TypeVar

import torch
from torch import Tensor

__all__ = ["forward_in_groups", "map_in_threads", "segment_groups"]

T = TypeVar("T")
R = TypeVar("R")

_pools: dict[tuple[str, int], ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def thread_pool(workers: int, purpose: str) -> ThreadPoolExecutor:
    """A process-wide pool of ``workers`` threads for one ``purpose`` (made on first use).

    The calling thread runs a share too, so ``n``-way work uses a pool of ``n - 1``. Each
    purpose has its own pools, so work of one kind never waits behind another kind queued
    in the same pool (a task that waited on its own pool could deadlock).
    """
    key = (purpose, workers)
    with _pools_lock:
        pool = _pools.get(key)
        if pool is None:
            pool = _pools[key] = ThreadPoolExecutor(workers, thread_name_prefix=f"orbitgrasp-{purpose}")
        return pool


def map_in_threads(fn: Callable[[T], R], items: Sequence[T], workers: int, purpose: str) -> list[R]:
    """``[fn(item) for item in items]`` on up to ``workers`` threads (the caller's among them,
    each taking every ``workers``-th item), for work that releases the GIL (numpy, torch).
    An error ends its thread's share; it is raised once every thread has stopped. ``fn``
    must not itself use the ``purpose`` pools."""
    n = min(max(workers, 1), len(items))
    if n <= 1:
        return [fn(item) for item in items]
    out: list[R | None] = [None] * len(items)

    def run(first: int) -> None:
        for i in range(first, len(items), n):
            out[i] = fn(items[i])

    futures = [thread_pool(n - 1, purpose).submit(run, first) for first in range(1, n)]
    try:
        run(0)
    finally:
        wait(futures)
    for f in futures:
        f.result()
    return out  # type: ignore[return-value]


def segment_groups(offsets: list[int], groups: int) -> list[tuple[int, int]]:
    """Contiguous segment ranges ``[(s0, s1), ...]`` with about equal point counts.

    ``offsets`` ``(S + 1)`` row offsets of the segments (``offsets[0] = 0``); at most
    ``min(groups, S)`` non-empty ranges covering ``0..S`` in order. Each cut is the segment
    boundary nearest to ``i / groups`` of the points.
    """
    s = len(offsets) - 1
    n = min(groups, s)
    if n <= 1:
        return [(0, s)] if s > 0 else []
    total = offsets[-1]
    cuts = [0]
    for i in range(1, n):
        target = total * i / n
        lo = cuts[-1] + 1
        hi = s - (n - i)  # leave at least one segment for each later group
        best = min(range(lo, hi + 1), key=lambda j: abs(offsets[j] - target))
        cuts.append(best)
    cuts.append(s)
    return list(itertools.pairwise(cuts))


def forward_in_groups(
    network: torch.nn.Module,
    points: Tensor,
    normals: Tensor,
    batch: Tensor,
    workers: int,
    *,
    needed: Tensor | None = None,
) -> Tensor:
    """``network(points, normals, batch)`` computed as up to ``workers`` groups of whole
    segments in parallel threads: ``(P, 3), (P, 3), (P,) sorted int64 -> (P, K)``.

    ``needed``: optional ``(P,)`` bool of the rows whose output is used, passed on (cut
    per group) to a network with ``accepts_needed`` (:class:`~orbitgrasp.model.network.GraspQualityNet`:
    the other rows are NaN); other networks compute every row.
    With ``workers <= 1`` or a single segment it is one plain call. An exception in any
    group is raised here once every group has stopped.
    """
    if needed is not None and not getattr(network, "accepts_needed", False):
        needed = None

    def call(p: Tensor, n: Tensor, b: Tensor, m: Tensor | None) -> Tensor:
        return network(p, n, b) if m is None else network(p, n, b, needed=m)

    num_segments = int(batch[-1]) + 1 if batch.numel() else 0
    if workers <= 1 or num_segments <= 1:
        return call(points, normals, batch, needed)
    from .cloud import segment_offsets  # here: the cloud stages import this module

    offsets = segment_offsets(batch, num_segments).tolist()
    ranges = [r for r in segment_groups(offsets, workers) if offsets[r[1]] > offsets[r[0]]]
    if len(ranges) <= 1:
        return call(points, normals, batch, needed)

    grad = torch.is_grad_enabled()

    def task(r: tuple[int, int]) -> Tensor:
        a, b = offsets[r[0]], offsets[r[1]]
        with torch.set_grad_enabled(grad):  # grad mode is per thread: carry the caller's
            return call(points[a:b], normals[a:b], batch[a:b] - r[0], None if needed is None else needed[a:b])

    return torch.cat(map_in_threads(task, ranges, len(ranges), "forward"))
