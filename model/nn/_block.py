"""One EquiFormerV2 transformer block (pre-norm, residual), global-frame node features.

``(x_src (N_s, K, C), x_dst (N_d, K, C), edges) -> (N_d, K, C)``:

    h   = x_dst + DropPath(Attention(Norm1(x_src), Norm1(x_dst), edges))
    out = h + DropPath(GridFeedForward(Norm2(h)))

For a block inside one level ``x_src is x_dst``. For the U-Net's down-sampling block the
targets are the FPS-sampled points (their features taken from the finer level); for an
up-sampling block the sources are the coarse points and ``x_dst`` is the skip
connection (the down path's output at the finer level), so the residual carries it.
"""

from __future__ import annotations

from torch import Tensor, nn

from ._attention import EquivariantGraphAttention
from ._drop import DropPath
from ._ffn import GridFeedForward
from ._graph import EdgeSet
from ._norm import EquivariantRMSNorm

__all__ = ["TransformerBlock"]


class TransformerBlock(nn.Module):
    """See the module doc. ``attention_kwargs`` go to :class:`EquivariantGraphAttention`."""

    def __init__(
        self,
        lmax: int,
        mmax: int,
        channels: int,
        *,
        ffn_hidden_channels: int,
        activation: str,
        ffn_grid_order: int,
        drop_path: float,
        norm_eps: float,
        ffn_grid_mlp: bool = True,
        **attention_kwargs,
    ) -> None:
        super().__init__()
        self.lmax, self.mmax, self.channels = lmax, mmax, channels
        self.norm1 = EquivariantRMSNorm(lmax, channels, eps=norm_eps)
        self.attention = EquivariantGraphAttention(
            lmax, mmax, channels, channels, activation=activation, **attention_kwargs
        )
        self.norm2 = EquivariantRMSNorm(lmax, channels, eps=norm_eps)
        self.ffn = GridFeedForward(
            lmax,
            channels,
            ffn_hidden_channels,
            activation=activation,
            grid_order=ffn_grid_order,
            grid_mlp=ffn_grid_mlp,
        )
        self.drop_path = DropPath(drop_path)

    def forward(
        self, x_src: Tensor, x_dst: Tensor, edges: EdgeSet, batch_dst: Tensor, num_segments: int
    ) -> Tensor:
        n_dst = self.norm1(x_dst)
        n_src = n_dst if x_src is x_dst else self.norm1(x_src)
        h = x_dst + self.drop_path(self.attention(n_src, n_dst, edges), batch_dst, num_segments)
        return h + self.drop_path(self.ffn(self.norm2(h)), batch_dst, num_segments)

    def flops(self, num_edges: int, num_dst: int) -> int:
        return self.attention.flops(num_edges, num_dst) + self.ffn.flops(num_dst)

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, mmax={self.mmax}, channels={self.channels}"
