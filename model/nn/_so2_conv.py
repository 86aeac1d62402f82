"""The SO(2) (eSCN) convolution: an SO(2)-equivariant linear map in the edge frame.

Input ``x`` ``(E, kept, C_in)``: edge features already rotated into each edge's frame
(edge direction on +z), kept orders ``|m| <= mmax``, m-major layout of
:class:`EdgeLayout`. Under a rotation about z by ``a``, the pair ``(x_{+m}, x_{-m})`` of
every degree turns by ``m a``: it behaves as the complex number ``x_{+m} + i x_{-m}``
times ``e^{i m a}``. The most general linear map that commutes with this is, per
``m``, a complex matrix ``W_m = W_r + i W_i`` mixing all ``(l, c)`` with ``l >= m``:

    m = 0:  y_0 = x_0 W_0 + b                     (real, any shape; also emits extra invariants)
    m > 0:  [y_+, y_-] = [x_+, x_-] [[W_r, W_i], [-W_i, W_r]]

Each ``m`` is one dense matmul over a contiguous slice (``x[:, a:b].reshape(E, -1)`` is a
strided view, no copy); the ``2 x 2`` real block form fuses the four real products into
one call. Optional per-edge radial weights multiply ``x`` first: ``(E, kept, C_in)``, or
from a :class:`RadialLayer` in the compact form ``(E, radial_size, C_in)`` that ``+m`` and
``-m`` share (:attr:`EdgeLayout.radial_rows`), broadcast over the pair. Output:
``(E, kept, C_out)`` and the extra ``m = 0`` invariants ``(E, extra)``.

Cost per edge: ``2 (L+1) C_in ((L+1) C_out + extra) + sum_{m>0} 8 (L+1-m)^2 C_in C_out``
FLOPs, against ``2 kept^2 C_in C_out`` for a dense map on the kept coefficients.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ._layout import EdgeLayout

__all__ = ["RadialLayer", "SO2Convolution"]


class RadialLayer(NamedTuple):
    """The last linear layer of a radial MLP, applied inside :class:`SO2Convolution`:
    ``radial = hidden @ weight.T + bias``, the compact radial weights viewed as
    ``(E, radial_size, C_in)`` (one row per ``(|m|, l)``, shared by ``+m`` and ``-m``; a
    third fewer than the kept coefficients at ``lmax = mmax = 2``). With gradients only
    ``hidden`` ``(E, H)`` is kept, not the radial weights."""

    hidden: Tensor
    weight: Tensor
    bias: Tensor

    def values(self) -> Tensor:
        """The compact radial weights, flat: ``(E, radial_size * C_in)``."""
        return torch.addmm(self.bias, self.hidden, self.weight.transpose(0, 1))


def _times_compact_radial(x: Tensor, radial: Tensor, layout: EdgeLayout, *, inplace: bool = False) -> Tensor:
    """``x * radial`` for ``x`` ``(E, kept, C)`` and compact ``radial`` ``(E, radial_size * C)``
    (or ``(E, radial_size, C)``), each compact row applied to its ``+m`` and ``-m`` rows;
    into ``x`` with ``inplace``."""
    e, c = x.shape[0], x.shape[-1]
    r = radial.view(e, -1, c)
    out = x if inplace else torch.empty_like(x)
    for a, b, ra, n in layout.radial_blocks:
        pairs = (b - a) // n
        torch.mul(
            x[:, a:b].view(e, pairs, n, c), r[:, None, ra : ra + n], out=out[:, a:b].view(e, pairs, n, c)
        )
    return out


def _compact_radial_grad(g: Tensor, x: Tensor, layout: EdgeLayout) -> Tensor:
    """Gradient of the compact radial weights ``(E, radial_size * C)`` from that of the
    product ``g`` ``(E, kept, C)``: ``g * x`` summed over each ``(+m, -m)`` pair."""
    e, c = x.shape[0], x.shape[-1]
    out = x.new_empty(e, layout.radial_size, c)
    for a, b, ra, n in layout.radial_blocks:
        o = out[:, ra : ra + n]
        torch.mul(g[:, a : a + n], x[:, a : a + n], out=o)
        if b - a > n:
            o.addcmul_(g[:, a + n : b], x[:, a + n : b])
    return out.view(e, -1)


class _SO2Function(torch.autograd.Function):
    """``SO2Convolution`` of ``x``, of ``x * radial`` or of ``x`` times the compact
    ``layer.values()`` with a hand-written backward pass (which of the three: by the
    number of radial arguments, 0, 1 or 3).

    It keeps ``x`` and ``radial`` (or the radial layer's input) but not their product
    (recomputed in the backward pass: one elementwise pass, against a stored copy of
    ``(E, kept, C_in)``), and it writes each order's matmul straight into its rows of the
    output (forward) and of the input gradient (backward), where autograd would keep
    per-order slices and concatenate them.
    """

    @staticmethod
    def forward(ctx, conv: SO2Convolution, x: Tensor, bias: Tensor | None, n_weights: int, *rest: Tensor):
        weights, radial_args = list(rest[:n_weights]), rest[n_weights:]
        ctx.conv, ctx.n_weights, ctx.has_bias = conv, n_weights, bias is not None
        ctx.save_for_backward(x, *weights, *radial_args)
        return conv._blocks(_times_radial(x, radial_args, conv.layout), weights, bias)

    @staticmethod
    def backward(ctx, gy: Tensor | None, gextra: Tensor | None):
        x, *rest = ctx.saved_tensors
        weights, radial_args = rest[: ctx.n_weights], rest[ctx.n_weights :]
        conv: SO2Convolution = ctx.conv
        e, n0, c_out = x.shape[0], conv.lmax + 1, conv.out_channels
        offs = conv.layout.block_offsets
        compact = len(radial_args) == 3
        radial = RadialLayer(*radial_args).values() if compact else radial_args[0] if radial_args else None
        xr = _times_radial(x, radial_args, conv.layout, radial)
        if gy is None:
            gy = x.new_zeros(e, x.shape[1], c_out)
        g0 = gy[:, :n0].reshape(e, -1)
        if conv.extra:
            g0 = torch.cat([g0, gextra if gextra is not None else g0.new_zeros(e, conv.extra)], 1)
        gxr = torch.empty_like(x)
        grads = []
        for i, w in enumerate(weights):
            a, b = offs[i], offs[i + 1]
            gi = g0 if i == 0 else gy[:, a:b].reshape(e, -1)
            grads.append(xr[:, a:b].reshape(e, -1).transpose(0, 1) @ gi)
            torch.mm(gi, w.transpose(0, 1), out=gxr[:, a:b].view(e, -1))
        gbias = g0.sum(0) if ctx.has_bias else None
        if radial is None:
            return None, gxr, gbias, None, *grads
        if not compact:  # the radial weights themselves
            g_radial = gxr * x
            return None, gxr.mul_(radial), gbias, None, *grads, g_radial
        g_radial = _compact_radial_grad(gxr, x, conv.layout)
        gx = _times_compact_radial(gxr, radial, conv.layout, inplace=True)
        hidden, weight, _ = radial_args  # a RadialLayer
        g_hidden = g_radial @ weight
        return None, gx, gbias, None, *grads, g_hidden, g_radial.transpose(0, 1) @ hidden, g_radial.sum(0)


def _times_radial(
    x: Tensor, args: tuple[Tensor, ...], layout: EdgeLayout, radial: Tensor | None = None
) -> Tensor:
    """``x`` times the radial weights given as ``()`` (none: ``x`` itself), ``(radial,)``
    ``(E, kept, C_in)`` or a RadialLayer's fields (compact; ``radial``: its values if
    already computed). A new tensor unless there are none."""
    if not args:
        return x
    if len(args) == 1:
        return x * args[0]
    values = RadialLayer(*args).values() if radial is None else radial
    return _times_compact_radial(x, values, layout)


class SO2Convolution(nn.Module):
    """See the module doc."""

    def __init__(
        self,
        lmax: int,
        mmax: int,
        in_channels: int,
        out_channels: int,
        *,
        extra_m0_channels: int = 0,
        bias: bool = True,
    ) -> None:
        super().__init__()
        self.layout = EdgeLayout(lmax, mmax)
        self.lmax, self.mmax = lmax, mmax
        self.in_channels, self.out_channels, self.extra = (
            in_channels,
            out_channels,
            extra_m0_channels,
        )
        n0 = lmax + 1
        b0 = 1.0 / math.sqrt(n0 * in_channels)
        self.weight_m0 = nn.Parameter(
            torch.empty(n0 * in_channels, n0 * out_channels + extra_m0_channels).uniform_(-b0, b0)
        )
        self.bias_m0 = (
            nn.Parameter(torch.zeros(n0 * out_channels + extra_m0_channels)) if bias else None
        )
        self.weight_real = nn.ParameterList()
        self.weight_imag = nn.ParameterList()
        for m in range(1, mmax + 1):
            n = self.layout.degrees(m)
            bm = 1.0 / math.sqrt(2 * n * in_channels)
            self.weight_real.append(
                nn.Parameter(torch.empty(n * in_channels, n * out_channels).uniform_(-bm, bm))
            )
            self.weight_imag.append(
                nn.Parameter(torch.empty(n * in_channels, n * out_channels).uniform_(-bm, bm))
            )

    def fused_weights(self, dtype: torch.dtype) -> list[Tensor]:
        """Per-``m`` matmul operands (built once per forward, reused over edge chunks)."""
        out = [self.weight_m0.to(dtype)]
        for wr, wi in zip(self.weight_real, self.weight_imag):
            wr, wi = wr.to(dtype), wi.to(dtype)
            out.append(torch.cat([torch.cat([wr, wi], 1), torch.cat([-wi, wr], 1)], 0))
        return out

    def forward(
        self,
        x: Tensor,
        radial: Tensor | RadialLayer | None = None,
        weights: list[Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``(E, kept, C_in)`` -> ``((E, kept, C_out), (E, extra))``.

        ``radial``: per-edge weights ``(E, kept, C_in)`` multiplying ``x`` first, or the
        :class:`RadialLayer` that makes them in the compact form (then, with gradients,
        they are never stored).
        Without gradients ``x`` is overwritten by the product.
        """
        if weights is None:
            weights = self.fused_weights(x.dtype)
        bias = self.bias_m0.to(x.dtype) if self.bias_m0 is not None else None
        if torch.is_grad_enabled():
            args = () if radial is None else tuple(radial) if isinstance(radial, RadialLayer) else (radial,)
            return _SO2Function.apply(self, x, bias, len(weights), *weights, *args)
        if isinstance(radial, RadialLayer):
            x = _times_compact_radial(x, radial.values(), self.layout, inplace=True)
        elif radial is not None:
            x = x.mul_(radial)
        return self._blocks(x, weights, bias)

    def _blocks(self, x: Tensor, weights: list[Tensor], bias: Tensor | None) -> tuple[Tensor, Tensor]:
        """The per-order matmuls, each written into its rows of ``y`` (no autograd: its callers
        run it without gradients or inside :class:`_SO2Function`)."""
        e = x.shape[0]
        offs = self.layout.block_offsets
        n0 = self.lmax + 1
        y = x.new_empty(e, x.shape[1], self.out_channels)
        x0 = x[:, : offs[1]].reshape(e, -1)
        if self.extra:
            y0 = torch.addmm(bias, x0, weights[0]) if bias is not None else x0 @ weights[0]
            y[:, :n0] = y0[:, : n0 * self.out_channels].view(e, n0, -1)
            extra = y0[:, n0 * self.out_channels :]
        else:
            out0 = y[:, :n0].view(e, -1)
            if bias is not None:
                torch.addmm(bias, x0, weights[0], out=out0)
            else:
                torch.mm(x0, weights[0], out=out0)
            extra = x.new_empty(e, 0)
        for i, w in enumerate(weights[1:], start=1):
            torch.mm(x[:, offs[i] : offs[i + 1]].reshape(e, -1), w, out=y[:, offs[i] : offs[i + 1]].view(e, -1))
        return y, extra

    def flops(self, edges: int) -> int:
        """Matmul FLOPs of one forward over ``edges`` edges (structured, as computed)."""
        n0 = self.lmax + 1
        f = 2 * n0 * self.in_channels * (n0 * self.out_channels + self.extra)
        for m in range(1, self.mmax + 1):
            n = self.layout.degrees(m)
            f += 8 * n * n * self.in_channels * self.out_channels
        return edges * f

    def extra_repr(self) -> str:
        return (
            f"lmax={self.lmax}, mmax={self.mmax}, in_channels={self.in_channels}, "
            f"out_channels={self.out_channels}, extra_m0_channels={self.extra}"
        )
