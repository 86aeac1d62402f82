"""Pointwise activations on the sphere and the separable S^2 activation.

Separable S^2 activation (EquiFormerV2): the ``l = 0`` output is ``SiLU`` of a separate
invariant input (the gate scalars, ``(..., C)``); the ``l > 0`` outputs come from
``from_grid(sigma(to_grid(x)))`` (:class:`S2Grid`): the function
``f(u) = sum_lm x_lm Y_lm(u)`` is evaluated on the grid, passed through ``sigma``
pointwise and projected back. ``x``: ``(..., n, C)`` in the layout of the grid (node:
all ``(L+1)^2`` coefficients, global frame; edge: the kept ``|m| <= M`` coefficients,
edge frame, m-major). Index 0 is ``(l, m) = (0, 0)`` in both layouts.

``sigma``:
- ``"quadratic"``: ``f / 2 + f^2 / 4`` (SiLU's Taylor series to second order). A
  polynomial, so with the grid of :func:`exact_grid_shape` (order 2) the projection is
  exact and the layer is exactly equivariant (float64 to rounding). The default.
- ``"silu"``: as in EquiFormerV2. Not band-limited: equivariant only up to the grid's
  aliasing error, which falls with the grid order (measured for one layer on unit-variance
  coefficients, L = 3: 4e-1 on a 4 x 7 grid, 8e-3 on 8 x 15, 3e-5 on 16 x 31; for the
  whole untrained ``cpu-l2m2`` network on 800 points, float64: 4.5e-3).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._grid import S2Grid

__all__ = [
    "ACTIVATIONS",
    "SeparableS2Activation",
    "SmoothLeakyReLU",
    "grid_activation",
    "grid_block_rows",
    "grid_mlp",
    "grid_projection",
    "prescale",
    "prescaled_activation",
]

ACTIVATIONS = ("quadratic", "silu")


def grid_activation(x: Tensor, kind: str) -> Tensor:
    """``sigma`` of the module doc, pointwise."""
    if kind == "quadratic":
        return x * (0.5 + 0.25 * x)
    if kind == "silu":
        return F.silu(x)
    raise ValueError(f"unknown grid activation {kind!r}; choose one of {ACTIVATIONS}")


def prescale(kind: str) -> float:
    """Factor folded into the matrix before ``sigma`` (see :func:`prescaled_activation`)."""
    return 0.5 if kind == "quadratic" else 1.0


class _PrescaledQuadratic(torch.autograd.Function):
    """``v + v^2`` with a one-pass backward ``g (1 + 2 v)`` (autograd's addcmul needs four)."""

    @staticmethod
    def forward(ctx, v: Tensor) -> Tensor:
        ctx.save_for_backward(v)
        return torch.addcmul(v, v, v)

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        (v,) = ctx.saved_tensors
        return torch.addcmul(g, g, v, value=2.0)


def prescaled_activation(v: Tensor, kind: str) -> Tensor:
    """``sigma(x)`` given ``v = prescale(kind) * x``: for ``quadratic``, ``x/2 + x^2/4 = v + v^2``
    (one fused ``addcmul``, custom backward); for ``silu``, ``silu(v)``."""
    if kind == "quadratic":
        return _PrescaledQuadratic.apply(v) if v.requires_grad else torch.addcmul(v, v, v)
    return grid_activation(v, kind)


#: Bytes of one block of sphere-grid values: the grid maps and activations run block by block
#: over the leading rows so that each block's ``(rows, G, C)`` grid tensor stays in the
#: 2 MiB per-core L2 cache of the project's CPU. On a 4,160-edge chunk of ``l3m2`` (grid
#: ``35 x 64``) this took the edge activation's forward from 7.4 to 5.8 ms and its backward
#: from 30 to 10 ms (2 threads): the same arithmetic, without the trips to memory.
GRID_BLOCK_BYTES = 2 << 20


def grid_block_rows(grid_points: int, channels: int, like: Tensor) -> int:
    """Leading rows per block so that ``(rows, grid_points, channels)`` in ``like``'s dtype fits
    :data:`GRID_BLOCK_BYTES`; on a GPU, where a block is a kernel launch and not a cache's
    worth, every row in one block."""
    if like.device.type != "cpu":
        return 1 << 62
    return max(1, GRID_BLOCK_BYTES // max(1, grid_points * channels * like.element_size()))


def _row_blocks(rows: int, step: int):
    return ((a, min(a + step, rows)) for a in range(0, rows, step))


class _GridProjection(torch.autograd.Function):
    """``from_g @ sigma(to_g @ h)`` that saves only ``h``: the ``(..., G, C)`` grid values are
    recomputed in the backward pass (block by block, like the forward) instead of being stored."""

    @staticmethod
    def forward(ctx, h: Tensor, to_g: Tensor, from_g: Tensor, kind: str, rows: int | None) -> Tensor:
        ctx.save_for_backward(h, to_g, from_g)
        ctx.kind, ctx.rows = kind, rows
        return _grid_projection_values(h, to_g, from_g, kind, rows)

    @staticmethod
    def backward(ctx, gy: Tensor) -> tuple[Tensor | None, None, None, None, None]:
        h, to_g, from_g = ctx.saved_tensors
        gd = to_g.dtype
        h3, gy3 = _rows3(h), _rows3(gy)
        gh = h.new_empty(h.shape)  # contiguous, so that gh3 is a view
        gh3 = _rows3(gh)
        step = ctx.rows or grid_block_rows(to_g.shape[0], h3.shape[-1], to_g)
        for a, b in _row_blocks(h3.shape[0], step):
            v = torch.matmul(to_g, h3[a:b].to(gd))
            u = _times_derivative_(torch.matmul(from_g.transpose(0, 1), gy3[a:b].to(gd)), v, ctx.kind)
            gh3[a:b] = torch.matmul(to_g.transpose(0, 1), u)
        return gh, None, None, None, None


def _rows3(x: Tensor) -> Tensor:
    """``(..., n, C)`` as ``(rows, n, C)``."""
    return x.reshape(-1, *x.shape[-2:])


def _times_derivative_(u: Tensor, v: Tensor, kind: str) -> Tensor:
    """``u * sigma'(v)`` in place in ``u`` (``v`` is overwritten for ``silu``), for the
    prescaled ``sigma`` of :func:`prescaled_activation`."""
    if kind == "quadratic":  # d(v + v^2) = (1 + 2 v) dv
        return u.addcmul_(u, v, value=2.0)
    s = torch.sigmoid(v)  # silu'(v) = s (1 + v (1 - s))
    return u.mul_(s.mul_(v.mul_(1.0 - s).add_(1.0)))


class _GridMLP(torch.autograd.Function):
    """``from_g @ sigma(sigma(to_g @ y) @ w)`` that saves only ``y`` and ``w``; the two
    ``(..., G, C)`` grid tensors are recomputed in the backward pass, block by block."""

    @staticmethod
    def forward(ctx, y: Tensor, to_g: Tensor, from_g: Tensor, w: Tensor, kind: str, rows: int | None) -> Tensor:
        ctx.save_for_backward(y, to_g, from_g, w)
        ctx.kind, ctx.rows = kind, rows
        return _grid_mlp_values(y, to_g, from_g, w, kind, rows)

    @staticmethod
    def backward(ctx, gz: Tensor) -> tuple[Tensor, None, None, Tensor | None, None, None]:
        y, to_g, from_g, w = ctx.saved_tensors
        kind = ctx.kind
        y3, gz3 = _rows3(y), _rows3(gz)
        c = w.shape[0]
        # the weight gradient sums over every block: accumulated in float32 at least
        acc = torch.promote_types(w.dtype, torch.float32)
        dw = w.new_zeros(w.shape, dtype=acc) if ctx.needs_input_grad[3] else None
        gy = y.new_empty(y.shape)
        gy3 = _rows3(gy)
        step = ctx.rows or grid_block_rows(max(to_g.shape[0], c), c, y)
        for a, b in _row_blocks(y3.shape[0], step):
            v1 = torch.matmul(to_g, y3[a:b])
            g1 = prescaled_activation(v1, kind)  # out of place: v1 is needed below
            u = _times_derivative_(torch.matmul(from_g.transpose(0, 1), gz3[a:b]), torch.matmul(g1, w), kind)
            if dw is not None:
                part = g1.reshape(-1, c).transpose(0, 1) @ u.reshape(-1, u.shape[-1])
                dw += part if part.dtype == acc else part.to(acc)
            u = _times_derivative_(torch.matmul(u, w.transpose(0, 1)), v1, kind)
            gy3[a:b] = torch.matmul(to_g.transpose(0, 1), u)
        return gy, None, None, (dw.to(w.dtype) if dw is not None else None), None, None


def grid_mlp(
    y: Tensor, to_g: Tensor, from_g: Tensor, w: Tensor, kind: str, *, block_rows: int | None = None
) -> Tensor:
    """``from_g @ sigma(sigma(to_g @ y) @ w)`` for ``y`` ``(..., n, C)``, ``to_g`` ``(G, n)`` and
    ``w`` ``(C, C)`` prescaled (see :func:`prescaled_activation`), ``from_g`` ``(n, G)``; with
    gradients only ``y`` and ``w`` are kept for the backward pass. Computed in blocks of
    ``block_rows`` leading rows (default: :func:`grid_block_rows`), forward and backward.
    """
    if torch.is_grad_enabled() and (y.requires_grad or w.requires_grad):
        return _GridMLP.apply(y, to_g, from_g, w, kind, block_rows)
    return _grid_mlp_values(y, to_g, from_g, w, kind, block_rows)


def _act_(v: Tensor, kind: str) -> Tensor:
    return v.addcmul_(v, v) if kind == "quadratic" else F.silu(v, inplace=True)


def _grid_projection_values(
    h: Tensor, to_g: Tensor, from_g: Tensor, kind: str, rows: int | None = None
) -> Tensor:
    gd = to_g.dtype
    h3 = _rows3(h)
    out = h.new_empty(*h.shape[:-2], from_g.shape[0], h.shape[-1], dtype=gd)
    out3 = _rows3(out)  # a view: the returned tensor is the base, which callers may edit in place
    step = rows or grid_block_rows(to_g.shape[0], h3.shape[-1], to_g)
    for a, b in _row_blocks(h3.shape[0], step):
        torch.matmul(from_g, _act_(torch.matmul(to_g, h3[a:b].to(gd)), kind), out=out3[a:b])
    return out


def _grid_mlp_values(
    y: Tensor, to_g: Tensor, from_g: Tensor, w: Tensor, kind: str, rows: int | None = None
) -> Tensor:
    y3 = _rows3(y)
    out = y.new_empty(*y.shape[:-2], from_g.shape[0], w.shape[1])
    out3 = _rows3(out)
    step = rows or grid_block_rows(max(to_g.shape[0], w.shape[0]), w.shape[0], y)
    for a, b in _row_blocks(y3.shape[0], step):
        v = _act_(torch.matmul(_act_(torch.matmul(to_g, y3[a:b]), kind), w), kind)
        torch.matmul(from_g, v, out=out3[a:b])
    return out


def grid_projection(
    h: Tensor, to_g: Tensor, from_g: Tensor, kind: str, *, block_rows: int | None = None
) -> Tensor:
    """``from_g @ sigma(to_g @ h)`` for ``h`` ``(..., n, C)``, ``to_g`` ``(G, n)`` (prescaled,
    see :func:`prescaled_activation`), ``from_g`` ``(n_out, G)``; in ``to_g``'s dtype.

    With gradients it keeps only ``h`` for the backward pass (the grid values, ``G / n``
    times larger and in float32, are recomputed), which is what bounds the training
    memory of the edge activations. Computed in blocks of ``block_rows`` leading rows
    (default: :func:`grid_block_rows`), forward and backward.
    """
    if torch.is_grad_enabled() and h.requires_grad:
        return _GridProjection.apply(h, to_g, from_g, kind, block_rows)
    return _grid_projection_values(h, to_g, from_g, kind, block_rows)


class SmoothLeakyReLU(nn.Module):
    """``((1 + a) / 2) x + ((1 - a) / 2) x (2 sigmoid(x) - 1)``, on invariant features."""

    def __init__(self, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.alpha = negative_slope

    def forward(self, x: Tensor) -> Tensor:
        a = self.alpha
        return x * ((1 + a) / 2 + (1 - a) / 2 * (2 * torch.sigmoid(x) - 1))

    def extra_repr(self) -> str:
        return f"negative_slope={self.alpha}"


class SeparableS2Activation(nn.Module):
    """``(x (..., n, C), gates (..., C)) -> (..., n, C)``; see the module doc."""

    def __init__(
        self, lmax: int, mmax: int, channels: int, *, activation: str, grid_order: int, edge: bool
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown grid activation {activation!r}; choose one of {ACTIVATIONS}")
        self.lmax, self.mmax, self.channels, self.activation = lmax, mmax, channels, activation
        self.grid = S2Grid(lmax, mmax, grid_order, edge=edge)

    def forward(self, x: Tensor, gates: Tensor) -> Tensor:
        to_g, from_rest = self.prepared(x.dtype)
        g = prescaled_activation(torch.matmul(to_g, x), self.activation)
        rest = torch.matmul(from_rest, g)
        return torch.cat([F.silu(gates).unsqueeze(-2), rest], dim=-2)

    def prepared(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """``(prescale * to_grid, from_grid without the l = 0 row)`` in ``dtype``."""
        to_g, from_g = self.grid.matrices(
            torch.float64 if dtype == torch.float64 else torch.float32
        )
        return (to_g * prescale(self.activation)).to(dtype), from_g[1:].contiguous().to(dtype)

    def extra_repr(self) -> str:
        return (
            f"lmax={self.lmax}, mmax={self.mmax}, channels={self.channels}, sigma={self.activation}"
        )
