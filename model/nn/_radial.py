"""Invariant edge features: Gaussian radial basis and the radial MLP.

``GaussianBasis``: distances ``(E,)`` (already divided by the level's radius, so in
``[0, 1]``) ``-> (E, B)``: ``exp(-(d - mu_k)^2 / (2 s^2))`` with ``mu_k`` evenly spaced on
``[0, 1]`` and ``s`` their spacing. ``RadialMLP``: ``(E, B) -> (E, out)`` by
``[Linear, LayerNorm, SiLU] x 2, Linear``. Both are functions of the edge length only,
so invariant; the SO(2) convolution uses the output as per-edge weights.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["GaussianBasis", "RadialMLP"]


class GaussianBasis(nn.Module):
    """``(E,) -> (E, num_basis)``; see the module doc."""

    def __init__(self, num_basis: int) -> None:
        super().__init__()
        if num_basis < 2:
            raise ValueError(f"num_basis must be >= 2, got {num_basis}")
        self.num_basis = num_basis
        self.register_buffer("centres", torch.linspace(0.0, 1.0, num_basis), persistent=False)
        self.width = 1.0 / (num_basis - 1)

    def forward(self, distance: Tensor) -> Tensor:
        # The exponent is clamped at -80 (exp = 2e-35, a normal float32): without it most
        # entries underflow, and exp of such arguments is ~100x slower on x86 CPUs.
        if distance.requires_grad:
            d = (distance[:, None] - self.centres.to(distance.dtype)) / self.width
            return torch.exp((-0.5 * d * d).clamp_min(-80.0))
        with torch.no_grad():  # edge lengths are data: one buffer, updated in place
            d = (distance / self.width)[:, None] - self.centres.to(distance.dtype) / self.width
            return d.mul_(d).mul_(-0.5).clamp_min_(-80.0).exp_()

    def extra_repr(self) -> str:
        return f"num_basis={self.num_basis}, range=[0, 1]"


class RadialMLP(nn.Module):
    """``(E, in) -> (E, out)``: two hidden layers of ``hidden`` with LayerNorm and SiLU."""

    def __init__(self, in_features: int, hidden: int, out_features: int) -> None:
        super().__init__()
        self.in_features, self.hidden, self.out_features = in_features, hidden, out_features
        self.net = nn.Sequential(
            nn.Linear(in_features, hidden),
            nn.LayerNorm(hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.LayerNorm(hidden),
            nn.SiLU(),
            nn.Linear(hidden, out_features),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)

    def flops(self, rows: int) -> int:
        h = self.hidden
        return 2 * rows * (self.in_features * h + h * h + h * self.out_features)
