"""The network's one typed configuration and its named presets.

:class:`NetworkConfig` is a frozen dataclass: the architecture and nothing else (run-time
knobs such as the edge chunk size or the compute dtype are attributes of the module).
``config_from_dict`` is the only way in from JSON/YAML and rejects unknown keys.

Presets ``l1m1``, ``l2m2``, ``l3m2`` are the paper's three settings (64 sphere channels,
attention hidden 64, 4 heads, alpha 64, value 16, FFN 128, 48 edge channels, 256 radial
basis functions; U-Net levels with FPS ratios 1, 0.3, 0.3, radii 0.015, 0.03, 0.08 m, at
most 18, 1000, 1000 neighbours, 2, 3, 2 blocks per level down and up; 15 attention
blocks with the output block). ``l3m2-ref`` and ``cpu-l2m2-ref`` have the U-Net topology
of the OrbitGrasp reference code instead (``skip_merge="scaled_sum"``; 16 attention calls
for ``l3m2-ref``); ``cpu-l2m2-silu`` is ``cpu-l2m2`` with EquiformerV2's SiLU on the
sphere grid. The ``cpu-*`` presets are ours, sized for 2 CPU cores;
``DEFAULT_PRESET`` is the one the service loads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .nn import ACTIVATIONS

#: How the U-Net's up path meets the down path (see :class:`NetworkConfig`).
SKIP_MERGES = ("target", "scaled_sum")

__all__ = [
    "DEFAULT_PRESET",
    "PRESETS",
    "SKIP_MERGES",
    "NetworkConfig",
    "config_from_dict",
    "config_to_dict",
    "get_preset",
]


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of :class:`orbitgrasp.model.network.GraspQualityNet`.

    Degrees: ``lmax`` (the output has ``(lmax + 1) ** 2`` coefficients per point), ``mmax``
    (orders kept in the edge frames). Widths: ``sphere_channels`` (node features
    ``(N, K, C)``), attention ``attn_hidden_channels``/``num_heads``/``attn_alpha_channels``/
    ``attn_value_channels``, ``ffn_hidden_channels``, ``edge_channels`` (radial MLP),
    ``num_radial_basis``. U-Net, one entry per level: ``fps_ratios`` (level 0 must be 1),
    ``radii`` (metres), ``max_neighbors``, ``blocks_down``, ``blocks_up`` (at levels above 0
    the first down block is the down-sampling block; below the top level the first up
    block is the up-sampling block; the top level's up blocks just continue there).
    ``activation``: the S^2 grid nonlinearity (``quadratic``: exact equivariance;
    ``silu``: EquiFormerV2's, approximate), ``grid_order``: polynomial degree the grids are
    exact for (``None``: exact for the activation). ``ffn_grid_mlp``: the FFN's pointwise
    MLP on the sphere grid (two activations) or, if ``False``, one separable S^2 activation. ``position_scale`` (metres) divides the
    coordinates in the embedding.

    ``skip_merge``: how the up path meets the down path's outputs at its level.
    ``"target"`` (ours): only the up-sampling blocks take the down path's (last) output
    as their targets and residual. ``"scaled_sum"`` (the OrbitGrasp reference code): every
    down block's output at a level is a skip; at the top, the first ``blocks_down[top]``
    up blocks continue plainly, then ``h = (h + skip) / sqrt(3)``; every further up block
    at a level (after its up-sampling block, whose target is the last skip) has the
    target ``(h + skip) / sqrt(3)`` and the source ``h``, the skips taken last first. It
    needs ``blocks_up[i] == blocks_down[i]`` below the top and ``blocks_up[top] ==
    2 blocks_down[top] - 1`` (the reference's 16 attention calls for ``(2, 3, 2)``).
    """

    lmax: int = 3
    mmax: int = 2
    sphere_channels: int = 64
    attn_hidden_channels: int = 64
    num_heads: int = 4
    attn_alpha_channels: int = 64
    attn_value_channels: int = 16
    ffn_hidden_channels: int = 128
    edge_channels: int = 48
    num_radial_basis: int = 256
    fps_ratios: tuple[float, ...] = (1.0, 0.3, 0.3)
    radii: tuple[float, ...] = (0.015, 0.03, 0.08)
    max_neighbors: tuple[int, ...] = (18, 1000, 1000)
    blocks_down: tuple[int, ...] = (2, 3, 2)
    blocks_up: tuple[int, ...] = (2, 3, 2)
    activation: str = "quadratic"
    grid_order: int | None = None
    ffn_grid_mlp: bool = True
    attention_dropout: float = 0.1
    projection_dropout: float = 0.1
    drop_path: float = 0.05
    norm_eps: float = 1e-5
    position_scale: float = 0.05
    skip_merge: str = "target"

    def __post_init__(self) -> None:
        for name in ("fps_ratios", "radii", "max_neighbors", "blocks_down", "blocks_up"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        n = len(self.fps_ratios)
        if n < 1:
            raise ValueError("need at least one level")
        for name in ("radii", "max_neighbors", "blocks_down", "blocks_up"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"{name} has {len(getattr(self, name))} entries, fps_ratios has {n}"
                )
        if not 0 <= self.mmax <= self.lmax or self.lmax < 1:
            raise ValueError(
                f"need 1 <= lmax and 0 <= mmax <= lmax, got lmax={self.lmax}, mmax={self.mmax}"
            )
        if self.mmax < 1:
            raise ValueError("mmax must be >= 1")
        if self.fps_ratios[0] != 1.0:
            raise ValueError("fps_ratios[0] must be 1.0 (the output is per input point)")
        if any(not 0.0 < r <= 1.0 for r in self.fps_ratios):
            raise ValueError(f"fps_ratios must be in (0, 1], got {self.fps_ratios}")
        if any(r <= 0 for r in self.radii) or any(k < 1 for k in self.max_neighbors):
            raise ValueError("radii must be > 0 and max_neighbors >= 1")
        if any(b < 0 for b in self.blocks_down + self.blocks_up):
            raise ValueError("block counts must be >= 0")
        if any(b < 1 for b in self.blocks_down[1:]) or any(b < 1 for b in self.blocks_up[:-1]):
            raise ValueError(
                "levels above 0 need a down-sampling block, levels below the top an up-sampling block"
            )
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if self.skip_merge not in SKIP_MERGES:
            raise ValueError(f"skip_merge must be one of {SKIP_MERGES}, got {self.skip_merge!r}")
        if self.skip_merge == "scaled_sum":
            top = n - 1
            want = (*self.blocks_down[:top], 2 * self.blocks_down[top] - 1)
            if min(self.blocks_down) < 1 or self.blocks_up != want:
                raise ValueError(
                    f"skip_merge='scaled_sum' needs blocks_down >= 1 and blocks_up == {want} "
                    f"for blocks_down {self.blocks_down}, got blocks_up {self.blocks_up}"
                )
        if self.grid_order is not None and self.grid_order < 1:
            raise ValueError("grid_order must be >= 1")
        for name in (
            "sphere_channels",
            "attn_hidden_channels",
            "num_heads",
            "attn_alpha_channels",
            "attn_value_channels",
            "ffn_hidden_channels",
            "edge_channels",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.num_radial_basis < 2:
            raise ValueError("num_radial_basis must be >= 2")
        for name in ("attention_dropout", "projection_dropout", "drop_path"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1)")

    @property
    def num_levels(self) -> int:
        return len(self.fps_ratios)

    @property
    def num_coefficients(self) -> int:
        return (self.lmax + 1) ** 2

    @property
    def num_attention_blocks(self) -> int:
        """Transformer blocks plus the output attention block."""
        return sum(self.blocks_down) + sum(self.blocks_up) + 1

    @property
    def edge_grid_order(self) -> int:
        """Exactness order of the attention's edge grid (one activation)."""
        return self.grid_order if self.grid_order is not None else 2

    @property
    def ffn_grid_order(self) -> int:
        """Exactness order of the FFN grid (two activations compose to degree 4, one is 2)."""
        if self.grid_order is not None:
            return self.grid_order
        return 4 if self.ffn_grid_mlp else 2

    def replace(self, **changes: Any) -> NetworkConfig:
        return dataclasses.replace(self, **changes)


def config_to_dict(config: NetworkConfig) -> dict[str, Any]:
    """Plain JSON-ready dict (tuples become lists)."""
    return {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(config).items()
    }


def config_from_dict(d: dict[str, Any]) -> NetworkConfig:
    """Config from a dict; unknown keys raise ``ValueError`` naming them. Missing keys take defaults."""
    known = {f.name for f in dataclasses.fields(NetworkConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown NetworkConfig keys: {unknown}; known: {sorted(known)}")
    return NetworkConfig(**d)


_PAPER = NetworkConfig()

#: Ours for 2 CPU cores: half the width, one block per level and direction (7 attention
#: blocks with the output block), at most 8 / 16 / 16 neighbours, and the FFN's single
#: separable S^2 activation instead of the grid MLP (EquiFormerV2's ``use_grid_mlp=False``).
#: Chosen by cost (k = 10 neighbourhoods in < 1 s on 2 cores); their grasp quality
#: against the paper presets still has to be measured on training data.
_CPU = _PAPER.replace(
    sphere_channels=32,
    attn_hidden_channels=32,
    num_heads=4,
    attn_alpha_channels=16,
    attn_value_channels=8,
    ffn_hidden_channels=64,
    edge_channels=32,
    num_radial_basis=64,
    ffn_grid_mlp=False,
    max_neighbors=(8, 16, 16),
    blocks_down=(1, 1, 1),
    blocks_up=(1, 1, 1),
)

PRESETS: dict[str, NetworkConfig] = {
    "l1m1": _PAPER.replace(lmax=1, mmax=1),
    "l2m2": _PAPER.replace(lmax=2, mmax=2),
    "l3m2": _PAPER,
    "cpu-l2m2": _CPU.replace(lmax=2, mmax=2),
    "cpu-l3m2": _CPU,
    # The reference code's U-Net topology: every down output a skip, merged as (h + skip) / sqrt(3).
    "l3m2-ref": _PAPER.replace(blocks_up=(2, 3, 3), skip_merge="scaled_sum"),
    "cpu-l2m2-ref": _CPU.replace(lmax=2, mmax=2, skip_merge="scaled_sum"),
    # EquiformerV2's and the reference code's grid activation (approximately equivariant).
    "cpu-l2m2-silu": _CPU.replace(lmax=2, mmax=2, activation="silu"),
    # A few thousand parameters: smoke tests and CI, not for grasping.
    "tiny": _PAPER.replace(
        lmax=2,
        mmax=2,
        sphere_channels=8,
        attn_hidden_channels=8,
        num_heads=2,
        attn_alpha_channels=8,
        attn_value_channels=4,
        ffn_hidden_channels=16,
        edge_channels=8,
        num_radial_basis=16,
        max_neighbors=(8, 16, 16),
        blocks_down=(1, 1, 1),
        blocks_up=(1, 1, 1),
    ),
}

#: The preset the service loads on CPU.
DEFAULT_PRESET = "cpu-l2m2"


def get_preset(name: str) -> NetworkConfig:
    """A preset by name; ``KeyError`` lists the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {sorted(PRESETS)}") from None
