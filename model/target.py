"""Target selection: grasps on one object only (the object-centric ``k = 1`` mode).

A target is an axis-aligned box (world frame, metres) or indices into the caller's
input cloud (e.g. a segmentation mask). The pipeline then builds one neighbourhood
centred on the target (the centroid of its preprocessed points) and keeps only grasps
whose contact is a target point.

Preprocessing moves and merges points (crop, outlier removal, voxels), so indices are
carried to the preprocessed cloud by distance: a preprocessed point belongs to the
target when an input target point lies within ``match_distance`` of it (default: the
voxel diagonal, the farthest a voxel centroid lies from the points it merged). Along
the target's border this can take in points of a touching object within one voxel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .cloud import Workspace
from .errors import EmptyCloudError, InvalidInputError

__all__ = ["Target", "target_center", "target_mask"]


@dataclass(frozen=True)
class Target:
    """Exactly one of ``box`` (a :class:`~orbitgrasp.model.cloud.Workspace`) or ``indices``.

    Attributes:
        box: the object's axis-aligned bounding box, world frame.
        indices: ``(T,)`` rows of the input cloud that belong to the object.
    """

    box: Workspace | None = None
    indices: np.ndarray | None = None

    def __post_init__(self) -> None:
        if (self.box is None) == (self.indices is None):
            raise InvalidInputError("a target is either a box or indices, not both or neither", field="target")
        if self.box is not None and not isinstance(self.box, Workspace):
            raise InvalidInputError("target box must be a Workspace", field="target.box")
        if self.indices is not None:
            idx = np.asarray(self.indices)
            if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
                raise InvalidInputError(
                    "target indices must be a non-empty 1-D array of integers", field="target.indices"
                )
            object.__setattr__(self, "indices", idx.astype(np.int64))


def target_mask(
    cloud_points: np.ndarray,
    target: Target,
    input_points: np.ndarray,
    *,
    match_distance: float,
) -> np.ndarray:
    """``(M,)`` bool: which preprocessed points belong to the target.

    Args:
        cloud_points: ``(M, 3)`` the preprocessed cloud.
        target: the target.
        input_points: ``(N, 3)`` the cloud as the caller sent it (``indices`` refer to it).
        match_distance: see the module docstring (metres, > 0).

    Raises:
        InvalidInputError: an index outside ``[0, N)`` (field ``target.indices``).
        EmptyCloudError: no preprocessed point belongs to the target (field ``target``).
    """
    if target.box is not None:
        mask = target.box.contains(cloud_points)
    else:
        idx = target.indices
        n = input_points.shape[0]
        if idx.min() < 0 or idx.max() >= n:
            raise InvalidInputError(
                f"target indices must lie in [0, {n}) (the points sent), got {int(idx.min())}..{int(idx.max())}",
                field="target.indices",
            )
        if not (math.isfinite(match_distance) and match_distance > 0):
            raise InvalidInputError(f"match_distance must be > 0, got {match_distance}", field="match_distance")
        d, _ = cKDTree(input_points[idx]).query(cloud_points, k=1, distance_upper_bound=match_distance)
        mask = np.isfinite(d)
    if not mask.any():
        raise EmptyCloudError("no point of the preprocessed cloud belongs to the target", field="target")
    return mask


def target_center(cloud_points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``(1, 3)`` the centre of the target's neighbourhood: the centroid of its points."""
    return cloud_points[mask].astype(np.float64).mean(axis=0, keepdims=True)
