"""The grasp-quality network: an EquiFormerV2 U-Net giving SH coefficients per point.

``GraspQualityNet(config)(points (P, 3), normals (P, 3), batch (P,)) -> (P, (L+1)^2)``.
``points`` are metres (each neighbourhood is re-centred on its mean inside, so the
output is exactly translation invariant), ``normals`` unit, ``batch`` sorted segment ids
of a ragged batch of neighbourhoods (``None``: one). Output row ``p`` holds the real SH
coefficients (l-major, :mod:`orbitgrasp.model.so3`) of the quality logit on S^2 at point
``p``: rotating the input by ``g`` multiplies them by the block-diagonal ``D(g)``.

Structure (all sizes from :class:`NetworkConfig`):

- graph (no gradients): level 0 is the input points; level ``i > 0`` the FPS sample
  (ratio ``fps_ratios[i]``) of level ``i - 1``, per segment. Edges per level: radius graph
  (``radii[i]``, at most ``max_neighbors[i]`` nearest) within the level, and from level
  ``i - 1`` to level ``i`` (down-sampling); the up-sampling edges are the down-sampling
  edges with source and target swapped. Zero-length edges are dropped.
- embedding (:class:`PointEmbedding`); down path: per level, ``blocks_down[i]``
  transformer blocks (the first, for ``i > 0``, on the down-sampling edges); up path from
  the top: ``blocks_up[i]`` blocks (the first, below the top, on the up-sampling edges
  with the down path's level-``i`` output as target and residual: the skip connection;
  with ``skip_merge="scaled_sum"`` every down output is a skip, merged into the up
  path's targets as ``(h + skip) / sqrt(3)``, :class:`NetworkConfig`);
  output: RMS norm and one attention block with one output channel.
- ``needed`` rows (:meth:`GraspQualityNet.forward`): when only some output rows are used
  (the detector's inner points, training's labelled contacts), the up path and the output
  block run only where those rows depend on them (:func:`needed_plan`); the down path
  runs whole. For ``cpu-l2m2`` at k = 10 that is 144k edges evaluated instead of 235k.

Ragged batches cost no padding: every op is over the concatenated points/edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .cloud import farthest_point_sampling, radius_neighbors, segment_offsets
from .config import NetworkConfig
from .nn import (
    EdgeLayout,
    EdgeSet,
    EquivariantGraphAttention,
    EquivariantRMSNorm,
    GridFeedForward,
    PointEmbedding,
    TransformerBlock,
    build_edge_set,
    drop_degenerate,
    edges_into,
    reverse_edges,
)

__all__ = [
    "DEFAULT_EDGE_CHUNK",
    "GPU_EDGE_CHUNK",
    "Graph",
    "GraspQualityNet",
    "NeededPlan",
    "configure_cpu_allocator",
    "needed_plan",
]

#: Edges per chunk of the attention on CPU (a run-time knob: results do not depend on it).
#: Measured for the ``l3m2`` training step on 2 cores: 1,024 and 2,048 edges were 25% and 9%
#: slower (per-chunk weight-gradient matmuls get short), 8,192 about 4% faster for 0.1 GB more.
DEFAULT_EDGE_CHUNK = 4096

#: Edges per chunk on a GPU, where each chunk costs some 40 kernel launches, not cache misses.
GPU_EDGE_CHUNK = 1 << 17


@dataclass
class Graph:
    """The U-Net's levels for one input: positions, segment ids, sample indices, edge sets."""

    positions: list[Tensor]
    batches: list[Tensor]
    samples: list[Tensor | None]  # samples[i]: indices into level i - 1 (None for level 0)
    within: list[EdgeSet]
    down: list[EdgeSet | None]  # down[i]: level i - 1 -> level i
    up: list[EdgeSet | None]  # up[i]: level i -> level i - 1
    num_segments: int

    def edge_counts(self, config: NetworkConfig, plan: NeededPlan | None = None) -> dict[str, int]:
        """Edges evaluated per attention block kind, and in total over the network (with
        ``plan``: by a pass on some output rows, :func:`needed_plan`)."""
        down = up = 0
        for i in range(config.num_levels):
            down += (config.blocks_down[i] - (1 if i > 0 else 0)) * self.within[i].num_edges
            up += (config.blocks_up[i] - (1 if i < config.num_levels - 1 else 0)) * self.within[i].num_edges
            if i > 0:
                down += self.down[i].num_edges
                up += self.up[i].num_edges
        up += self.within[0].num_edges  # output block
        total = down + (up if plan is None else plan.num_edges())
        return {"total": total, **{f"within{i}": e.num_edges for i, e in enumerate(self.within)}}


