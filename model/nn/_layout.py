"""Edge-frame coefficient layout and edge-aligned Wigner matrices.

In the frame of an edge (:func:`orbitgrasp.model.so3.edge_frames` maps the edge
direction onto +z), a rotation about the edge acts on the pair ``(c_{l,m}, c_{l,-m})``
as a 2D rotation by ``m`` times the angle, for every ``l``. The eSCN/EquiFormerV2
convolution keeps only ``|m| <= mmax`` there. This module fixes the order of those kept
coefficients, **m-major**:

    [ m=0: l=0..L ] [ m=1: +1 l=1..L | -1 l=1..L ] ... [ m=M: +M l=M..L | -M l=M..L ]

so that each ``m`` block is a contiguous slice of an ``(E, kept, C)`` tensor and
``x[:, a:b, :].reshape(E, -1)`` is a row-strided view a matmul reads without a copy.

Shapes: node features ``(N, K, C)`` with ``K = (L + 1) ** 2`` (l-major, global frame);
edge features ``(E, kept, C)`` (m-major, edge frame). :func:`edge_wigner` gives the
rows of ``D(R_e)`` for the kept coefficients, ``(E, kept, K)``: ``x_e = D_kept @ x``
rotates into the edge frame, ``D_kept^T @ x_e`` back (exact on the kept subspace).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from ..so3 import edge_frames, sh_dim, sh_index, wigner_D

__all__ = ["EdgeLayout", "edge_wigner"]


@dataclass(frozen=True)
class EdgeLayout:
    """Kept coefficients ``|m| <= mmax`` of degrees ``0..lmax`` in m-major order."""

    lmax: int
    mmax: int

    def __post_init__(self) -> None:
        if self.lmax < 0 or not 0 <= self.mmax <= self.lmax:
            raise ValueError(f"need 0 <= mmax <= lmax, got lmax={self.lmax}, mmax={self.mmax}")

    @property
    def num_coefficients(self) -> int:
        """``K = (lmax + 1) ** 2``."""
        return sh_dim(self.lmax)

    def degrees(self, m: int) -> int:
        """Number of degrees ``l`` with ``l >= m``: ``lmax + 1 - m``."""
        return self.lmax + 1 - m

    @cached_property
    def block_offsets(self) -> tuple[int, ...]:
        """Start of each ``m`` block in the kept order (``mmax + 2`` entries)."""
        offs = [0, self.lmax + 1]
        for m in range(1, self.mmax + 1):
            offs.append(offs[-1] + 2 * self.degrees(m))
        return tuple(offs)

    @property
    def num_kept(self) -> int:
        """Number of kept coefficients."""
        return self.block_offsets[-1]

    @property
    def radial_size(self) -> int:
        """Entries per channel of a radial weight shared by ``+m`` and ``-m``: ``sum_m (L+1-m)``."""
        return sum(self.degrees(m) for m in range(self.mmax + 1))

    @cached_property
    def radial_blocks(self) -> tuple[tuple[int, int, int, int], ...]:
        """``(a, b, r, n)`` per order ``m``: kept rows ``a:b`` (``+m`` then ``-m``, ``n`` each;
        ``n = b - a`` for ``m = 0``) and the rows ``r:r + n`` of a radial weight shared by
        ``+m`` and ``-m`` (``radial_size`` rows, m-major: ``[m=0: l=0..L] [m=1: l=1..L] ...``)."""
        offs, r, out = self.block_offsets, 0, []
        for m in range(self.mmax + 1):
            n = self.degrees(m)
            out.append((offs[m], offs[m + 1], r, n))
            r += n
        return tuple(out)

    @cached_property
    def radial_rows(self) -> tuple[int, ...]:
        """Row of each kept coefficient in a shared radial weight (see :attr:`radial_blocks`)."""
        return tuple(r + i % n for a, b, r, n in self.radial_blocks for i in range(b - a))

    @cached_property
    def kept_index(self) -> tuple[int, ...]:
        """Flat l-major index (see :mod:`orbitgrasp.model.so3`) of each kept coefficient."""
        idx = [sh_index(l, 0) for l in range(self.lmax + 1)]
        for m in range(1, self.mmax + 1):
            idx += [sh_index(l, m) for l in range(m, self.lmax + 1)]
            idx += [sh_index(l, -m) for l in range(m, self.lmax + 1)]
        return tuple(idx)

    @cached_property
    def kept_m(self) -> tuple[int, ...]:
        """Signed order ``m`` of each kept coefficient."""
        out = [0] * (self.lmax + 1)
        for m in range(1, self.mmax + 1):
            out += [m] * self.degrees(m) + [-m] * self.degrees(m)
        return tuple(out)

    @cached_property
    def kept_l(self) -> tuple[int, ...]:
        """Degree ``l`` of each kept coefficient."""
        out = list(range(self.lmax + 1))
        for m in range(1, self.mmax + 1):
            out += list(range(m, self.lmax + 1)) * 2
        return tuple(out)

    def rotation_flops(self, channels: int) -> int:
        """Useful multiply-add FLOPs (x2) of one ``D_kept @ x`` per edge (block-diagonal part)."""
        return 2 * channels * sum(2 * l + 1 for l in self.kept_l)


def edge_wigner(vectors: Tensor, layout: EdgeLayout) -> Tensor:
    """Kept rows of the Wigner matrix of each edge frame.

    ``(E, 3) -> (E, kept, K)`` in the dtype of ``vectors``: row ``i`` is row
    ``kept_index[i]`` of ``wigner_D(edge_frames(v), lmax)``. Zero vectors are the caller's
    error (their frame is undefined). Property: for ``g`` in SO(3),
    ``D_kept(g v) D(g) = Z D_kept(v)`` with ``Z`` a rotation about z acting on the kept
    coefficients (a 2D rotation by ``m * angle`` on each ``(+m, -m)`` pair).
    """
    frames = edge_frames(vectors)
    d = wigner_D(frames, layout.lmax)
    idx = torch.tensor(layout.kept_index, device=vectors.device)
    return d.index_select(-2, idx).contiguous()
