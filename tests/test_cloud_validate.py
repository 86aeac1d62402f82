"""validate_points / validate_normals: each bad input raises its typed error, field and count."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orbitgrasp.model.cloud import validate_normals, validate_points
from orbitgrasp.model.errors import (
    EmptyCloudError,
    InvalidInputError,
    NonFiniteError,
    OrbitGraspError,
    ZeroNormalError,
)

RNG = np.random.default_rng(0)
PTS = RNG.normal(size=(17, 3))


@pytest.mark.parametrize(
    "value",
    [
        PTS,
        PTS.astype(np.float32),
        torch.from_numpy(PTS),
        torch.from_numpy(PTS).float().requires_grad_(),
        PTS.tolist(),
        (PTS * 100).astype(np.int64),
        torch.from_numpy(PTS).to(torch.bfloat16),
    ],
    ids=["f64", "f32", "torch64", "torch32-grad", "list", "int", "bf16"],
)
def test_accepts_numpy_torch_lists(value):
    out = validate_points(value)
    assert out.dtype == np.float32 and out.shape == (17, 3) and out.flags.c_contiguous
    ref = np.asarray(
        value.detach().float() if isinstance(value, torch.Tensor) else value, dtype=np.float32
    )
    np.testing.assert_array_equal(out, ref)


def test_does_not_modify_input():
    a = PTS.copy()
    validate_points(a)
    validate_normals(a, 17)
    np.testing.assert_array_equal(a, PTS)


@pytest.mark.parametrize(
    "value",
    [
        np.zeros((5, 2)),
        np.zeros((5, 4)),
        np.zeros((5, 3, 1)),
        np.zeros(3),
        np.float64(1.0),
        np.zeros((0, 4)),
        [[1, 2, 3], [4, 5]],
    ],
    ids=["N2", "N4", "N31", "vector", "scalar", "0x4", "ragged"],
)
def test_wrong_shape(value):
    with pytest.raises(InvalidInputError) as e:
        validate_points(value, field="scene")
    assert e.value.field == "scene"
    assert "(N, 3)" in str(e.value)


@pytest.mark.parametrize(
    "value",
    [
        np.zeros((4, 3), dtype=bool),
        np.zeros((4, 3), dtype=complex),
        np.full((4, 3), "a"),
        np.array([[None, 1, 2]] * 4, dtype=object),
    ],
    ids=["bool", "complex", "str", "object"],
)
def test_wrong_dtype(value):
    with pytest.raises(InvalidInputError) as e:
        validate_points(value)
    assert e.value.field == "points"


@pytest.mark.parametrize(
    "value", [np.zeros((0, 3)), [], torch.zeros(0, 3)], ids=["0x3", "list", "torch"]
)
def test_empty(value):
    with pytest.raises(EmptyCloudError) as e:
        validate_points(value, field="cloud")
    assert e.value.field == "cloud"


def test_nonfinite_counts_rows():
    a = PTS.copy()
    a[1, 0] = np.nan
    a[1, 2] = np.inf  # same row: counted once
    a[4, 1] = -np.inf
    a[9] = np.nan
    a[11, 2] = 1e39  # finite in float64, inf in float32
    with pytest.raises(NonFiniteError) as e:
        validate_points(a)
    assert e.value.count == 4 and e.value.field == "points"
    with pytest.raises(NonFiniteError) as e:
        validate_points(torch.from_numpy(a))
    assert e.value.count == 4


def test_errors_are_value_errors():
    with pytest.raises(ValueError):
        validate_points(np.zeros((2, 2)))
    assert issubclass(NonFiniteError, OrbitGraspError)


def test_normals_are_normalised():
    n = RNG.normal(size=(17, 3)) * 5
    out = validate_normals(n, 17)
    assert out.dtype == np.float32 and out.shape == (17, 3)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(out, n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-6)
    out_t = validate_normals(torch.from_numpy(n), 17)
    np.testing.assert_array_equal(out, out_t)


@pytest.mark.parametrize("shape", [(16, 3), (17, 2), (17, 3, 1), (3,)])
def test_normals_shape_must_match(shape):
    with pytest.raises(InvalidInputError) as e:
        validate_normals(np.ones(shape), 17, field="n")
    assert e.value.field == "n" and "(17, 3)" in str(e.value)


def test_normals_dtype():
    with pytest.raises(InvalidInputError):
        validate_normals(np.ones((17, 3), dtype=bool), 17)


def test_normals_nonfinite_count():
    n = np.ones((17, 3))
    n[[2, 3, 3, 16], [0, 0, 1, 2]] = np.nan
    with pytest.raises(NonFiniteError) as e:
        validate_normals(n, 17)
    assert e.value.count == 3 and e.value.field == "normals"


def test_normals_zero_count():
    n = np.ones((17, 3))
    n[5] = 0.0
    n[7] = [1e-7, 0.0, 0.0]  # shorter than 1e-6
    n[8] = [2e-6, 0.0, 0.0]  # long enough
    with pytest.raises(ZeroNormalError) as e:
        validate_normals(n, 17)
    assert e.value.count == 2 and e.value.field == "normals"