def configure_cpu_allocator(mmap_threshold: int = 1 << 30) -> bool:
    """Keep large CPU tensors on glibc's heap instead of fresh ``mmap`` pages (call once per process).

    glibc serves allocations above ``M_MMAP_THRESHOLD`` (at most 32 MiB by default) with
    new pages that the kernel must fault in and zero on every call: for unchunked
    ``(E, K, C)`` edge tensors on the 2-core machine this cost 2-4x on memory-bound ops;
    with the chunked attention the gain is smaller and varies between runs (measured
    0-20%: ``l3m2``, one neighbourhood, bf16: 2.65 s -> 2.13 s in one A/B run, none in
    another). Freed memory stays in the process (peak RSS stays at its high-water mark,
    ~25% higher for ``l3m2`` k = 10). Returns ``False`` where glibc's ``mallopt`` is
    unavailable, doing nothing. Not called on import: the network bench, training and the
    clutter-removal benchmark call it, and ``orbitgrasp serve`` on CPU. Measured for the
    default ``cpu-l2m2``, k = 10, float32, one thread (Intel Xeon Processor, AVX512 + AMX,
    fp32 matmul roofline 167-172 GFLOP/s in the same run): ``orbitgrasp bench`` 1.73 and
    1.60 s with it against 1.80 and 1.71 s without (alternating, 24-26 % of the roofline);
    on benchmark clouds, with another job on the other core, 1.62-1.69 s against 1.81-1.82 s.
    The results are the same.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3
        ok = libc.mallopt(m_mmap_threshold, int(mmap_threshold)) == 1
        return ok and libc.mallopt(m_trim_threshold, 2**31 - 1) == 1
    except (OSError, AttributeError):
        return False


_SQRT3 = 3.0**0.5


def _segment_mean_centre(points: Tensor, batch: Tensor, num_segments: int) -> Tensor:
    sums = points.new_zeros(num_segments, 3).index_add_(0, batch, points)
    counts = torch.bincount(batch, minlength=num_segments).clamp_min(1).to(points.dtype)
    return points - (sums / counts[:, None])[batch]


class GraspQualityNet(nn.Module):
    """See the module doc. ``edge_chunk_size``: edges per attention chunk (run time; ``None``:
    :data:`DEFAULT_EDGE_CHUNK` on CPU, :data:`GPU_EDGE_CHUNK` on other devices)."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.edge_chunk_size: int | None = None
        #: whether :meth:`set_edge_dtype` also lowers the FFN's grid part; ``None``: where the
        #: FFN is a grid MLP (``ffn_grid_mlp``). Measured on the 2-core CPU with bf16: it made the
        #: ``l3m2`` grid MLP faster (forward 1.21 -> 1.15 s, training step about 4% faster) and
        #: ``cpu-l2m2``'s single grid slower (k = 10: 0.79 -> 0.82 s).
        self.ffn_grid_low_precision: bool | None = None
        c = config
        self.layout = EdgeLayout(c.lmax, c.mmax)
        attention = {
            "hidden_channels": c.attn_hidden_channels,
            "num_heads": c.num_heads,
            "alpha_channels": c.attn_alpha_channels,
            "value_channels": c.attn_value_channels,
            "edge_channels": c.edge_channels,
            "num_radial_basis": c.num_radial_basis,
            "grid_order": c.edge_grid_order,
        }
        block = dict(
            ffn_hidden_channels=c.ffn_hidden_channels,
            activation=c.activation,
            ffn_grid_order=c.ffn_grid_order,
            drop_path=c.drop_path,
            norm_eps=c.norm_eps,
            attention_dropout=c.attention_dropout,
            ffn_grid_mlp=c.ffn_grid_mlp,
            projection_dropout=c.projection_dropout,
            **attention,
        )
        self.embedding = PointEmbedding(c.lmax, c.sphere_channels, position_scale=c.position_scale)
        self.down = nn.ModuleList(
            nn.ModuleList(
                TransformerBlock(c.lmax, c.mmax, c.sphere_channels, **block) for _ in range(n)
            )
            for n in c.blocks_down
        )
        self.up = nn.ModuleList(
            nn.ModuleList(
                TransformerBlock(c.lmax, c.mmax, c.sphere_channels, **block) for _ in range(n)
            )
            for n in c.blocks_up
        )
        self.output_norm = EquivariantRMSNorm(c.lmax, c.sphere_channels, eps=c.norm_eps)
        self.output = EquivariantGraphAttention(
            c.lmax, c.mmax, c.sphere_channels, 1, activation=c.activation, **attention
        )

    # ------------------------------------------------------------------ graph
    @torch.no_grad()
    def build_graph(self, points: Tensor, batch: Tensor, num_segments: int) -> Graph:
        """The levels and edge sets for centred ``points`` (see the module doc)."""
        c = self.config
        chunk = self.edge_chunk_size or (DEFAULT_EDGE_CHUNK if points.device.type == "cpu" else GPU_EDGE_CHUNK)
        positions, batches, samples = [points], [batch], [None]
        for i in range(1, c.num_levels):
            idx = farthest_point_sampling(positions[-1], ratio=c.fps_ratios[i], batch=batches[-1])
            positions.append(positions[-1][idx])
            batches.append(batches[-1][idx])
            samples.append(idx)
        within, down, up = [], [None], [None]
        for i in range(c.num_levels):
            p, b, r, k = positions[i], batches[i], c.radii[i], c.max_neighbors[i]
            src, dst = _radius_by_segment(p, p, r, k, b, b, num_segments, loop=False)
            src, dst = drop_degenerate(src, dst, p, p, r)
            within.append(build_edge_set(src, dst, p, p, r, self.layout, chunk))
            if i > 0:
                q = positions[i - 1]
                # One extra neighbour: the sample's own copy at distance 0 is dropped.
                src, dst = _radius_by_segment(
                    p, q, r, k + 1, b, batches[i - 1], num_segments, loop=True
                )
                src, dst = drop_degenerate(src, dst, q, p, r)
                src, dst = _keep_nearest(src, dst, p.shape[0], k)
                # each is used by exactly one block: no per-edge storage
                d = build_edge_set(src, dst, q, p, r, self.layout, chunk, shared=False)
                down.append(d)
                up.append(reverse_edges(d, p, q, r))
        return Graph(positions, batches, samples, within, down, up, num_segments)

    # ------------------------------------------------------------------ forward
    #: :meth:`forward` takes ``needed`` (callers such as the detector check this).
    accepts_needed = True

    def forward(
        self, points: Tensor, normals: Tensor, batch: Tensor | None = None, *, needed: Tensor | None = None
    ) -> Tensor:
        """``(P, 3), (P, 3), (P,) -> (P, (lmax + 1) ** 2)``; see the module doc.

        ``needed``: optional ``(P,)`` bool, the rows whose output is used (the detector's
        inner points). The up path then runs only where those rows depend on them; the
        needed rows equal those of a full pass up to float rounding, and the other rows
        are NaN.
        """
        if batch is None:
            batch = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
        num_segments = int(batch[-1]) + 1 if batch.numel() else 0
        points = _segment_mean_centre(points, batch, num_segments)
        graph = self.build_graph(points, batch, num_segments)
        return self.forward_graph(graph, points, normals, needed=needed)

    def forward_graph(
        self, graph: Graph, points: Tensor, normals: Tensor, *, needed: Tensor | None = None
    ) -> Tensor:
        """The network on a prebuilt :class:`Graph` (``points`` centred as when it was built);
        ``needed`` as in :meth:`forward`."""
        c = self.config
        top = c.num_levels - 1
        s = graph.num_segments
        if needed is not None:
            needed = _check_needed(needed, points.shape[0])
        h = self.embedding(points, normals)
        skips: list[list[Tensor]] = []  # per level, the output of every down block
        for i in range(c.num_levels):
            blocks = list(self.down[i])
            outputs = []
            if i > 0:
                h = blocks.pop(0)(h, h[graph.samples[i]], graph.down[i], graph.batches[i], s)
                outputs.append(h)
            for blk in blocks:
                h = blk(h, h, graph.within[i], graph.batches[i], s)
                outputs.append(h)
            skips.append(outputs or [h])
        plan = None if needed is None else needed_plan(graph, needed, c)
        merged = c.skip_merge == "scaled_sum"

        def run(blk: TransformerBlock, i: int, j: int, x_src: Tensor, target: Tensor, edges: EdgeSet) -> Tensor:
            """Block ``j`` of level ``i``'s up path; with a plan only on its rows (the other
            rows are zeros, never read)."""
            if plan is None:
                return blk(x_src, target, edges, graph.batches[i], s)
            rows, sub = plan.up[i][j]
            out = x_src.new_zeros(graph.positions[i].shape[0], *x_src.shape[1:])
            out[rows] = blk(x_src, target[rows], sub, graph.batches[i][rows], s)
            return out

        for i in range(top, -1, -1):
            blocks, level = list(self.up[i]), skips[i]
            first = 0
            if i < top:
                h = run(blocks[0], i, 0, h, level.pop() if merged else level[-1], graph.up[i + 1])
                first = 1
            elif merged:  # the reference's middle blocks, then the first merge
                first = c.blocks_down[top]
                for j in range(first):
                    h = run(blocks[j], i, j, h, h, graph.within[i])
                h = (h + level.pop()) / _SQRT3
            for j in range(first, len(blocks)):
                h = run(blocks[j], i, j, h, (h + level.pop()) / _SQRT3 if merged else h, graph.within[i])
        n = self.output_norm(h)
        if plan is None:
            return self.output(n, n, graph.within[0])[..., 0]
        rows, edges = plan.output
        out = h.new_full((h.shape[0], self.layout.num_coefficients), float("nan"))
        out[rows] = self.output(n, n[rows], edges)[..., 0]
        return out

    def set_edge_dtype(self, dtype: torch.dtype | None) -> GraspQualityNet:
        """Run the per-edge computation of every attention block in ``dtype`` (``None``: input dtype).

        ``torch.bfloat16`` puts the edge matmuls (rotations, radial MLP, SO(2) convolutions)
        on AMX/tensor cores; the sphere-grid activations, node features, norms, the FFN,
        softmax and the sums over edges stay in the input dtype (``ffn_grid_low_precision``
        lowers the FFN grid too).
        """
        low = self.ffn_grid_low_precision
        low = self.config.ffn_grid_mlp if low is None else low
        for m in self.modules():
            if isinstance(m, EquivariantGraphAttention):
                m.edge_dtype = dtype
            elif isinstance(m, GridFeedForward):
                m.grid_dtype = dtype if low else None
        return self

    def set_checkpointing(self, mode: bool | str) -> GraspQualityNet:
        """Recompute attention blocks' per-edge work in the backward pass (training memory).

        ``mode``: ``True`` or ``"all"``: every attention block (a training step keeps only
        node features for the backward pass, about one forward more of compute);
        ``"sampling"``: only the blocks on the down- and up-sampling edge sets (the
        first block of each level but the finest going down, and of each level but the
        coarsest going up: with the paper's radii about 40% of the edges, so the
        recomputation costs about 40% of a forward); ``False`` or ``"none"``: nothing is
        recomputed and every edge chunk keeps its (already compact) intermediates.
        """
        modes = {True: "all", False: "none", "all": "all", "sampling": "sampling", "none": "none"}
        if mode not in modes:
            raise ValueError(f"checkpointing mode must be one of True, False, 'all', 'sampling', 'none'; got {mode!r}")
        kind = modes[mode]
        sampling = {id(self.down[i][0].attention) for i in range(1, len(self.down))}
        sampling |= {id(self.up[i][0].attention) for i in range(len(self.up) - 1)}
        for m in self.modules():
            if isinstance(m, EquivariantGraphAttention):
                m.checkpoint = kind == "all" or (kind == "sampling" and id(m) in sampling)
        return self

    # ------------------------------------------------------------------ accounting
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def flops(self, graph: Graph, plan: NeededPlan | None = None) -> int:
        """Forward matmul FLOPs on ``graph`` (counted analytically; see the notes), with
        ``plan``: of a pass on some output rows (:func:`needed_plan`)."""
        c = self.config
        top = c.num_levels - 1
        n = [int(p.shape[0]) for p in graph.positions]
        total = 0
        for i in range(c.num_levels):
            blocks = list(self.down[i])
            if i > 0:
                total += blocks.pop(0).flops(graph.down[i].num_edges, n[i])
            total += sum(b.flops(graph.within[i].num_edges, n[i]) for b in blocks)
        if plan is not None:
            for i in range(c.num_levels):
                total += sum(blk.flops(e.num_edges, int(r.shape[0])) for blk, (r, e) in zip(self.up[i], plan.up[i]))
            r, e = plan.output
            return total + self.output.flops(e.num_edges, int(r.shape[0]))
        for i in range(top, -1, -1):
            blocks = list(self.up[i])
            if i < top:
                total += blocks.pop(0).flops(graph.up[i + 1].num_edges, n[i])
            total += sum(b.flops(graph.within[i].num_edges, n[i]) for b in blocks)
        return total + self.output.flops(graph.within[0].num_edges, n[0])

    def extra_repr(self) -> str:
        c = self.config
        return f"lmax={c.lmax}, mmax={c.mmax}, channels={c.sphere_channels}, levels={c.num_levels}"


