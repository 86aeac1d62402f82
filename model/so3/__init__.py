"""SO(3) primitives: real spherical harmonics, Wigner D matrices, edge frames, rotations.

Conventions (the one place they are written down; everything else refers here):

- **Vectors and rotations.** Column vectors; a rotation ``R`` (3x3, det +1) acts as
  ``u -> R u``; batched ``(..., 3, 3)``. Frames are z-up, metres. Quaternions are
  ``(x, y, z, w)`` (scipy's order), returned with ``w >= 0``.
- **Spherical harmonics.** Real, orthonormal on the unit sphere
  (``\\int_{S^2} Y_l^m Y_l'^m' dS = delta``), polar axis **z**, no Condon-Shortley phase:
  ``Y_l^m = sqrt(2) K_l^m P_l^m(cos t) cos(m p)`` for ``m > 0``, ``K_l^0 P_l^0(cos t)``
  for ``m = 0``, ``sqrt(2) K_l^|m| P_l^|m|(cos t) sin(|m| p)`` for ``m < 0``. Flat order
  is ``l``-major, ``m = -l..l``: index ``l*l + l + m``; ``K = (lmax + 1) ** 2`` entries.
  So ``Y_1 = sqrt(3 / 4 pi) (y, z, x)``.
- **Wigner D.** ``Y(R u) = D(R) Y(u)``; SH coefficients ``c`` of ``f(u) = c . Y(u)``
  rotate as ``c -> D(R) c``, and the rotated function satisfies ``f'(R u) = f(u)``.
  Features shaped ``(..., K, C)`` rotate by ``D @ x``.
- **Edge frames.** :func:`edge_frames` maps each direction onto +z, the polar axis, so a
  rotation about an edge acts on each ``(m, -m)`` pair as a 2D rotation by ``m`` times
  the angle: ``(c_m, c_-m) -> (cos m a c_m - sin m a c_-m, sin m a c_m + cos m a c_-m)``.
"""

from ._rotations import (
    REFERENCE_AXIS,
    axis_angle_to_matrix,
    edge_frames,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotations,
)
from ._sh import sh_degrees, sh_dim, sh_index, spherical_harmonics
from ._wigner import wigner_D, wigner_D_blocks

__all__ = [
    "REFERENCE_AXIS",
    "axis_angle_to_matrix",
    "edge_frames",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "random_rotations",
    "sh_degrees",
    "sh_dim",
    "sh_index",
    "spherical_harmonics",
    "wigner_D",
    "wigner_D_blocks",
]
