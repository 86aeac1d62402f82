"""Equivariant linear embedding of points and normals.

``(points (P, 3), normals (P, 3)) -> (P, K, C)``, global frame. Inputs as SH features:
``l = 0``: a constant 1; ``l = 1``: the mean-centred position divided by
``position_scale`` and the unit normal, both in the ``(y, z, x)`` order of the real
``Y_1`` (so a vector ``v`` is the ``l = 1`` coefficient vector ``(v_y, v_z, v_x)``, which
rotates by ``D^1``); ``l >= 2``: the spherical harmonics ``Y_l(n)`` of the normal (so every
order ``m`` of the first edge convolutions sees a non-zero input). One linear map per
degree gives ``C`` channels.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..so3 import sh_dim, spherical_harmonics

__all__ = ["PointEmbedding"]


class PointEmbedding(nn.Module):
    """See the module doc."""

    def __init__(self, lmax: int, channels: int, *, position_scale: float) -> None:
        super().__init__()
        self.lmax, self.channels, self.position_scale = lmax, channels, position_scale
        self.bias = nn.Parameter(torch.randn(channels))
        self.weight_l1 = nn.Parameter(torch.randn(2, channels) / math.sqrt(2.0))
        # One input channel (Y_l(n), unit RMS over the sphere) per degree l >= 2.
        self.weight_high = nn.Parameter(torch.randn(max(lmax - 1, 0), channels))

    def forward(self, points: Tensor, normals: Tensor) -> Tensor:
        p = points[:, [1, 2, 0]] / self.position_scale
        n = normals[:, [1, 2, 0]]
        w = self.weight_l1.to(points.dtype)
        l1 = p[:, :, None] * w[0] + n[:, :, None] * w[1]  # (P, 3, C)
        out = points.new_zeros(points.shape[0], sh_dim(self.lmax), self.channels)
        out[:, 0, :] = self.bias.to(points.dtype)
        out[:, 1:4, :] = l1
        if self.lmax >= 2:
            y = spherical_harmonics(normals, self.lmax) * math.sqrt(
                4 * math.pi / 3
            )  # (P, K); |Y_l| ~ 1
            wh = self.weight_high.to(points.dtype)
            for l in range(2, self.lmax + 1):
                out[:, l * l : (l + 1) ** 2, :] = y[:, l * l : (l + 1) ** 2, None] * wh[l - 2]
        return out

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, channels={self.channels}, position_scale={self.position_scale}"
