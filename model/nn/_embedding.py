"""Equivariant linear embedding of points and normals.

``(points (P, 3), normals (P, 3)) -> (P, K, C)``, global frame. Inputs as SH features:
``l = 0``: a constant 1; ``l = 1``: the mean-centred position divided by
``position_scale`` and the unit normal, both in the ``(y, z, x)`` order of the real
``Y_1`` (so a vector ``v`` is the ``l = 1`` coefficient vector ``(v_y, v_z, v_x)``, which
rotates by ``D^1``). One linear map per degree gives ``C`` channels; degrees ``l >= 2``
start at zero and are filled by the blocks.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..so3 import sh_dim

__all__ = ["PointEmbedding"]


class PointEmbedding(nn.Module):
    """See the module doc."""

    def __init__(self, lmax: int, channels: int, *, position_scale: float) -> None:
        super().__init__()
        self.lmax, self.channels, self.position_scale = lmax, channels, position_scale
        self.bias = nn.Parameter(torch.randn(channels))
        self.weight_l1 = nn.Parameter(torch.randn(2, channels) / math.sqrt(2.0))

    def forward(self, points: Tensor, normals: Tensor) -> Tensor:
        p = points[:, [1, 2, 0]] / self.position_scale
        n = normals[:, [1, 2, 0]]
        w = self.weight_l1.to(points.dtype)
        l1 = p[:, :, None] * w[0] + n[:, :, None] * w[1]  # (P, 3, C)
        out = points.new_zeros(points.shape[0], sh_dim(self.lmax), self.channels)
        out[:, 0, :] = self.bias.to(points.dtype)
        if self.lmax >= 1:
            out[:, 1:4, :] = l1
        return out

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, channels={self.channels}, position_scale={self.position_scale}"
