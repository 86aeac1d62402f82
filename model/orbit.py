"""The orbit: approach directions perpendicular to a contact normal, and grasp poses on it.

For a point ``p`` with outward normal ``n``, the valid approach directions form the great
circle ``{r3 : n . r3 = 0}``. A grasp quality function ``f_p`` on S^2, given by real SH
coefficients (:mod:`orbitgrasp.model.so3`), is evaluated on that circle with one batched
matmul. Hand frames follow :mod:`orbitgrasp.model.grasp`: ``R = [n x r3, n, r3]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .grasp import PANDA, GripperSpec
from .so3 import edge_frames, sh_dim, spherical_harmonics

__all__ = [
    "hand_rotations",
    "orbit_directions",
    "orbit_logits",
    "table_backoff",
    "tcp_positions",
    "upward_approach_mask",
]


def orbit_directions(
    normals: Tensor, num_angles: int = 36, *, generator: torch.Generator | None = None
) -> Tensor:
    """Approach directions on each point's orbit: ``(N, 3) -> (N, A, 3)``, unit, ``n . r3 = 0``.

    Angles are ``2 pi j / A`` from a deterministic per-point zero direction (the image of
    ``e_x`` under the inverse edge frame of ``n``); with ``generator`` each point gets its
    own uniform offset in ``[0, 2 pi / A)`` (stratified random sampling, for training).
    The zero direction is a gauge, not a geometric quantity: to compare qualities under a
    rotation ``g``, evaluate at ``g r3`` rather than resampling.
    """
    if normals.ndim != 2 or normals.shape[-1] != 3:
        raise ValueError(f"normals must have shape (N, 3), got {tuple(normals.shape)}")
    if num_angles < 1:
        raise ValueError(f"num_angles must be >= 1, got {num_angles}")
    frames = edge_frames(normals)  # R n = e_z, so rows 0 and 1 of R span the plane of n
    a, b = frames[:, 0, :], frames[:, 1, :]  # (N, 3) each, orthonormal, both perpendicular to n
    step = 2.0 * math.pi / num_angles
    angles = torch.arange(num_angles, dtype=normals.dtype, device=normals.device) * step
    angles = angles.expand(normals.shape[0], num_angles)
    if generator is not None:
        offset = torch.rand(normals.shape[0], 1, generator=generator, dtype=torch.float64)
        angles = angles + (offset * step).to(angles)
    return torch.cos(angles)[..., None] * a[:, None, :] + torch.sin(angles)[..., None] * b[:, None, :]


def hand_rotations(normals: Tensor, approaches: Tensor) -> Tensor:
    """Hand orientations ``R = [n x r3, n, r3]`` (columns): ``(N, 3), (N, A, 3) -> (N, A, 3, 3)``.

    ``det R = +1`` for unit, perpendicular ``n`` and ``r3``.
    """
    n = normals[:, None, :].expand_as(approaches)
    x = torch.linalg.cross(n, approaches, dim=-1)
    return torch.stack([x, n, approaches], dim=-1)


def orbit_logits(coefficients: Tensor, approaches: Tensor) -> Tensor:
    """Grasp logits ``f_p(r3) = c_p . Y(r3)``: ``(N, K), (N, A, 3) -> (N, A)``.

    ``K = (lmax + 1) ** 2`` fixes ``lmax``. One SH evaluation and one batched matmul.
    Invariant: rotating the input rotates ``c_p`` by ``D(g)`` and ``r3`` by ``g``, and the
    logits stay equal.
    """
    k = coefficients.shape[-1]
    lmax = math.isqrt(k) - 1
    if sh_dim(lmax) != k:
        raise ValueError(f"coefficients must have (lmax + 1) ** 2 entries, got {k}")
    y = spherical_harmonics(approaches, lmax)  # (N, A, K)
    return (y @ coefficients[..., None]).squeeze(-1)


def tcp_positions(contacts: Tensor, normals: Tensor, spec: GripperSpec = PANDA) -> Tensor:
    """Tool centre points for contacts: ``p - tcp_offset n``, ``(N, 3) -> (N, 3)`` metres.

    Puts the near finger ``spec.contact_clearance`` outside the contact and the object
    between the fingers.
    """
    return contacts - spec.tcp_offset * normals


def upward_approach_mask(approaches: Tensor, min_angle_to_up_deg: float = 75.0) -> Tensor:
    """``True`` where the approach is allowed: its angle to world ``+z`` exceeds the limit.

    ``(..., 3) -> (...)``. The reference drops approaches pointing more than 15 degrees
    upwards (angle to ``+z`` at most 75 degrees).
    """
    return approaches[..., 2] < math.cos(math.radians(min_angle_to_up_deg))


def table_backoff(
    positions: Tensor, rotations: Tensor, table_height: float, spec: GripperSpec = PANDA
) -> tuple[Tensor, Tensor]:
    """Move grasps whose finger boxes reach below the table back along the approach.

    Args:
        positions: TCPs ``(..., 3)``, world frame, metres.
        rotations: hand frames ``(..., 3, 3)``.
        table_height: z of the table plane, metres.

    Returns:
        ``(positions, valid)``: TCPs moved by a multiple of ``table_backoff_step`` along
        ``-z_hand`` (the smallest that clears the table), and ``valid`` (``...``) which is
        ``False`` where more than ``table_backoff_max`` would be needed. Equivalent to the
        reference's step-by-step loop, in closed form.
    """
    y_axis, z_axis = rotations[..., :, 1], rotations[..., :, 2]
    half = torch.tensor(spec.finger_box, dtype=positions.dtype, device=positions.device) / 2
    # Vertical half-extent of a box with axes R: sum_i half_i |R[2, i]|.
    reach = (rotations[..., 2, :].abs() * half).sum(-1)
    side = spec.max_opening / 2.0 + half[1]
    ahead = spec.tip_ahead_of_tcp - half[2]  # box centre along the approach, from the TCP
    centre_z = positions[..., 2] + ahead * z_axis[..., 2]
    finger_z = centre_z[..., None] + torch.stack([side, -side]).to(positions) * y_axis[..., 2:3]
    lowest = finger_z.min(-1).values - reach  # (...,)
    deficit = (table_height - lowest).clamp_min(0.0)
    rise_per_metre = -z_axis[..., 2]  # moving back along -z raises by -z_z per metre
    needed = torch.where(
        deficit > 0,
        torch.where(rise_per_metre > 1e-9, deficit / rise_per_metre.clamp_min(1e-9), torch.inf),
        torch.zeros_like(deficit),
    )
    steps = torch.ceil(needed / spec.table_backoff_step - 1e-9)
    distance = steps * spec.table_backoff_step
    valid = distance <= spec.table_backoff_max + 1e-12
    distance = torch.where(valid, distance, torch.zeros_like(distance))
    return positions - distance[..., None] * z_axis, valid
