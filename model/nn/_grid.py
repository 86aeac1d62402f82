"""Sphere grids: exact quadrature for band-limited products, and the SH <-> grid maps.

A grid is Gauss-Legendre in ``z = cos(theta)`` (``n_theta`` nodes) times uniform in
``phi`` (``n_phi`` nodes), weights ``w_i * 2 pi / n_phi``. It integrates exactly every
function whose ``z``-part is a polynomial of degree ``<= 2 n_theta - 1`` and whose
``phi``-frequencies are ``< n_phi``.

An activation ``sigma`` applied on the grid is ``from_grid(sigma(to_grid(x)))`` with
``to_grid = Y(grid)`` ``(G, n)`` and ``from_grid = Y(grid)^T diag(w)`` ``(n, G)``, over a
set of ``n`` coefficients (all ``K = (L+1)^2`` in l-major order, or the kept ``|m| <= M``
coefficients of an edge frame in the m-major order of :class:`EdgeLayout`). For a
polynomial ``sigma`` of degree ``p`` of a function of degree ``L`` and orders ``|m| <= M``,
the integrand of the projection has ``z``-degree ``(p + 1) L`` and frequency ``(p + 1) M``:
:func:`exact_grid_shape` sizes the grid so that projection is the exact ``L^2``
projection. Then the activation commutes exactly with rotations (all of SO(3) for
``M = L``; rotations about z for an edge frame with ``M < L``, which is all an edge
frame needs). For a non-polynomial ``sigma`` (SiLU) no finite grid is exact: the
aliasing error falls with the grid order (measured in the tests and the notes).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor, nn

from ..so3 import spherical_harmonics
from ._layout import EdgeLayout

__all__ = ["S2Grid", "exact_grid_shape"]


def exact_grid_shape(lmax: int, mmax: int, order: int) -> tuple[int, int]:
    """``(n_theta, n_phi)`` exact for ``sigma`` of polynomial degree ``order`` (see module doc)."""
    if order < 1:
        raise ValueError(f"grid order must be >= 1, got {order}")
    z_degree = (order + 1) * lmax
    n_theta = max(1, math.ceil((z_degree + 1) / 2))
    n_phi = (order + 1) * mmax + 1
    return n_theta, n_phi


@lru_cache(maxsize=32)
def _grid_matrices(
    lmax: int, mmax: int, n_theta: int, n_phi: int, edge: bool
) -> tuple[Tensor, Tensor]:
    """float64 ``to_grid (G, n)`` and ``from_grid (n, G)``."""
    z, w = np.polynomial.legendre.leggauss(n_theta)
    z = torch.tensor(z, dtype=torch.float64)
    w = torch.tensor(w, dtype=torch.float64)
    phi = torch.arange(n_phi, dtype=torch.float64) * (2.0 * math.pi / n_phi)
    s = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    pts = torch.stack(
        [
            s[:, None] * torch.cos(phi)[None],
            s[:, None] * torch.sin(phi)[None],
            z[:, None].expand(-1, n_phi),
        ],
        dim=-1,
    ).reshape(-1, 3)
    weights = (w[:, None] * (2.0 * math.pi / n_phi)).expand(-1, n_phi).reshape(-1)
    y = spherical_harmonics(pts, lmax, normalize=False)  # (G, K)
    if edge:
        y = y[:, list(EdgeLayout(lmax, mmax).kept_index)]
    return y.contiguous(), (y.T * weights).contiguous()


class S2Grid(nn.Module):
    """SH coefficients <-> values on a sphere grid, for node (``edge=False``) or edge layouts.

    ``to_grid``: ``(..., n, C) -> (..., G, C)``; ``from_grid``: ``(..., G, C) -> (..., n, C)``.
    ``n = (lmax + 1) ** 2`` (node, ``mmax`` must equal ``lmax``) or the kept count of
    :class:`EdgeLayout` (edge). ``order``: the polynomial degree the grid is exact for.
    Buffers are not saved with the weights (they are recomputed from the config).
    """

    def __init__(self, lmax: int, mmax: int, order: int, *, edge: bool) -> None:
        super().__init__()
        if not edge and mmax != lmax:
            raise ValueError("a node grid covers all orders: mmax must equal lmax")
        self.lmax, self.mmax, self.order, self.edge = lmax, mmax, order, edge
        self.n_theta, self.n_phi = exact_grid_shape(lmax, mmax, order)
        to_g, from_g = _grid_matrices(lmax, mmax, self.n_theta, self.n_phi, edge)
        # float64 masters, kept float64 by ``_apply`` (``.float()``/``.to(bf16)`` must not
        # round the quadrature); :meth:`matrices` casts per call (they are tiny).
        self.register_buffer("to_matrix", to_g.clone(), persistent=False)
        self.register_buffer("from_matrix", from_g.clone(), persistent=False)

    @property
    def num_points(self) -> int:
        return self.n_theta * self.n_phi

    @property
    def num_coefficients(self) -> int:
        return self.to_matrix.shape[1]

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        dev = self.to_matrix.device
        to_g, from_g = _grid_matrices(self.lmax, self.mmax, self.n_theta, self.n_phi, self.edge)
        self.to_matrix = to_g.to(dev)
        self.from_matrix = from_g.to(dev)
        return self

    def matrices(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``(to_grid, from_grid)`` in ``dtype``."""
        return self.to_matrix.to(dtype), self.from_matrix.to(dtype)

    def extra_repr(self) -> str:
        kind = "edge" if self.edge else "node"
        return (
            f"lmax={self.lmax}, mmax={self.mmax}, {kind}, exact for degree {self.order}, "
            f"grid={self.n_theta}x{self.n_phi}"
        )