@dataclass
class NeededPlan:
    """Where the up path runs for some rows of the output (:func:`needed_plan`).

    ``up[i][j]``: ``(targets, edges)`` of block ``j`` of level ``i``'s up path, in the order
    the blocks run; ``output``: those of the output block. ``targets`` are sorted rows of
    the level, ``edges`` the edges into them (:func:`~orbitgrasp.model.nn.edges_into`).
    """

    up: list[list[tuple[Tensor, EdgeSet]]]
    output: tuple[Tensor, EdgeSet]

    def num_edges(self) -> int:
        """Edges the up path and the output block evaluate."""
        return self.output[1].num_edges + sum(e.num_edges for level in self.up for _, e in level)


def needed_plan(graph: Graph, needed: Tensor, config: NetworkConfig) -> NeededPlan:
    """The rows each up-path block must compute for the ``needed`` level-0 rows of the output.

    Going back from the output block: a block on a level's own edges needs its input at
    its targets and at their sources (one hop further); an up-sampling block (from level
    ``i + 1`` to ``i``) needs level ``i + 1`` only at its edges' sources, its targets' skip
    features coming from the down path, which runs whole. The merges of ``scaled_sum``
    are per row and add no dependency.
    """
    top = config.num_levels - 1

    def back(edges: EdgeSet, rows: Tensor) -> tuple[tuple[Tensor, EdgeSet], Tensor]:
        e = edges_into(edges, rows)
        return (rows, e), torch.unique(torch.cat([rows, e.src]))  # sorted

    output, rows = back(graph.within[0], needed.nonzero().flatten())
    up: list[list[tuple[Tensor, EdgeSet]]] = []
    for i in range(config.num_levels):
        first = 1 if i < top else 0  # the up-sampling block, then blocks on the level's edges
        entries: list = [None] * config.blocks_up[i]
        for j in range(config.blocks_up[i] - 1, first - 1, -1):
            entries[j], rows = back(graph.within[i], rows)
        if i < top:
            e = edges_into(graph.up[i + 1], rows)
            entries[0] = (rows, e)
            rows = torch.unique(e.src)  # rows of level i + 1
        up.append(entries)
    return NeededPlan(up, output)


