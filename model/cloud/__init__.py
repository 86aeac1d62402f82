"""Point-cloud geometry: validation, scene preprocessing, neighbour search, neighbourhoods.

Frames are z-up, metres (rotation conventions: :mod:`orbitgrasp.model.so3`). Scene-scale
preprocessing (up to ~300k points) is numpy + scipy (``cKDTree``) and returns numpy
arrays; the batched neighbour operations the network uses (:func:`farthest_point_sampling`,
:func:`knn`, :func:`radius_neighbors`) and :func:`build_neighbourhoods` are plain torch
and run on any device. Ragged batches are sorted segment-id vectors (see
:func:`segment_offsets`). Bad input raises the typed errors of :mod:`orbitgrasp.model.errors`.
"""

from ._neighbourhoods import (
    NeighbourhoodConfig,
    Neighbourhoods,
    NeighbourhoodStats,
    build_neighbourhoods,
)
from ._preprocess import (
    Cloud,
    NormalEstimate,
    NormalEstimationConfig,
    PreprocessConfig,
    PreprocessStats,
    RadiusOutlierConfig,
    StatisticalOutlierConfig,
    VoxelGrid,
    Workspace,
    crop_to_workspace,
    estimate_normals,
    preprocess,
    radius_outlier_mask,
    statistical_outlier_mask,
    voxel_downsample,
)
from ._search import (
    BLOCK_ENTRIES,
    farthest_point_sampling,
    knn,
    offsets_to_batch,
    radius_neighbors,
    segment_offsets,
)
from ._validate import MIN_NORMAL_LENGTH, validate_normals, validate_points

__all__ = [
    "BLOCK_ENTRIES",
    "MIN_NORMAL_LENGTH",
    "Cloud",
    "NeighbourhoodConfig",
    "NeighbourhoodStats",
    "Neighbourhoods",
    "NormalEstimate",
    "NormalEstimationConfig",
    "PreprocessConfig",
    "PreprocessStats",
    "RadiusOutlierConfig",
    "StatisticalOutlierConfig",
    "VoxelGrid",
    "Workspace",
    "build_neighbourhoods",
    "crop_to_workspace",
    "estimate_normals",
    "farthest_point_sampling",
    "knn",
    "offsets_to_batch",
    "preprocess",
    "radius_neighbors",
    "radius_outlier_mask",
    "segment_offsets",
    "statistical_outlier_mask",
    "validate_normals",
    "validate_points",
    "voxel_downsample",
]
