"""Grid-MLP feed-forward (EquiFormerV2's FFN), node features in the global frame.

``(N, K, C) -> (N, K, C)``:

    y  = SO3Linear(C -> H)(x)                       (per-degree mixing)
    g  = sigma(W sigma(to_grid(y)))                 (pointwise MLP on the node sphere grid)
    z  = from_grid(g);   z_0 = SiLU(Linear(x_0))    (l = 0 replaced by a scalar path)
    out = SO3Linear(H -> C)(z)

EquiFormerV2's grid MLP is ``Linear, SiLU, Linear, SiLU, Linear`` on the grid; its first
and last linear maps commute with ``to_grid``/``from_grid`` (they mix channels, the grid
maps mix coefficients), so they are folded into the two ``SO3Linear`` layers here: the
same function class with one grid matmul instead of three. The grid is exact for the
degree-4 integrand of two quadratic ``sigma`` (order 4, :class:`S2Grid`), so the layer is
exactly equivariant with ``sigma = quadratic``. With ``grid_mlp=False`` (EquiFormerV2's
``use_grid_mlp=False``) the grid part is a single ``sigma`` (its following linear map
folds into the output layer) on an order-2 grid: a separable S^2 activation between two
per-degree linear layers, about 2.5x cheaper for ``L = 3``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._activation import grid_mlp, grid_projection, prescale
from ._grid import S2Grid
from ._linear import SO3Linear

__all__ = ["GridFeedForward"]


class GridFeedForward(nn.Module):
    """See the module doc."""

    def __init__(
        self,
        lmax: int,
        channels: int,
        hidden_channels: int,
        *,
        activation: str,
        grid_order: int,
        grid_mlp: bool = True,
    ) -> None:
        super().__init__()
        self.lmax, self.channels, self.hidden, self.activation = (
            lmax,
            channels,
            hidden_channels,
            activation,
        )
        self.grid_mlp = grid_mlp
        self.linear_in = SO3Linear(lmax, channels, hidden_channels)
        self.scalar = nn.Linear(channels, hidden_channels)
        bound = 1.0 / math.sqrt(hidden_channels)
        self.grid_weight = (
            nn.Parameter(torch.empty(hidden_channels, hidden_channels).uniform_(-bound, bound))
            if grid_mlp
            else None
        )
        self.linear_out = SO3Linear(lmax, hidden_channels, channels)
        self.grid = S2Grid(lmax, lmax, grid_order, edge=False)
        #: dtype of the grid part (``None``: the input's); ``torch.bfloat16`` runs it on AMX.
        self.grid_dtype: torch.dtype | None = None

    def forward(self, x: Tensor) -> Tensor:
        cd = self.grid_dtype or x.dtype
        # the grid functions run in node blocks: the (N, G, H) grid values never exist whole
        z = self._grid(self.linear_in(x).to(cd), x.dtype)
        z[..., 0, :] = F.silu(self.scalar(x[..., 0, :]))  # l = 0 comes from the scalar path
        return self.linear_out(z)

    def _grid(self, y: Tensor, out_dtype: torch.dtype) -> Tensor:
        cd = y.dtype
        to_g, from_g = self.grid.matrices(torch.float64 if cd == torch.float64 else torch.float32)
        a = prescale(self.activation)
        to_g, from_g = (to_g * a).to(cd), from_g.to(cd)
        if self.grid_weight is not None:  # with gradients, the grid values are recomputed
            return grid_mlp(y, to_g, from_g, (self.grid_weight * a).to(cd), self.activation).to(out_dtype)
        return grid_projection(y, to_g, from_g, self.activation).to(out_dtype)

    def flops(self, rows: int) -> int:
        k = (self.lmax + 1) ** 2
        g = self.grid.num_points
        h = self.hidden
        mlp = g * h * h if self.grid_weight is not None else 0
        return (
            self.linear_in.flops(rows)
            + self.linear_out.flops(rows)
            + 2 * rows * (g * k * h + mlp + k * g * h + self.channels * h)
        )

    def extra_repr(self) -> str:
        return (
            f"lmax={self.lmax}, channels={self.channels}, hidden={self.hidden}, sigma={self.activation}, "
            f"grid_mlp={self.grid_mlp}"
        )
