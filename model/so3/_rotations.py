"""Rotation utilities: edge-aligned frames, random rotations, quaternions (x, y, z, w)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "REFERENCE_AXIS",
    "axis_angle_to_matrix",
    "edge_frames",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "random_rotations",
]

#: The axis that :func:`edge_frames` rotates every vector onto: +z, the SH polar axis.
REFERENCE_AXIS = (0.0, 0.0, 1.0)


def _skew(v: Tensor) -> Tensor:
    """``(..., 3) -> (..., 3, 3)`` with ``skew(v) @ w = v x w``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def _minimal_rotation_to_z(u: Tensor) -> Tensor:
    """Rotation about ``u x e_z`` taking unit ``u`` to ``e_z``; stable for ``u_z >= 0``."""
    x, y, z = u.unbind(-1)
    v = torch.stack([y, -x, torch.zeros_like(x)], dim=-1)  # u x e_z
    k = _skew(v)
    eye = torch.eye(3, dtype=u.dtype, device=u.device).expand_as(k)
    return eye + k + (k @ k) / (1.0 + z)[..., None, None]


def edge_frames(vectors: Tensor) -> Tensor:
    """Deterministic rotations taking each direction onto +z: ``R @ u_hat = e_z``.

    ``(..., 3) -> (..., 3, 3)``. No random roll: for ``u_z >= 0`` the rotation about
    ``u x e_z`` (the shortest one); for ``u_z < 0`` a half turn about x (``F``) followed
    by the shortest rotation taking ``F u`` to ``e_z``. Both branches divide by ``1 + |u_z| >= 1``, so the
    result is orthonormal to float precision everywhere, including at ``u = +-e_z``.
    Zero vectors are an error of the caller (their direction is undefined).
    """
    u = vectors / vectors.norm(dim=-1, keepdim=True)
    upper = u[..., 2:3] >= 0
    flip = torch.tensor([1.0, -1.0, -1.0], dtype=u.dtype, device=u.device)
    r_up = _minimal_rotation_to_z(u)
    r_down = _minimal_rotation_to_z(u * flip) * flip  # M(F u) @ F, F = half turn about x
    return torch.where(upper[..., None], r_up, r_down)


def random_rotations(
    n: int, *, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64
) -> Tensor:
    """``n`` rotations uniform on SO(3) (Haar), ``(n, 3, 3)``, from normalised Gaussian quaternions."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return quaternion_to_matrix(q).to(dtype)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues: ``(..., 3)`` rotation vectors (radians) ``-> (..., 3, 3)``."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    safe = torch.where(angle > 0, angle, torch.ones_like(angle))
    k = _skew(axis_angle / safe)
    s = torch.sin(angle)[..., None]
    c = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + s * k + (1.0 - c) * (k @ k)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` in ``(x, y, z, w)`` order ``-> (..., 3, 3)``."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(r: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3) -> (..., 4)`` quaternions ``(x, y, z, w)`` with ``w >= 0``.

    Shepperd's method: of the four candidate formulas, each row uses the one with the
    largest denominator, so it is stable for every rotation.
    """
    m = r
    t = torch.stack(
        [
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
        ],
        dim=-1,
    )
    best = t.argmax(dim=-1, keepdim=True)
    s = torch.sqrt(t.gather(-1, best).clamp_min(1e-12)) * 2  # 4 * |component|
    d21, d12 = m[..., 2, 1], m[..., 1, 2]
    d02, d20 = m[..., 0, 2], m[..., 2, 0]
    d10, d01 = m[..., 1, 0], m[..., 0, 1]
    cands = torch.stack(
        [
            torch.stack([t[..., 0], d01 + d10, d02 + d20, d21 - d12], -1),
            torch.stack([d01 + d10, t[..., 1], d12 + d21, d02 - d20], -1),
            torch.stack([d02 + d20, d12 + d21, t[..., 2], d10 - d01], -1),
            torch.stack([d21 - d12, d02 - d20, d10 - d01, t[..., 3]], -1),
        ],
        dim=-2,
    )  # (..., 4 choices, 4 comps)
    q = cands.gather(-2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2) / s
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)
