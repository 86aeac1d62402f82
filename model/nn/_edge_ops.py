"""The two ends of the attention's per-edge work, with hand-written backward passes.

:func:`edge_messages` gathers the source and target features of each edge and rotates
them into the edge frame; :func:`edge_aggregate` rotates per-edge values back to the
global frame and sums them into their targets. Shapes (see :mod:`._layout`): node
features ``(N, K, C)``, l-major, global frame; edge features ``(E, kept, C)``, m-major,
edge frame; ``wigner`` ``(E, kept, K)`` (:func:`~._layout.edge_wigner`, constant: no
gradient flows into it).

Their backward passes keep only the indices and the Wigner rows. They are written out
because autograd's are slow on this CPU: the backward of two gathers followed by a
``cat`` scatters strided halves of the gradient (8.4 against 1.5 ms per half on a
4,160-edge ``l3m2`` chunk, 2 threads), and the backward of ``bmm`` with a constant
first operand took 7 ms where the product itself takes 1.5 ms. Every function gives
the same values with and without gradients (``gradcheck`` in float64 in the tests).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["edge_aggregate", "edge_messages"]


class _EdgeMessages(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x_src: Tensor, x_dst: Tensor, src: Tensor, dst: Tensor, wigner: Tensor) -> Tensor:
        ctx.save_for_backward(src, dst, wigner)
        ctx.same = x_src is x_dst
        ctx.shapes = (x_src.shape, x_dst.shape)
        return _messages(x_src, x_dst, src, dst, wigner)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor | None, Tensor | None, None, None, None]:
        src, dst, wigner = ctx.saved_tensors
        g = torch.bmm(wigner.transpose(1, 2), g)  # (E, K, 2C): back to the global frame
        c = g.shape[-1] // 2
        g_src, g_dst = g[..., :c].contiguous(), g[..., c:].contiguous()
        shape_src, shape_dst = ctx.shapes
        if ctx.same:  # one node set: both halves go into one gradient
            gx = g.new_zeros(shape_src).index_add_(0, src, g_src).index_add_(0, dst, g_dst)
            return gx, None, None, None, None
        gs = g.new_zeros(shape_src).index_add_(0, src, g_src) if ctx.needs_input_grad[0] else None
        gd = g.new_zeros(shape_dst).index_add_(0, dst, g_dst) if ctx.needs_input_grad[1] else None
        return gs, gd, None, None, None


def _messages(x_src: Tensor, x_dst: Tensor, src: Tensor, dst: Tensor, wigner: Tensor) -> Tensor:
    return torch.bmm(wigner, torch.cat([x_src.index_select(0, src), x_dst.index_select(0, dst)], dim=-1))


def edge_messages(x_src: Tensor, x_dst: Tensor, src: Tensor, dst: Tensor, wigner: Tensor) -> Tensor:
    """``D_e [x_src[src_e] | x_dst[dst_e]]`` for every edge: ``(E, kept, 2C)``.

    ``x_src`` ``(N_s, K, C)``, ``x_dst`` ``(N_d, K, C)`` (the same tensor for a block within
    one level), ``src``/``dst`` ``(E,)`` row indices, ``wigner`` ``(E, kept, K)``, all in
    one dtype.
    """
    if torch.is_grad_enabled() and (x_src.requires_grad or x_dst.requires_grad):
        return _EdgeMessages.apply(x_src, x_dst, src, dst, wigner)
    return _messages(x_src, x_dst, src, dst, wigner)


class _EdgeAggregate(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor, wigner: Tensor, index: Tensor, num_targets: int, out_dtype: torch.dtype) -> Tensor:
        ctx.save_for_backward(wigner, index)
        ctx.dtype = values.dtype
        return _aggregate(values, wigner, index, num_targets, out_dtype)

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, None, None, None, None]:
        wigner, index = ctx.saved_tensors
        g_edges = g.index_select(0, index).to(ctx.dtype)  # (E, K, C)
        return torch.bmm(wigner, g_edges), None, None, None, None


def _aggregate(values: Tensor, wigner: Tensor, index: Tensor, num_targets: int, out_dtype: torch.dtype) -> Tensor:
    out = torch.bmm(wigner.transpose(1, 2), values).to(out_dtype)  # (E, K, C)
    return out.new_zeros(num_targets, *out.shape[1:]).index_add_(0, index, out)


def edge_aggregate(
    values: Tensor, wigner: Tensor, index: Tensor, num_targets: int, out_dtype: torch.dtype
) -> Tensor:
    """``sum_{e: index_e = i} D_e^T values_e`` for each target ``i``: ``(num_targets, K, C)``.

    ``values`` ``(E, kept, C)`` and ``wigner`` ``(E, kept, K)`` in one dtype; the sum is
    accumulated in ``out_dtype`` (float32 for bf16 edges).
    """
    if torch.is_grad_enabled() and values.requires_grad:
        return _EdgeAggregate.apply(values, wigner, index, num_targets, out_dtype)
    return _aggregate(values, wigner, index, num_targets, out_dtype)
