"""Equivariant network layers (EquiFormerV2 building blocks) in plain PyTorch.

Conventions are those of :mod:`orbitgrasp.model.so3`: node features ``(N, K, C)`` in the
global frame, ``K = (L + 1) ** 2`` real SH coefficients in l-major order, rotating as
``D @ x``; edge features ``(E, kept, C)`` in each edge's frame (edge on +z), orders
``|m| <= mmax`` in the m-major order of :class:`EdgeLayout`.
"""

from ._activation import ACTIVATIONS, SeparableS2Activation, SmoothLeakyReLU, grid_activation
from ._attention import EquivariantGraphAttention
from ._block import TransformerBlock
from ._drop import DropPath, EquivariantDropout, dropout_generator
from ._embedding import PointEmbedding
from ._ffn import GridFeedForward
from ._graph import EdgeSet, build_edge_set, drop_degenerate, edges_into, reverse_edges
from ._grid import S2Grid, exact_grid_shape
from ._layout import EdgeLayout, edge_wigner
from ._linear import SO3Linear
from ._norm import EquivariantRMSNorm
from ._radial import GaussianBasis, RadialMLP
from ._so2_conv import SO2Convolution

__all__ = [
    "ACTIVATIONS",
    "DropPath",
    "EdgeLayout",
    "EdgeSet",
    "EquivariantDropout",
    "EquivariantGraphAttention",
    "EquivariantRMSNorm",
    "GaussianBasis",
    "GridFeedForward",
    "PointEmbedding",
    "RadialMLP",
    "S2Grid",
    "SO2Convolution",
    "SO3Linear",
    "SeparableS2Activation",
    "SmoothLeakyReLU",
    "TransformerBlock",
    "build_edge_set",
    "drop_degenerate",
    "dropout_generator",
    "edge_wigner",
    "edges_into",
    "exact_grid_shape",
    "grid_activation",
    "reverse_edges",
]
