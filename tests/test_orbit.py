"""The orbit, hand frames, pose decoding and the equivariance helper itself."""

import math

import pytest
import torch

from orbitgrasp.model.grasp import PANDA, GripperSpec
from orbitgrasp.model.orbit import (
    hand_rotations,
    orbit_directions,
    orbit_logits,
    table_backoff,
    tcp_positions,
    upward_approach_mask,
)
from orbitgrasp.model.so3 import random_rotations, sh_dim, spherical_harmonics, wigner_D
from orbitgrasp.model.testing import INVARIANT, POINTS, VECTORS, assert_equivariant, sh_rep

GEN = torch.Generator().manual_seed(7)


def _normals(n: int) -> torch.Tensor:
    v = torch.randn(n, 3, generator=GEN, dtype=torch.float64)
    v = torch.cat([v, torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1, 0, 0.0]], dtype=torch.float64)])
    return v / v.norm(dim=-1, keepdim=True)


def test_orbit_is_the_circle_perpendicular_to_the_normal():
    n = _normals(100)
    d = orbit_directions(n, 36)
    assert d.shape == (103, 36, 3)
    assert torch.allclose(d.norm(dim=-1), torch.ones(103, 36, dtype=torch.float64))
    assert (d @ n[:, :, None]).abs().max() < 1e-12
    # Evenly spaced: consecutive directions are 10 degrees apart.
    cos_step = (d * d.roll(-1, dims=1)).sum(-1)
    assert torch.allclose(cos_step, torch.full_like(cos_step, math.cos(math.radians(10))))


def test_stratified_orbit_is_seeded_and_stays_on_the_circle():
    n = _normals(20)
    a = orbit_directions(n, 36, generator=torch.Generator().manual_seed(3))
    b = orbit_directions(n, 36, generator=torch.Generator().manual_seed(3))
    c = orbit_directions(n, 36)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert (a @ n[:, :, None]).abs().max() < 1e-12


def test_hand_rotation_is_right_handed_with_y_along_the_normal():
    n = _normals(50)
    d = orbit_directions(n, 12)
    r = hand_rotations(n, d)
    assert r.shape == (53, 12, 3, 3)
    det = torch.linalg.det(r)
    assert torch.allclose(det, torch.ones_like(det))  # the paper's r1 = -n x r3 would give -1
    assert torch.allclose(r[..., :, 1], n[:, None].expand_as(d))
    assert torch.allclose(r[..., :, 2], d)
    eye = torch.eye(3, dtype=torch.float64)
    assert (r.transpose(-1, -2) @ r - eye).abs().max() < 1e-12


def test_orbit_logits_are_one_matmul_against_the_basis():
    n = _normals(5)
    d = orbit_directions(n, 36)
    c = torch.randn(8, 16, generator=GEN, dtype=torch.float64)
    got = orbit_logits(c, d)
    want = torch.einsum("nak,nk->na", spherical_harmonics(d, 3), c)
    assert torch.allclose(got, want)
    with pytest.raises(ValueError, match="lmax"):
        orbit_logits(torch.zeros(8, 15, dtype=torch.float64), d)


def test_qualities_are_invariant_on_the_rotated_orbit():
    """Rotating coefficients by D(g) and directions by g leaves the logits unchanged."""
    n = _normals(30)
    d = orbit_directions(n, 36)
    c = torch.randn(33, 16, generator=GEN, dtype=torch.float64)
    assert_equivariant(orbit_logits, [(c, sh_rep(3)), (d, VECTORS)], INVARIANT, translate=False)


def test_tcp_offset_puts_the_near_finger_clear_of_the_contact():
    p = torch.tensor([[0.1, 0.2, 0.1]], dtype=torch.float64)
    n = torch.tensor([[1.0, 0, 0]], dtype=torch.float64)
    tcp = tcp_positions(p, n)
    assert torch.allclose(tcp, p - 0.032 * n)
    near_finger = tcp + PANDA.max_opening / 2 * n
    assert torch.allclose(near_finger - p, PANDA.contact_clearance * n)
    with pytest.raises(ValueError):
        GripperSpec(contact_clearance=0.05)


def test_upward_approaches_are_dropped_beyond_fifteen_degrees():
    up15 = math.radians(15)
    dirs = torch.tensor(
        [[0, 0, -1.0], [1, 0, 0.0], [math.cos(up15 - 0.01), 0, math.sin(up15 - 0.01)],
         [math.cos(up15 + 0.01), 0, math.sin(up15 + 0.01)], [0, 0, 1.0]],
        dtype=torch.float64,
    )
    assert upward_approach_mask(dirs).tolist() == [True, True, True, False, False]


def test_table_backoff_moves_up_in_half_millimetre_steps_and_rejects_beyond_the_limit():
    table = 0.05
    # Top-down grasp (z = -e_z): the fingertips are tip_ahead_of_tcp below the TCP,
    # and the box ends there, so its lowest point is the fingertip level.
    tip = PANDA.tip_ahead_of_tcp
    r = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=torch.float64)
    assert torch.isclose(torch.linalg.det(r), torch.tensor(1.0, dtype=torch.float64))
    pos = torch.stack([
        torch.tensor([0.1, 0.1, table + tip + 0.001], dtype=torch.float64),  # already clear
        torch.tensor([0.1, 0.1, table + tip - 0.0031], dtype=torch.float64),  # needs 3.5 mm
        torch.tensor([0.1, 0.1, table + tip - 0.0100], dtype=torch.float64),  # needs 10 mm: rejected
    ])
    rot = r.expand(3, 3, 3)
    moved, valid = table_backoff(pos, rot, table)
    assert valid.tolist() == [True, True, False]
    assert torch.allclose(moved[0], pos[0])
    assert moved[1, 2] - pos[1, 2] == pytest.approx(0.0035)
    assert torch.allclose(moved[2], pos[2])


def test_assert_equivariant_catches_a_non_equivariant_function():
    x = torch.randn(10, 3, dtype=torch.float64)
    assert_equivariant(lambda p: p - p.mean(0), [(x, POINTS)], VECTORS)
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(lambda p: p * torch.tensor([1.0, 2.0, 3.0], dtype=p.dtype), [(x, VECTORS)], VECTORS)
    with pytest.raises(AssertionError):  # translation is applied to points
        assert_equivariant(lambda p: p, [(x, POINTS)], VECTORS)
    # SH features on an axis other than the last.
    r = random_rotations(1, generator=GEN)[0]
    feats = torch.randn(4, sh_dim(2), 5, dtype=torch.float64)
    rotated = sh_rep(2, axis=-2).apply(feats, r, torch.zeros(3))
    assert torch.allclose(rotated, wigner_D(r, 2) @ feats)