def _check_needed(needed: Tensor, num_points: int) -> Tensor:
    if needed.dtype != torch.bool or needed.shape != (num_points,):
        raise ValueError(f"needed must be a ({num_points},) bool tensor, got {tuple(needed.shape)} {needed.dtype}")
    return needed


def _radius_by_segment(
    query: Tensor,
    points: Tensor,
    radius: float,
    k: int,
    bq: Tensor,
    bp: Tensor,
    num_segments: int,
    *,
    loop: bool,
) -> tuple[Tensor, Tensor]:
    """:func:`radius_neighbors` called once per segment (same output as one batched call).

    The batched call groups several segments into one distance block and masks the
    cross-segment pairs; for many 800-point neighbourhoods that is ~2.5x slower than one
    block per segment (measured: 10 x 800 points, 0.11 s vs 0.045 s).
    """
    if num_segments <= 1:
        return radius_neighbors(query, points, radius, k, bq, bp, loop=loop)
    qo = segment_offsets(bq, num_segments).tolist()
    po = segment_offsets(bp, num_segments).tolist()
    srcs, dsts = [], []
    for s in range(num_segments):
        q, p = query[qo[s] : qo[s + 1]], points[po[s] : po[s + 1]]
        if q.shape[0] == 0 or p.shape[0] == 0:
            continue
        src, dst = radius_neighbors(q, p, radius, k, loop=loop)
        srcs.append(src + po[s])
        dsts.append(dst + qo[s])
    if not srcs:
        empty = torch.zeros(0, dtype=torch.long, device=query.device)
        return empty, empty.clone()
    return torch.cat(srcs), torch.cat(dsts)


def _keep_nearest(src: Tensor, dst: Tensor, num_dst: int, k: int) -> tuple[Tensor, Tensor]:
    """Keep the first ``k`` edges of each dst (edges sorted by dst, nearest first)."""
    counts = torch.bincount(dst, minlength=num_dst)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(dst.shape[0], device=dst.device) - starts[dst]
    keep = rank < k
    return src[keep], dst[keep]
