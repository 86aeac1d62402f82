"""Per-degree linear map on SH features (equivariant channel mixing).

``(N, K, C_in) -> (N, K, C_out)``, global frame, l-major: ``y_l = x_l W_l`` for each
degree ``l`` (one ``(C_in, C_out)`` matrix per degree, shared by its ``2l + 1`` orders),
plus a bias on ``l = 0`` only. Equivariant because ``D`` acts on the ``K`` axis and ``W``
on the channel axis: ``(D x) W = D (x W)`` blockwise.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["SO3Linear"]


class SO3Linear(nn.Module):
    """Per-degree linear layer; see the module doc."""

    def __init__(
        self, lmax: int, in_channels: int, out_channels: int, *, bias: bool = True
    ) -> None:
        super().__init__()
        self.lmax, self.in_channels, self.out_channels = lmax, in_channels, out_channels
        bound = 1.0 / math.sqrt(in_channels)
        self.weight = nn.Parameter(
            torch.empty(lmax + 1, in_channels, out_channels).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def forward(self, x: Tensor) -> Tensor:
        w = self.weight.to(x.dtype)
        parts = [x[..., l * l : (l + 1) ** 2, :] @ w[l] for l in range(self.lmax + 1)]
        if self.bias is not None:
            parts[0] = parts[0] + self.bias.to(x.dtype)
        return torch.cat(parts, dim=-2) if len(parts) > 1 else parts[0]

    def flops(self, rows: int) -> int:
        """Matmul FLOPs for ``rows`` nodes."""
        return 2 * rows * (self.lmax + 1) ** 2 * self.in_channels * self.out_channels

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, in_channels={self.in_channels}, out_channels={self.out_channels}, bias={self.bias is not None}"
