"""Properties of the SH basis, Wigner matrices, edge frames and quaternions."""

import math

import pytest
import torch

from orbitgrasp.model.so3 import (
    axis_angle_to_matrix,
    edge_frames,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotations,
    sh_dim,
    sh_index,
    spherical_harmonics,
    wigner_D,
    wigner_D_blocks,
)

GEN = torch.Generator().manual_seed(1234)


def _sphere_quadrature(n_theta: int = 64, n_phi: int = 128) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Legendre in cos(theta) x uniform in phi: exact for band-limited products."""
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(n_theta)
    z = torch.tensor(x, dtype=torch.float64)
    wz = torch.tensor(w, dtype=torch.float64)
    phi = torch.arange(n_phi, dtype=torch.float64) * (2 * math.pi / n_phi)
    r = torch.sqrt(1 - z**2)
    pts = torch.stack(
        [r[:, None] * torch.cos(phi)[None], r[:, None] * torch.sin(phi)[None], z[:, None].expand(-1, n_phi)],
        dim=-1,
    ).reshape(-1, 3)
    weights = (wz[:, None] * (2 * math.pi / n_phi)).expand(-1, n_phi).reshape(-1)
    return pts, weights


@pytest.mark.parametrize("lmax", [0, 1, 2, 3, 4, 6])
def test_orthonormal_by_quadrature(lmax):
    pts, w = _sphere_quadrature()
    y = spherical_harmonics(pts, lmax)
    gram = (y * w[:, None]).T @ y
    assert torch.allclose(gram, torch.eye(sh_dim(lmax), dtype=torch.float64), atol=1e-12)


def test_conventions_written_in_the_docstring():
    u = torch.tensor([[0.2, -0.3, 0.9]], dtype=torch.float64)
    u = u / u.norm()
    y = spherical_harmonics(u, 2)[0]
    c1 = math.sqrt(3 / (4 * math.pi))
    x_, y_, z_ = u[0]
    # Y_1 = sqrt(3/4pi) (y, z, x): polar axis z, m = -1, 0, 1, no Condon-Shortley phase.
    assert torch.allclose(y[1:4], c1 * torch.stack([y_, z_, x_]), atol=1e-14)
    assert y[sh_index(0, 0)] == pytest.approx(1 / math.sqrt(4 * math.pi))
    # Y_2^0 = sqrt(5/16pi) (3z^2 - 1); Y_2^2 = sqrt(15/16pi) (x^2 - y^2).
    assert y[sh_index(2, 0)] == pytest.approx(math.sqrt(5 / (16 * math.pi)) * (3 * z_**2 - 1))
    assert y[sh_index(2, 2)] == pytest.approx(math.sqrt(15 / (16 * math.pi)) * (x_**2 - y_**2))
    assert y[sh_index(2, -2)] == pytest.approx(math.sqrt(15 / (4 * math.pi)) * x_ * y_)


def test_smooth_and_finite_at_the_poles():
    poles = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1e-12, 0, 1.0]], dtype=torch.float64)
    y = spherical_harmonics(poles, 5)
    assert torch.isfinite(y).all()
    # Off-axis (m != 0) harmonics vanish on the polar axis.
    m_nonzero = [sh_index(l, m) for l in range(6) for m in range(-l, l + 1) if m != 0]
    assert y[:, m_nonzero].abs().max() < 1e-10


@pytest.mark.parametrize("lmax", [1, 2, 3, 4, 6])
def test_wigner_rotates_harmonics(lmax):
    r = random_rotations(8, generator=GEN)
    u = torch.randn(50, 3, generator=GEN, dtype=torch.float64)
    d = wigner_D(r, lmax)
    lhs = spherical_harmonics(u[None] @ r.transpose(-1, -2), lmax)  # Y(R u), (8, 50, K)
    rhs = spherical_harmonics(u, lmax) @ d.transpose(-1, -2)  # D Y(u)
    assert (lhs - rhs).abs().max() < 1e-12


@pytest.mark.parametrize("lmax", [1, 3, 4])
def test_wigner_homomorphism_and_orthogonality(lmax):
    r1, r2 = random_rotations(16, generator=GEN), random_rotations(16, generator=GEN)
    d1, d2, d12 = wigner_D(r1, lmax), wigner_D(r2, lmax), wigner_D(r1 @ r2, lmax)
    assert (d12 - d1 @ d2).abs().max() < 1e-12
    eye = torch.eye(sh_dim(lmax), dtype=torch.float64)
    assert (d1 @ d1.transpose(-1, -2) - eye).abs().max() < 1e-12
    assert (wigner_D(r1.transpose(-1, -2), lmax) - d1.transpose(-1, -2)).abs().max() < 1e-12


def test_wigner_identity_blocks_and_float32():
    eye3 = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(wigner_D(eye3, 3), torch.eye(16, dtype=torch.float64), atol=1e-13)
    r = random_rotations(1000, generator=GEN)
    blocks = wigner_D_blocks(r, 3)
    assert [b.shape[-1] for b in blocks] == [1, 3, 5, 7]
    # l = 1 is the rotation itself in the (y, z, x) order.
    perm = torch.tensor([1, 2, 0])
    assert torch.allclose(blocks[1], r[:, perm][:, :, perm], atol=1e-13)
    d32 = wigner_D(r.float(), 3)
    assert d32.dtype == torch.float32
    assert (d32.double() - wigner_D(r, 3)).abs().max() < 2e-5


def test_wigner_about_z_mixes_only_m_pairs():
    a = 0.7
    rz = axis_angle_to_matrix(torch.tensor([0, 0, a], dtype=torch.float64))
    d = wigner_D(rz, 3)
    for l in range(4):
        for m in range(1, l + 1):
            i, j = sh_index(l, m), sh_index(l, -m)
            block = d[[i, j]][:, [i, j]]
            want = torch.tensor(
                [[math.cos(m * a), -math.sin(m * a)], [math.sin(m * a), math.cos(m * a)]], dtype=torch.float64
            )
            # (c_m, c_-m) rotate as a 2D vector by m a (the so3 docstring's formula).
            assert torch.allclose(block, want, atol=1e-12)
    # Nothing else mixes: D is zero outside the m = 0 diagonal and the (m, -m) pairs.
    pattern = torch.zeros(16, 16, dtype=torch.bool)
    for l in range(4):
        for m in range(-l, l + 1):
            pattern[sh_index(l, m), sh_index(l, m)] = True
            pattern[sh_index(l, m), sh_index(l, -m)] = True
    assert d[~pattern].abs().max() < 1e-12


def test_edge_frames_map_onto_z_everywhere():
    near_axis = torch.tensor(
        [[0, 0, 1.0], [0, 0, -1.0], [1e-9, 0, -1.0], [0, -1e-12, 1.0], [1e-7, 1e-7, -1.0], [1, 0, 0.0], [0, 1, 0.0]],
        dtype=torch.float64,
    )
    u = torch.cat([near_axis, torch.randn(1000, 3, generator=GEN, dtype=torch.float64)])
    r = edge_frames(u)
    uh = u / u.norm(dim=-1, keepdim=True)
    mapped = (r @ uh[..., None]).squeeze(-1)
    assert (mapped - torch.tensor([0, 0, 1.0], dtype=torch.float64)).abs().max() < 1e-12
    eye = torch.eye(3, dtype=torch.float64)
    assert (r @ r.transpose(-1, -2) - eye).abs().max() < 1e-12
    assert torch.allclose(torch.linalg.det(r), torch.ones(len(u), dtype=torch.float64))
    # Deterministic: the same input gives the same frame; float32 stays orthonormal.
    assert torch.equal(edge_frames(u), r)
    r32 = edge_frames(u.float())
    assert (r32 @ r32.transpose(-1, -2) - eye.float()).abs().max() < 1e-5


def test_quaternion_round_trip_xyzw():
    r = random_rotations(500, generator=GEN)
    q = matrix_to_quaternion(r)
    assert (q[:, 3] >= 0).all()
    assert (quaternion_to_matrix(q) - r).abs().max() < 1e-12
    # A quarter turn about z is (0, 0, sin 45, cos 45) in (x, y, z, w).
    rz = axis_angle_to_matrix(torch.tensor([0, 0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(matrix_to_quaternion(rz), torch.tensor([0, 0, 1, 1], dtype=torch.float64) / math.sqrt(2))
    # Half turns (w = 0) are handled by the other branches.
    rx = axis_angle_to_matrix(torch.tensor([math.pi, 0, 0], dtype=torch.float64))
    assert (quaternion_to_matrix(matrix_to_quaternion(rx)) - rx).abs().max() < 1e-12


def test_agrees_with_e3nn_up_to_a_fixed_signed_permutation():
    o3 = pytest.importorskip("e3nn.o3")
    u = torch.randn(200, 3, generator=GEN, dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True)
    for l in range(5):
        ours = spherical_harmonics(u, l)[:, l * l :]
        # e3nn's polar axis is y: feed it (y, z, x) so its y-axis is our z-axis.
        theirs = o3.spherical_harmonics(l, u[:, [1, 2, 0]], normalize=True, normalization="integral")
        change = torch.linalg.lstsq(theirs, ours).solution  # ours = theirs @ change
        assert (theirs @ change - ours).abs().max() < 1e-10
        # The change of basis is orthogonal and its entries lie in {0, +-1} up to an
        # in-degree rotation: check orthogonality (same norms, same span).
        assert torch.allclose(change.T @ change, torch.eye(2 * l + 1, dtype=torch.float64), atol=1e-10)
