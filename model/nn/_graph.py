"""Edge sets of the U-Net: indices, edge-frame Wigner rows, scaled lengths, dst chunks.

An :class:`EdgeSet` holds directed edges ``src -> dst`` from a source node set (``N_s``
nodes) to a target node set (``N_d``), **sorted by dst**. For each edge: the vector
``v = p_src - p_dst`` (global frame, metres), its length divided by the level radius
(``(E,)``, in ``[0, 1]`` for radius graphs), and ``D_kept(v)`` ``(E, kept, K)``
(:func:`edge_wigner`). Zero-length edges (a point and its own copy on another level,
duplicate points) have no frame and are never built (:func:`drop_degenerate`).

``chunks``: ``(e0, e1, d0, d1)`` ranges that split the edges at dst boundaries into
pieces of about ``chunk_size`` edges. Attention normalises over each dst's incoming
edges, so every chunk is computed independently: peak memory is one chunk's working set
and it stays in cache. ``chunks`` depends only on the indices, so results do not depend
on the chunk size beyond summation order.

``padded``: the same edges laid out chunk by chunk, each chunk padded to a multiple of
``PAD`` edges (so the matmul libraries see few distinct shapes: oneDNN builds a kernel per
shape, which costs more than a chunk's bf16 matmul). A padding edge points from source 0
to a dummy target ``d1 - d0`` (one row past the chunk's targets), with a valid frame; the
dummy row has its own softmax and is dropped, so padding never changes a result.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ._layout import EdgeLayout, edge_wigner

__all__ = [
    "EdgeSet",
    "PaddedEdges",
    "build_edge_set",
    "drop_degenerate",
    "edges_into",
    "reverse_edges",
]

#: Edges shorter than this fraction of the level radius count as zero-length.
DEGENERATE_FRACTION = 1e-6

#: Chunk lengths are padded to a multiple of this many edges (see the module doc).
PAD = 64

#: Edges per block when computing the Wigner rows (bounds the float32/float64 temporaries).
WIGNER_BLOCK = 1 << 15


@dataclass
class PaddedEdges:
    """Chunk-padded edge arrays: ``chunks[i] = (p0, p1, d0, d1)`` into them."""

    src: Tensor
    dst_local: Tensor  # target index within the chunk; the dummy target is ``d1 - d0``
    vectors: Tensor
    length: Tensor
    chunks: list[tuple[int, int, int, int]]


@dataclass
class EdgeSet:
    """See the module doc. ``wigner_for`` (on the padded layout) is computed on first use.

    ``shared``: whether several blocks use this edge set (then its Wigner rows are stored
    once; otherwise each chunk computes its own and nothing per-edge is kept).
    """

    src: Tensor
    dst: Tensor
    num_src: int
    num_dst: int
    vectors: Tensor
    length: Tensor
    layout: EdgeLayout
    chunk_size: int
    shared: bool = True
    _cache: dict = field(default_factory=dict, repr=False)
    _chunks: list | None = field(default=None, repr=False)

    @property
    def num_edges(self) -> int:
        return int(self.src.shape[0])

    def wigner_for(self, dtype: torch.dtype) -> Tensor:
        """``D_kept`` ``(E_padded, kept, K)`` in ``dtype``, on the padded layout.

        Computed once per edge set in the vectors' dtype, block by block, and stored only
        in ``dtype`` (memory: ``kept * K`` entries per edge).
        """
        if dtype not in self._cache:
            vec = self.padded.vectors
            out = vec.new_empty(
                vec.shape[0], self.layout.num_kept, self.layout.num_coefficients, dtype=dtype
            )
            for a in range(0, vec.shape[0], WIGNER_BLOCK):
                out[a : a + WIGNER_BLOCK] = edge_wigner(vec[a : a + WIGNER_BLOCK], self.layout)
            self._cache[dtype] = out
        return self._cache[dtype]

    @property
    def padded(self) -> PaddedEdges:
        if "padded" not in self._cache:
            self._cache["padded"] = _pad(self)
        return self._cache["padded"]

    def cached(self, key: tuple, make) -> Tensor:
        """Per-edge data shared by the blocks that use this edge set (e.g. the radial basis)."""
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def chunks(self) -> list[tuple[int, int, int, int]]:
        if self._chunks is None:
            self._chunks = _plan_chunks(self.dst, self.num_dst, self.chunk_size)
        return self._chunks


def _pad(edges: EdgeSet) -> PaddedEdges:
    dev = edges.src.device
    pieces, chunks, pos = [], [], 0
    dst_local = []
    for e0, e1, d0, d1 in edges.chunks:
        m = e1 - e0
        size = -(-max(m, 1) // PAD) * PAD
        idx = torch.full((size,), -1, dtype=torch.long, device=dev)
        idx[:m] = torch.arange(e0, e1, device=dev)
        pieces.append(idx)
        loc = torch.full((size,), d1 - d0, dtype=torch.long, device=dev)
        loc[:m] = edges.dst[e0:e1] - d0
        dst_local.append(loc)
        chunks.append((pos, pos + size, d0, d1))
        pos += size
    if not pieces:
        z = edges.src.new_zeros(0)
        return PaddedEdges(z, z, edges.vectors.new_zeros(0, 3), edges.length.new_zeros(0), [])
    idx = torch.cat(pieces)
    real = idx >= 0
    safe = idx.clamp_min(0)
    src = torch.where(real, edges.src[safe], torch.zeros_like(safe))
    up = torch.tensor([0.0, 0.0, 1.0], dtype=edges.vectors.dtype, device=dev)
    vec = torch.where(real[:, None], edges.vectors[safe], up)
    length = torch.where(real, edges.length[safe], torch.ones_like(edges.length[safe]))
    return PaddedEdges(src, torch.cat(dst_local), vec, length, chunks)


def _plan_chunks(dst: Tensor, num_dst: int, chunk_size: int) -> list[tuple[int, int, int, int]]:
    if num_dst == 0:
        return []
    counts = torch.bincount(dst, minlength=num_dst)
    offsets = torch.zeros(num_dst + 1, dtype=torch.long, device=dst.device)
    offsets[1:] = torch.cumsum(counts, 0)
    cid = offsets[:-1] // max(1, chunk_size)
    starts = torch.nonzero(torch.diff(cid, prepend=cid[:1] - 1)).flatten().tolist()
    bounds = [*starts, num_dst]
    off = offsets.tolist()
    return [(off[a], off[b], a, b) for a, b in itertools.pairwise(bounds)]


def drop_degenerate(
    src: Tensor, dst: Tensor, pos_src: Tensor, pos_dst: Tensor, radius: float
) -> tuple[Tensor, Tensor]:
    """Remove edges of (near) zero length; keeps the order of the rest."""
    v = pos_src[src] - pos_dst[dst]
    keep = v.norm(dim=-1) > DEGENERATE_FRACTION * radius
    return src[keep], dst[keep]


def build_edge_set(
    src: Tensor,
    dst: Tensor,
    pos_src: Tensor,
    pos_dst: Tensor,
    radius: float,
    layout: EdgeLayout,
    chunk_size: int,
    *,
    shared: bool = True,
) -> EdgeSet:
    """An :class:`EdgeSet` from dst-sorted, non-degenerate ``src``/``dst`` indices."""
    vectors = pos_src[src] - pos_dst[dst]
    return EdgeSet(
        src=src,
        dst=dst,
        num_src=int(pos_src.shape[0]),
        num_dst=int(pos_dst.shape[0]),
        vectors=vectors,
        length=vectors.norm(dim=-1) / radius,
        layout=layout,
        chunk_size=chunk_size,
        shared=shared,
    )


def reverse_edges(edges: EdgeSet, pos_src: Tensor, pos_dst: Tensor, radius: float) -> EdgeSet:
    """The same edges with source and target swapped (re-sorted by the new dst).

    ``pos_src``/``pos_dst`` are the positions of the *new* source/target sets.
    """
    order = torch.sort(edges.src, stable=True).indices
    return build_edge_set(
        edges.dst[order],
        edges.src[order],
        pos_src,
        pos_dst,
        radius,
        edges.layout,
        edges.chunk_size,
        shared=edges.shared,
    )


def edges_into(edges: EdgeSet, targets: Tensor) -> EdgeSet:
    """The edges of ``edges`` whose target is in ``targets``, for a block computed only there.

    ``targets``: sorted, distinct int64 rows of the target set (``(T,)``). The result's
    targets are renumbered ``0..T-1`` in that order (row ``t`` is ``targets[t]``); its
    sources keep their rows. Each target keeps all its incoming edges in their order, so
    a block on the result gives, up to float rounding, the rows ``targets`` of the block
    on ``edges``. It is used by one block (``shared=False``: Wigner rows per chunk).
    """
    remap = torch.full((edges.num_dst,), -1, dtype=torch.long, device=edges.dst.device)
    remap[targets] = torch.arange(targets.shape[0], device=targets.device)
    new_dst = remap[edges.dst]
    keep = new_dst >= 0
    return EdgeSet(
        src=edges.src[keep],
        dst=new_dst[keep],
        num_src=edges.num_src,
        num_dst=int(targets.shape[0]),
        vectors=edges.vectors[keep],
        length=edges.length[keep],
        layout=edges.layout,
        chunk_size=edges.chunk_size,
        shared=False,
    )
