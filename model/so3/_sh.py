"""Real spherical harmonics (the project's one SH basis; conventions in ``so3/__init__``)."""

from __future__ import annotations

import math
from functools import cache

import torch
from torch import Tensor

__all__ = ["sh_degrees", "sh_dim", "sh_index", "spherical_harmonics"]


def sh_dim(lmax: int) -> int:
    """Number of coefficients of degrees ``0..lmax``: ``(lmax + 1) ** 2``."""
    return (lmax + 1) ** 2


def sh_index(l: int, m: int) -> int:
    """Position of ``Y_l^m`` in the flat coefficient vector: ``l * l + l + m``."""
    if abs(m) > l:
        raise ValueError(f"|m| must be <= l, got l={l}, m={m}")
    return l * l + l + m


def sh_degrees(lmax: int) -> Tensor:
    """Degree ``l`` of each flat coefficient, shape ``((lmax + 1) ** 2,)``, int64."""
    return torch.cat([torch.full((2 * l + 1,), l, dtype=torch.long) for l in range(lmax + 1)])


@cache
def _sh_norms(lmax: int) -> tuple[tuple[float, ...], ...]:
    """Normalisation constants ``K_l^m`` (times sqrt(2) for m > 0), flat by (l, m >= 0)."""
    norms = []
    for l in range(lmax + 1):
        row = []
        for m in range(l + 1):
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))
            row.append(k * (math.sqrt(2.0) if m > 0 else 1.0))
        norms.append(tuple(row))
    return tuple(norms)


def spherical_harmonics(vectors: Tensor, lmax: int, *, normalize: bool = True) -> Tensor:
    """Real, orthonormal spherical harmonics of degrees ``0..lmax``.

    ``(..., 3) -> (..., (lmax + 1) ** 2)``. Polar axis z, ordering ``l``-major and
    ``m = -l..l`` within a degree, no Condon-Shortley phase, ``\\int_{S^2} Y Y' = delta``
    (see :mod:`orbitgrasp.model.so3`). Computed as polynomials in ``x, y, z``
    (no trigonometry), so it is smooth at the poles and exact for unit vectors.

    Args:
        vectors: directions; normalised first when ``normalize`` (zero vectors give NaN).
        lmax: highest degree, ``>= 0``.
        normalize: divide by the Euclidean norm first.

    Property: ``Y(R u) = D(R) Y(u)`` with :func:`wigner_D`.
    """
    if lmax < 0:
        raise ValueError(f"lmax must be >= 0, got {lmax}")
    if vectors.shape[-1] != 3:
        raise ValueError(f"vectors must have shape (..., 3), got {tuple(vectors.shape)}")
    if normalize:
        vectors = vectors / vectors.norm(dim=-1, keepdim=True)
    x, y, z = (c.contiguous() for c in vectors.unbind(-1))
    return torch.stack(_sh_components(x, y, z, lmax), dim=-1)


def _sh_components(x: Tensor, y: Tensor, z: Tensor, lmax: int) -> list[Tensor]:
    """The ``(lmax + 1) ** 2`` SH values, one tensor each, for unit ``(x, y, z)``."""
    norms = _sh_norms(lmax)

    # cos(m phi) sin^m(theta) and sin(m phi) sin^m(theta) as polynomials in x, y.
    cos_m = [torch.ones_like(x)]
    sin_m = [torch.zeros_like(x)]
    for _ in range(1, lmax + 1):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(x * c - y * s)
        sin_m.append(x * s + y * c)

    # q[l][m] = P_l^m(z) / sin^m(theta), by the standard three-term recurrence in l.
    q: list[list[Tensor]] = [[torch.ones_like(z)]]
    for l in range(1, lmax + 1):
        row = []
        for m in range(l + 1):
            if m == l:
                row.append(q[l - 1][l - 1] * (2 * l - 1))
            elif m == l - 1:
                row.append(z * q[l - 1][m] * (2 * l - 1))
            else:
                row.append((z * q[l - 1][m] * (2 * l - 1) - q[l - 2][m] * (l + m - 1)) / (l - m))
        q.append(row)

    out: list[Tensor] = []
    for l in range(lmax + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            base = q[l][am] * norms[l][am]
            if m < 0:
                out.append(base * sin_m[am])
            elif m == 0:
                out.append(base)
            else:
                out.append(base * cos_m[am])
    return out
