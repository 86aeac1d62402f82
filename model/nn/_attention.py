"""Equivariant graph attention (EquiFormerV2), computed edge chunk by edge chunk.

Inputs: source node features ``(N_s, K, C)`` and target node features ``(N_d, K, C)``
(global frame, l-major; the same tensor for a block within one level, different sets
for the U-Net's down- and up-sampling blocks) and an :class:`EdgeSet`. For an edge
``j -> i`` with frame ``D_e = D_kept(p_j - p_i)``:

1. message input ``m_e = D_e [x_j | x_i]`` ``(kept, 2C)`` (edge frame, ``|m| <= mmax``);
2. ``SO2Convolution`` #1 with radial weights ``RadialMLP(GaussianBasis(|v| / r))``, giving
   hidden features ``(kept, H)`` and invariants: ``heads x alpha`` attention features and
   ``H`` gate scalars;
3. attention logits per head: ``a . SmoothLeakyReLU(LayerNorm(alpha features))`` (the
   LayerNorm is EquiFormerV2's *attention re-normalisation*; it acts on invariants, so it
   is equivariant by construction); softmax over the incoming edges of ``i``; dropout;
4. values: separable S^2 activation (edge grid) of the hidden features, then
   ``SO2Convolution`` #2 to ``heads x V`` channels, times the head's attention weight;
5. back to the global frame with ``D_e^T`` ``(K, kept)`` and summed over edges into ``i``;
6. per-degree linear ``heads V -> C_out`` and equivariant dropout.

Every per-edge operation in steps 2-4 commutes with rotations about the edge axis,
which is the only freedom left by the edge frame, so the layer is SO(3)-equivariant.
Edges are processed in dst-aligned chunks (``EdgeSet.chunks``): the softmax of a target
only involves its own edges, so chunks are exact, memory stays bounded and in cache.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from ._activation import SeparableS2Activation, SmoothLeakyReLU, grid_projection
from ._drop import EquivariantDropout, dropout
from ._edge_ops import edge_aggregate, edge_messages
from ._graph import EdgeSet
from ._layout import EdgeLayout, edge_wigner
from ._linear import SO3Linear
from ._radial import GaussianBasis, RadialMLP
from ._so2_conv import RadialLayer, SO2Convolution

__all__ = ["EquivariantGraphAttention"]


#: Largest radial-basis table (edges x basis functions) kept per edge set (64 Mi: 128 MiB in bf16).
RBF_CACHE_ENTRIES = 1 << 26


class EquivariantGraphAttention(nn.Module):
    """``(x_src (N_s, K, C), x_dst (N_d, K, C), edges) -> (N_d, K, C_out)``; see the module doc."""

    def __init__(
        self,
        lmax: int,
        mmax: int,
        channels: int,
        out_channels: int,
        *,
        hidden_channels: int,
        num_heads: int,
        alpha_channels: int,
        value_channels: int,
        edge_channels: int,
        num_radial_basis: int,
        activation: str,
        grid_order: int,
        attention_dropout: float = 0.0,
        projection_dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.layout = EdgeLayout(lmax, mmax)
        self.lmax, self.mmax, self.channels, self.out_channels = lmax, mmax, channels, out_channels
        self.hidden, self.heads, self.alpha_channels, self.value_channels = (
            hidden_channels,
            num_heads,
            alpha_channels,
            value_channels,
        )
        c_in = 2 * channels
        self.rbf = GaussianBasis(num_radial_basis)
        self.radial = RadialMLP(num_radial_basis, edge_channels, self.layout.radial_size * c_in)
        self.conv1 = SO2Convolution(
            lmax,
            mmax,
            c_in,
            hidden_channels,
            extra_m0_channels=num_heads * alpha_channels + hidden_channels,
        )
        self.alpha_norm = nn.LayerNorm(alpha_channels)
        self.alpha_act = SmoothLeakyReLU(0.2)
        self.alpha_dot = nn.Parameter(torch.randn(num_heads, alpha_channels) / alpha_channels**0.5)
        self.attention_dropout = attention_dropout
        self.activation = SeparableS2Activation(
            lmax, mmax, hidden_channels, activation=activation, grid_order=grid_order, edge=True
        )
        self.conv2 = SO2Convolution(
            lmax, mmax, hidden_channels, num_heads * value_channels, bias=False
        )
        self.proj = SO3Linear(lmax, num_heads * value_channels, out_channels)
        self.proj_dropout = EquivariantDropout(projection_dropout)
        #: dtype of the per-edge computation (``None``: the input's). ``torch.bfloat16`` runs the
        #: edge matmuls on AMX; softmax and the sum over edges stay in the input dtype.
        self.edge_dtype: torch.dtype | None = None
        #: dtype of the edge sphere-grid activation (``None``: float32, or float64 for float64 inputs).
        self.grid_dtype: torch.dtype | None = None
        #: recompute each edge chunk in the backward pass (training memory: node features only).
        self.checkpoint = False

    def _prepare(self, dtype: torch.dtype) -> dict:
        """Weights cast (and fused) once per forward, reused by every edge chunk."""
        net = self.radial.net
        last = net[-1]
        gd = torch.float64 if dtype == torch.float64 else (self.grid_dtype or torch.float32)
        act_to, act_from = self.activation.prepared(gd)
        act_from = torch.cat([act_from.new_zeros(1, act_from.shape[1]), act_from], 0)
        return {
            "l1": (net[0].weight.to(dtype), net[0].bias.to(dtype)),
            "n1": (net[1].weight.to(dtype), net[1].bias.to(dtype)),
            "l2": (net[3].weight.to(dtype), net[3].bias.to(dtype)),
            "n2": (net[4].weight.to(dtype), net[4].bias.to(dtype)),
            # last radial layer: compact weights, one row per (|m|, l), shared by +m and -m
            "l3": (last.weight.to(dtype), last.bias.to(dtype)),
            "w1": self.conv1.fused_weights(dtype),
            "w2": self.conv2.fused_weights(dtype),
            "alpha_norm": (self.alpha_norm.weight.to(dtype), self.alpha_norm.bias.to(dtype)),
            "alpha_dot": self.alpha_dot.to(dtype),
            "grid": (act_to, act_from),
        }

    def _radial_weights(self, rbf: Tensor, prep: dict) -> RadialLayer:
        """The radial MLP up to its last layer, which ``conv1`` applies (compact
        ``(E, radial_size * 2C)`` weights that, with gradients, are recomputed rather than
        stored)."""
        h = F.linear(rbf, *prep["l1"])
        h = F.silu(F.layer_norm(h, (h.shape[-1],), *prep["n1"], eps=self.radial.net[1].eps))
        h = F.linear(h, *prep["l2"])
        h = F.silu(F.layer_norm(h, (h.shape[-1],), *prep["n2"], eps=self.radial.net[4].eps))
        return RadialLayer(h, *prep["l3"])

    def forward(self, x_src: Tensor, x_dst: Tensor, edges: EdgeSet) -> Tensor:
        out_dtype = x_dst.dtype
        dtype = self.edge_dtype or out_dtype
        k = x_dst.shape[1]
        hv = self.heads * self.value_channels
        same = x_src is x_dst
        x_dst = x_dst.to(dtype)
        x_src = x_dst if same else x_src.to(dtype)
        prep = self._prepare(dtype)
        pad = edges.padded
        wigner = edges.wigner_for(dtype) if edges.shared else None  # single-use sets: per chunk
        if self.checkpoint and torch.is_grad_enabled():
            # Recompute each chunk in the backward pass: saves only the chunk inputs.
            def run(*a):
                return checkpoint(self._chunk, *a, use_reentrant=False)
        else:
            run = self._chunk
        # The radial basis is shared by the blocks on a shared edge set: stored while small, else
        # per chunk (always per chunk on a single-use set, where storing it would only hold memory).
        rbf_all = None
        if edges.shared and pad.length.shape[0] * self.rbf.num_basis <= RBF_CACHE_ENTRIES:
            rbf_all = edges.cached(
                ("rbf", self.rbf.num_basis, dtype), lambda: self.rbf(pad.length).to(dtype)
            )
        pieces = [
            run(x_src, x_dst, pad, wigner, rbf_all, e0, e1, d0, d1, prep, out_dtype)
            for e0, e1, d0, d1 in pad.chunks
        ]
        agg = (
            torch.cat(pieces, 0) if pieces else x_dst.new_zeros(0, k, hv, dtype=out_dtype)
        )  # chunks tile 0..N_d
        return self.proj_dropout(self.proj(agg))

    def _chunk(self, x_src, x_dst, pad, wigner, rbf_all, e0, e1, d0, d1, prep, out_dtype) -> Tensor:
        """One chunk of padded edges; targets ``d0:d1`` plus the dummy row ``d1 - d0`` (dropped)."""
        src = pad.src[e0:e1]
        dst_local = pad.dst_local[e0:e1]
        if wigner is not None:
            d = wigner[e0:e1]  # (E, kept, K)
        else:
            d = edge_wigner(pad.vectors[e0:e1], self.layout).to(x_dst.dtype)
        e = src.shape[0]
        # 1. gather, rotate into the edge frame (kept orders only).
        msg = edge_messages(x_src, x_dst, src, dst_local.clamp_max(d1 - d0 - 1) + d0, d)  # (E, kept, 2C)
        # 2. SO(2) convolution with radial weights.
        rbf = rbf_all[e0:e1] if rbf_all is not None else self.rbf(pad.length[e0:e1]).to(msg.dtype)
        hidden, extra = self.conv1(msg, self._radial_weights(rbf, prep), prep["w1"])
        alpha = extra[:, : self.heads * self.alpha_channels].reshape(
            e, self.heads, self.alpha_channels
        )
        gates = extra[:, self.heads * self.alpha_channels :]
        # 3. attention weights: softmax over each target's incoming edges (in float32 or better).
        # With gradients the small logit chain is recomputed in the backward pass rather than
        # keeping its four (E, heads, alpha) intermediates.
        if torch.is_grad_enabled() and not self.checkpoint:
            logits = checkpoint(
                self._logits, alpha, *prep["alpha_norm"], prep["alpha_dot"], use_reentrant=False
            )
        else:
            logits = self._logits(alpha, *prep["alpha_norm"], prep["alpha_dot"])
        if logits.dtype not in (torch.float32, torch.float64):
            logits = logits.float()
        n = d1 - d0 + 1  # with the dummy target of the padding
        idx = dst_local[:, None].expand(-1, self.heads)
        peak = logits.new_full((n, self.heads), float("-inf")).scatter_reduce(
            0, idx, logits, "amax", include_self=True
        )
        w = torch.exp(logits - peak.index_select(0, dst_local))
        denom = logits.new_zeros(n, self.heads).index_add(0, dst_local, w)
        att = (w / denom.index_select(0, dst_local)).to(msg.dtype)
        att = dropout(att, self.attention_dropout, self.training)
        # 4. values: separable S^2 activation on the edge grid, second SO(2) convolution.
        # The grid part runs in float32 at least: on CPU, bf16 elementwise ops and these small
        # batched products are slower than float32 ones (measured), and it keeps sigma accurate.
        to_g, from_g = prep["grid"]
        gd = to_g.dtype
        grad = torch.is_grad_enabled()
        # row 0 (l = 0) is replaced by the gate path; with gradients only `hidden` is kept
        act = grid_projection(hidden, to_g, from_g, self.activation.activation)
        act[:, 0] = F.silu(gates.to(gd))
        act = act.to(msg.dtype)
        value, _ = self.conv2(act, None, prep["w2"])  # (E, kept, heads V)
        att = att.repeat_interleave(self.value_channels, dim=1)[
            :, None, :
        ]  # (E, 1, heads V): contiguous broadcast
        value = value * att if grad else value.mul_(att)
        # 5. back to the global frame and sum into the targets (accumulated in the output dtype).
        return edge_aggregate(value, d, dst_local, n, out_dtype)[:-1]

    def _logits(self, alpha: Tensor, weight: Tensor, bias: Tensor, dot: Tensor) -> Tensor:
        """``(E, heads, alpha) -> (E, heads)``: ``dot . SmoothLeakyReLU(LayerNorm(alpha))``."""
        alpha = F.layer_norm(alpha, (self.alpha_channels,), weight, bias, eps=self.alpha_norm.eps)
        return (self.alpha_act(alpha) * dot).sum(-1)

    def flops(self, num_edges: int, num_dst: int) -> int:
        """Matmul FLOPs of one forward (radial MLP, rotations, SO(2) convs, grid maps, projection)."""
        lay = self.layout
        c_in = 2 * self.channels
        hv = self.heads * self.value_channels
        grid = self.activation.grid
        f = self.radial.flops(num_edges)
        f += num_edges * (lay.rotation_flops(c_in) + lay.rotation_flops(hv))
        f += self.conv1.flops(num_edges) + self.conv2.flops(num_edges)
        f += num_edges * 2 * 2 * grid.num_points * lay.num_kept * self.hidden
        f += self.proj.flops(num_dst)
        return f

    def extra_repr(self) -> str:
        return (
            f"lmax={self.lmax}, mmax={self.mmax}, channels={self.channels}, out_channels={self.out_channels}, "
            f"hidden={self.hidden}, heads={self.heads}, alpha={self.alpha_channels}, value={self.value_channels}"
        )
