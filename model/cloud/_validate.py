"""Validation of point and normal arrays at the edge of :mod:`orbitgrasp.model.cloud`.

Every check raises a typed error from :mod:`orbitgrasp.model.errors` that names the
offending field; nothing is dropped or repaired silently.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import EmptyCloudError, InvalidInputError, NonFiniteError, ZeroNormalError

__all__ = ["MIN_NORMAL_LENGTH", "validate_normals", "validate_points"]

#: Normals shorter than this (before normalisation) are rejected as zero.
MIN_NORMAL_LENGTH = 1e-6


def _as_real_array(values: Any, field: str, expected: str) -> np.ndarray:
    """``values`` (numpy, torch, nested sequences) as a real numpy array, no copy if possible."""
    if isinstance(values, Tensor):
        values = values.detach().cpu()
        if values.dtype == torch.bfloat16:  # numpy has no bfloat16
            values = values.float()
        arr = values.numpy()
    else:
        try:
            arr = np.asarray(values)
        except (ValueError, TypeError) as exc:  # ragged nested lists, unconvertible objects
            raise InvalidInputError(
                f"{field} must be an array of shape {expected}; could not convert: {exc}",
                field=field,
            ) from exc
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        raise InvalidInputError(
            f"{field} must hold real numbers (float or int), got dtype {arr.dtype}", field=field
        )
    return arr


def _nonfinite_rows(arr: np.ndarray) -> int:
    """Number of rows of a 2D array with at least one NaN or infinite entry."""
    return int((~np.isfinite(arr)).any(axis=1).sum())


def validate_points(points: Any, *, field: str = "points") -> np.ndarray:
    """Check a point cloud and return it as a ``(N, 3)`` float32 C-contiguous array.

    Args:
        points: ``(N, 3)`` coordinates (metres, any frame) as a numpy array, a torch
            tensor (any device) or nested sequences; float or integer dtype.
        field: name reported in errors.

    Returns:
        ``(N, 3)`` float32, ``N >= 1``, all finite. May share memory with ``points``
        when that already is a float32 C-contiguous numpy array (it is never modified).

    Raises:
        InvalidInputError: not convertible, non-real dtype, or shape other than ``(N, 3)``.
        EmptyCloudError: ``N == 0`` (also for an empty sequence ``[]``).
        NonFiniteError: NaN or inf entries (also float64 values that overflow float32);
            ``count`` is the number of bad rows.
    """
    arr = _as_real_array(points, field, "(N, 3)")
    if arr.size == 0 and (arr.ndim == 1 or (arr.ndim == 2 and arr.shape[1] == 3)):
        raise EmptyCloudError(f"{field} is empty (0 points)", field=field)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInputError(
            f"{field} must have shape (N, 3), got {tuple(arr.shape)}", field=field
        )
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.ascontiguousarray(arr, dtype=np.float32)
    bad = _nonfinite_rows(out)
    if bad:
        raise NonFiniteError(
            f"{field} has {bad} of {len(out)} rows with NaN or inf (or beyond float32 range)",
            field=field,
            count=bad,
        )
    return out


def validate_normals(normals: Any, n_points: int, *, field: str = "normals") -> np.ndarray:
    """Check normals for ``n_points`` points and return them normalised.

    Args:
        normals: ``(n_points, 3)`` vectors (numpy, torch or nested sequences), float or int.
        n_points: number of points the normals belong to.
        field: name reported in errors.

    Returns:
        ``(n_points, 3)`` float32 unit vectors (normalised in float64, a new array).

    Raises:
        InvalidInputError: non-real dtype or shape other than ``(n_points, 3)``.
        NonFiniteError: NaN or inf entries; ``count`` = bad rows.
        ZeroNormalError: rows with Euclidean length below :data:`MIN_NORMAL_LENGTH`;
            ``count`` = how many.
    """
    arr = _as_real_array(normals, field, f"({n_points}, 3)")
    if arr.ndim != 2 or arr.shape != (n_points, 3):
        raise InvalidInputError(
            f"{field} must have shape ({n_points}, 3) to match the points, got {tuple(arr.shape)}",
            field=field,
        )
    with np.errstate(over="ignore", invalid="ignore"):
        arr64 = np.asarray(arr, dtype=np.float64)
    bad = _nonfinite_rows(arr64)
    if bad:
        raise NonFiniteError(
            f"{field} has {bad} of {n_points} rows with NaN or inf", field=field, count=bad
        )
    length = np.linalg.norm(arr64, axis=1)
    zero = int((length < MIN_NORMAL_LENGTH).sum())
    if zero:
        raise ZeroNormalError(
            f"{field} has {zero} of {n_points} vectors shorter than {MIN_NORMAL_LENGTH:g}",
            field=field,
            count=zero,
        )
    return (arr64 / length[:, None]).astype(np.float32)


def _check_points_tensor(points: Tensor, field: str) -> Tensor:
    """Torch-side twin of :func:`validate_points` that keeps the tensor on its device.

    Returns ``points`` unchanged (floating dtype kept); raises like :func:`validate_points`.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        if points.numel() == 0:
            raise EmptyCloudError(f"{field} is empty (0 points)", field=field)
        raise InvalidInputError(
            f"{field} must have shape (N, 3), got {tuple(points.shape)}", field=field
        )
    if not points.is_floating_point():
        raise InvalidInputError(
            f"{field} must be a floating tensor, got {points.dtype}", field=field
        )
    if points.shape[0] == 0:
        raise EmptyCloudError(f"{field} is empty (0 points)", field=field)
    bad = int((~torch.isfinite(points)).any(dim=1).sum())
    if bad:
        raise NonFiniteError(f"{field} has {bad} rows with NaN or inf", field=field, count=bad)
    return points


def _check_normals_tensor(normals: Tensor, n_points: int, field: str) -> Tensor:
    """Torch-side twin of :func:`validate_normals`: returns unit normals on the same device."""
    if normals.shape != (n_points, 3):
        raise InvalidInputError(
            f"{field} must have shape ({n_points}, 3) to match the points, "
            f"got {tuple(normals.shape)}",
            field=field,
        )
    if not normals.is_floating_point():
        raise InvalidInputError(
            f"{field} must be a floating tensor, got {normals.dtype}", field=field
        )
    bad = int((~torch.isfinite(normals)).any(dim=1).sum())
    if bad:
        raise NonFiniteError(f"{field} has {bad} rows with NaN or inf", field=field, count=bad)
    length = normals.norm(dim=1)
    zero = int((length < MIN_NORMAL_LENGTH).sum())
    if zero:
        raise ZeroNormalError(
            f"{field} has {zero} vectors shorter than {MIN_NORMAL_LENGTH:g}",
            field=field,
            count=zero,
        )
    return normals / length[:, None]
