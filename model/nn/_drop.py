"""Equivariant dropout and drop path.

``EquivariantDropout``: ``(N, K, C)``; during training a Bernoulli mask per
``(node, channel)``, shared by all ``K`` coefficients (dropping single coefficients
would break equivariance), scaled by ``1 / (1 - p)``. ``DropPath``: drops a whole
residual branch per segment (neighbourhood) of a ragged batch, ``(N, K, C)`` with
``batch (N,)``. Both are the identity in eval mode.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["DropPath", "EquivariantDropout"]


class EquivariantDropout(nn.Module):
    """See the module doc."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        shape = (*x.shape[:-2], 1, x.shape[-1])
        keep = torch.empty(shape, dtype=x.dtype, device=x.device).bernoulli_(1.0 - self.p)
        return x * keep / (1.0 - self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}"


class DropPath(nn.Module):
    """See the module doc."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"drop path p must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor, batch: Tensor, num_segments: int) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.empty(num_segments, dtype=x.dtype, device=x.device).bernoulli_(1.0 - self.p)
        return x * (keep / (1.0 - self.p))[batch].view(-1, *([1] * (x.ndim - 1)))

    def extra_repr(self) -> str:
        return f"p={self.p}"
