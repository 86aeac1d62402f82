"""Wigner D matrices for the real SH basis of :mod:`orbitgrasp.model.so3`, in batches.

Method: SH of degree ``l`` are polynomials, and ``Y_l(R u) = D^l(R) Y_l(u)`` for every
``u``. For a fixed set of probe directions ``U`` (``n >= 2 lmax + 1`` points on which
every ``Y_l`` has full row rank) this gives ``D^l(R) = Y_l(R U) Y_l(U)^+`` exactly: the
cost per rotation is one SH evaluation at ``n`` points and a small matmul, with no
Euler angles (so no gimbal singularity) and no per-rotation Python loop.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor

from ._sh import _sh_components, sh_dim, spherical_harmonics

__all__ = ["wigner_D", "wigner_D_blocks"]


def _fibonacci_sphere(n: int) -> Tensor:
    """``n`` well-spread unit vectors (float64), deterministic."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt(1.0 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


@lru_cache(maxsize=16)
def _probe(lmax: int) -> tuple[Tensor, Tensor, Tensor]:
    """Probe directions ``U`` (n, 3), stacked pseudo-inverses (n, K), block mask (K, K).

    All float64. Column block ``l`` of the second tensor is ``Y_l(U)^+``.
    """
    # The fewest Fibonacci points (speed) whose SH blocks are all well conditioned
    # (accuracy): the first n >= 2 lmax + 2 with condition number below 8.
    for n in range(2 * lmax + 2, 6 * lmax + 7):
        points = _fibonacci_sphere(n)
        y = spherical_harmonics(points, lmax)  # (n, K)
        cond = max(
            torch.linalg.cond(y[:, l * l : (l + 1) ** 2]).item() for l in range(lmax + 1)
        )
        if cond < 8.0:
            break
    pinvs = []
    for l in range(lmax + 1):
        block = y[:, l * l : (l + 1) ** 2]  # (n, 2l+1) = Y_l(U)^T
        pinvs.append(torch.linalg.pinv(block.T))  # (n, 2l+1)
    k = sh_dim(lmax)
    mask = torch.zeros(k, k, dtype=torch.float64)
    for l in range(lmax + 1):
        mask[l * l : (l + 1) ** 2, l * l : (l + 1) ** 2] = 1.0
    return points, torch.cat(pinvs, dim=1), mask


def wigner_D(rotations: Tensor, lmax: int) -> Tensor:
    """Block-diagonal Wigner matrices of degrees ``0..lmax``.

    ``(..., 3, 3) -> (..., K, K)`` with ``K = (lmax + 1) ** 2``, in the dtype and on the
    device of ``rotations``. Properties: ``Y(R u) = D(R) Y(u)``,
    ``D(R1 R2) = D(R1) D(R2)``, ``D(R)^T D(R) = I``; coefficients ``c`` of a function
    ``f = c . Y`` rotate as ``c -> D(R) c``.
    """
    if rotations.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must have shape (..., 3, 3), got {tuple(rotations.shape)}")
    points, pinvs, mask = (t.to(rotations) for t in _probe(lmax))
    rotated = rotations @ points.T  # (..., 3, n): column k is R u_k
    # Y(RU)^T as (..., K, n), built row by row from contiguous coordinates (fast).
    y_t = torch.stack(_sh_components(rotated[..., 0, :], rotated[..., 1, :], rotated[..., 2, :], lmax), dim=-2)
    # Diagonal block (l, l) of Y(RU)^T P is Y_l(RU) Y_l(U)^+ = D^l; the rest is dropped.
    n, k = pinvs.shape
    d = (y_t.reshape(-1, n) @ pinvs).reshape(*rotations.shape[:-2], k, k)
    return d * mask


def wigner_D_blocks(rotations: Tensor, lmax: int) -> list[Tensor]:
    """The diagonal blocks of :func:`wigner_D`: ``[(..., 2l+1, 2l+1) for l in 0..lmax]``."""
    d = wigner_D(rotations, lmax)
    return [d[..., l * l : (l + 1) ** 2, l * l : (l + 1) ** 2] for l in range(lmax + 1)]
