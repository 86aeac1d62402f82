"""Equivariant RMS layer norm over SH features (EquiFormerV2's norm).

``(N, K, C) -> (N, K, C)``, global frame. The ``l = 0`` component is centred over the
channels; then every coefficient is divided by the degree-balanced RMS

    rms^2 = mean_c  sum_l 1 / (L + 1) * mean_m x_{l,m,c}^2,

an invariant (``sum_m x_{l,m}^2`` is unchanged by ``D^l``), and scaled by a learned weight
per ``(l, c)`` (shared by the ``2l + 1`` orders); ``l = 0`` gets a learned bias. Every step
commutes with ``D``, so the layer is equivariant by construction.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..so3 import sh_degrees

__all__ = ["EquivariantRMSNorm"]


class EquivariantRMSNorm(nn.Module):
    """See the module doc."""

    def __init__(
        self, lmax: int, channels: int, *, eps: float = 1e-5, centering: bool = True
    ) -> None:
        super().__init__()
        self.lmax, self.channels, self.eps, self.centering = lmax, channels, eps, centering
        self.weight = nn.Parameter(torch.ones(lmax + 1, channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        deg = sh_degrees(lmax)
        self.register_buffer(
            "balance", (1.0 / ((2 * deg + 1) * (lmax + 1))).to(torch.float32), persistent=False
        )
        self.register_buffer("expand", deg, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        x0 = x[..., 0, :]
        if self.centering:
            x0 = x0 - x0.mean(dim=-1, keepdim=True)
        bal = self.balance.to(x.dtype)
        # sum over coefficients of balance * x^2, with the centred l = 0 row
        sq = torch.einsum("...kc,k->...c", x * x, bal) + bal[0] * (
            x0 * x0 - x[..., 0, :] * x[..., 0, :]
        )
        inv = torch.rsqrt(sq.mean(dim=-1, keepdim=True) + self.eps)  # (..., 1)
        w = self.weight.to(x.dtype)
        out = x * (inv.unsqueeze(-1) * w.index_select(0, self.expand))
        out[..., 0, :] = x0 * inv * w[0] + self.bias.to(x.dtype)
        return out

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, channels={self.channels}, eps={self.eps}, centering={self.centering}"
