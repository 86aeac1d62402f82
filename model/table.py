"""The table plane: given by the caller, fitted to the cloud, or the lowest point.

Frames are z-up (world or robot base), metres; the table is a horizontal plane
``z = height``. Its height serves twice in the pipeline: neighbourhood centres are
drawn above it (:func:`orbitgrasp.model.cloud.build_neighbourhoods`), and the finger
boxes of a grasp are kept above it (:func:`orbitgrasp.model.orbit.table_backoff`).

:func:`fit_table` is deterministic (no random sampling): among the points whose normal
is close to vertical, it takes the horizontal band of width ``2 * band`` holding the
most of them (the lowest such band on a tie), checks the least-squares plane through
the band's points for tilt, and reports the median height of the band.

:func:`level_normals_near_table` (:class:`TableNormals`, off by default) corrects the
normals of the points just above a known table, whose PCA neighbourhoods take in table
points and tilt them towards vertical. :func:`horizontal_rims` (:class:`RimNormals`)
decodes the grasps of the rims of flat objects, whose normals still
lean up after that, with horizontal normals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from .errors import InvalidInputError

__all__ = [
    "RimNormals",
    "TableEstimate",
    "TableFitConfig",
    "TableNormals",
    "fit_table",
    "horizontal_rims",
    "level_normals_near_table",
    "resolve_table",
]

TableSource = Literal["given", "fit", "lowest"]


@dataclass(frozen=True)
class TableFitConfig:
    """Thresholds of :func:`fit_table`.

    Attributes:
        max_tilt_deg: a point is a table candidate when its normal is within this of
            vertical (either sign, normals may face a camera below); the fitted plane
            must also be within this of horizontal.
        band: half-width of the horizontal inlier band about the plane, metres.
        min_inliers: fewer band points than this: no table found.
        min_fraction: nor when the band holds less than this fraction of the cloud.
    """

    max_tilt_deg: float = 15.0
    band: float = 0.004
    min_inliers: int = 50
    min_fraction: float = 0.05

    def __post_init__(self) -> None:
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise InvalidInputError(
                f"max_tilt_deg must lie in (0, 90), got {self.max_tilt_deg}", field="max_tilt_deg"
            )
        if not (math.isfinite(self.band) and self.band > 0):
            raise InvalidInputError(f"band must be > 0, got {self.band}", field="band")
        if self.min_inliers < 3:
            raise InvalidInputError(
                f"min_inliers must be >= 3, got {self.min_inliers}", field="min_inliers"
            )
        if not 0.0 <= self.min_fraction <= 1.0:
            raise InvalidInputError(
                f"min_fraction must lie in [0, 1], got {self.min_fraction}", field="min_fraction"
            )


@dataclass(frozen=True)
class TableNormals:
    """The band above the table where :func:`level_normals_near_table` corrects normals.

    Attributes:
        low, high: the band, metres above the table: points with
            ``low < z - table < high`` (by default 1 mm to 15 mm, the OrbitGrasp
            reference code's band).
        nudge: a taken z with ``nudge < |z| < 2 nudge`` moves ``nudge`` towards 0 (the
            reference code's 0.1); 0 leaves it as it is.
    """

    low: float = 0.001
    high: float = 0.015
    nudge: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and 0.0 <= self.low < self.high):
            raise InvalidInputError(
                f"the near-table band needs 0 <= low < high, got low={self.low}, high={self.high}",
                field="table_normals",
            )
        if not 0.0 <= self.nudge <= 0.5:
            raise InvalidInputError(f"nudge must lie in [0, 0.5], got {self.nudge}", field="table_normals")


def level_normals_near_table(
    points: np.ndarray,
    normals: np.ndarray,
    horizontal_z: np.ndarray,
    table_height: float,
    config: TableNormals = TableNormals(),
) -> np.ndarray:
    """Normals with the tilt of the near-table points taken from their most horizontal one.

    A point just above the table (``config.low < z - table_height < config.high``), such
    as the side of a flat object, gets a PCA normal that leans towards vertical: its
    4 cm neighbourhood holds table points. For each such voxel the z component is
    replaced by that of the most horizontal normal estimated inside the voxel before
    averaging (``horizontal_z``, :attr:`orbitgrasp.model.cloud.Cloud.horizontal_z`),
    nudged towards 0 by ``config.nudge`` where ``nudge < |z| < 2 nudge``, and the
    horizontal part is rescaled so that the normal stays a unit vector pointing the same
    way in x, y. A normal with no horizontal part (``|n_xy| < 1e-6``) is kept. (The
    OrbitGrasp reference code applies this step when it generates training data.)

    Args:
        points: ``(M, 3)`` z-up points, metres; normals: ``(M, 3)`` unit.
        horizontal_z: ``(M,)`` per point, the z of its voxel's most horizontal normal.
        table_height: z of a known table, metres.

    Returns:
        ``(M, 3)`` float32 unit normals (a new array; the input is left as it is).
    """
    n = np.array(normals, dtype=np.float64)
    height = np.asarray(points, dtype=np.float64)[:, 2] - float(table_height)
    xy = np.linalg.norm(n[:, :2], axis=1)
    rows = np.flatnonzero((height > config.low) & (height < config.high) & (xy >= 1e-6))
    z = np.clip(np.asarray(horizontal_z, dtype=np.float64)[rows], -1.0, 1.0)
    nudged = (np.abs(z) > config.nudge) & (np.abs(z) < 2.0 * config.nudge)
    z[nudged] -= np.sign(z[nudged]) * config.nudge
    n[rows, :2] *= (np.sqrt(1.0 - z * z) / xy[rows])[:, None]
    n[rows, 2] = z
    return n.astype(np.float32)


@dataclass(frozen=True)
class RimNormals:
    """Which contacts :func:`horizontal_rims` decodes with a horizontal normal, and when.

    The side of an object 1-2 cm tall has no point whose 4 cm PCA neighbourhood is not
    mostly top face and table, so even levelled (:class:`TableNormals`) its normals lean
    up, and a finger pair closing along one puts a fingertip into the table. Only the
    orbit is decoded with the horizontal normal: the network's input, and with it every
    other grasp, is unchanged.

    Attributes:
        below: a contact whose normal has ``|z| < below`` is a rim; top faces (``|z|``
            near 1) are not.
        low, high: the band, metres above the table: ``low < z - table < high``
            (1 to 15 mm, the band of :class:`TableNormals`).
        fallback: decode the rims so only where the plain decoding leaves no grasp
            (the default); ``False``: always.
    """

    below: float = 0.5
    low: float = 0.001
    high: float = 0.015
    fallback: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.below < 1.0:
            raise InvalidInputError(f"rim_normals.below must lie in (0, 1), got {self.below}", field="rim_normals")
        if not (math.isfinite(self.low) and math.isfinite(self.high) and 0.0 <= self.low < self.high):
            raise InvalidInputError(
                f"the rim band needs 0 <= low < high, got low={self.low}, high={self.high}", field="rim_normals"
            )


def horizontal_rims(
    contacts: Tensor, normals: Tensor, table_height: float, config: RimNormals = RimNormals()
) -> tuple[Tensor, Tensor]:
    """Normals for decoding, with the rims' made horizontal.

    Args:
        contacts: ``(P, 3)`` z-up points, metres; normals: ``(P, 3)`` unit.
        table_height: z of a known table, metres.

    Returns:
        ``(normals (P, 3), rim (P,) bool)``: a new tensor in which each rim's normal
        (:class:`RimNormals`; with a horizontal part of at least 1e-6) is its horizontal
        part made unit, and which rows those are.
    """
    height = contacts[:, 2] - table_height
    xy = torch.linalg.vector_norm(normals[:, :2], dim=1)
    rim = (height > config.low) & (height < config.high) & (normals[:, 2].abs() < config.below) & (xy >= 1e-6)
    flat = normals.clone()
    flat[:, 2] = 0.0
    flat[:, :2] /= xy.clamp_min(1e-6)[:, None]
    return torch.where(rim[:, None], flat, normals), rim


@dataclass(frozen=True)
class TableEstimate:
    """The table plane the pipeline used.

    Attributes:
        height: world z of the plane, metres.
        source: ``"given"`` by the caller, ``"fit"`` by :func:`fit_table`, or
            ``"lowest"``: the lowest cloud point (no table given, none fitted or found).
        inliers: points in the fitted band (0 unless ``source == "fit"``).
        tilt_deg: tilt of the least-squares plane through the band (``None`` unless fitted).
    """

    height: float
    source: TableSource
    inliers: int = 0
    tilt_deg: float | None = None

    @property
    def known(self) -> bool:
        """Whether the height describes a real table (given or fitted), not just the lowest point."""
        return self.source != "lowest"


def fit_table(points: np.ndarray, normals: np.ndarray, config: TableFitConfig = TableFitConfig()) -> TableEstimate | None:
    """The horizontal table plane of a z-up cloud, or ``None`` where none is seen.

    Args:
        points: ``(N, 3)`` world points, metres (a preprocessed cloud).
        normals: ``(N, 3)`` unit normals of the points.
        config: thresholds.

    Returns:
        ``TableEstimate(source="fit")``, or ``None`` when fewer than
        ``max(min_inliers, min_fraction * N)`` near-vertical-normal points share one band,
        or the plane through them is tilted more than ``max_tilt_deg``.
    """
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    n = pts.shape[0]
    needed = max(config.min_inliers, math.ceil(config.min_fraction * n))
    vertical = np.abs(nrm[:, 2]) >= math.cos(math.radians(config.max_tilt_deg))
    cand = pts[vertical]
    if cand.shape[0] < needed:
        return None
    order = np.argsort(cand[:, 2], kind="stable")
    cand = cand[order]
    z = cand[:, 2]
    # Points in [z_i, z_i + 2 band] for every i; argmax picks the lowest band on a tie.
    counts = np.searchsorted(z, z + 2.0 * config.band, side="right") - np.arange(z.shape[0])
    start = int(np.argmax(counts))
    band = cand[start : start + int(counts[start])]
    if band.shape[0] < needed:
        return None
    # Least-squares plane z = a x + b y + c through the band: its tilt must be small.
    design = np.column_stack([band[:, 0], band[:, 1], np.ones(band.shape[0])])
    (a, b, _), *_ = np.linalg.lstsq(design, band[:, 2], rcond=None)
    tilt = math.degrees(math.atan(math.hypot(a, b)))
    if tilt > config.max_tilt_deg:
        return None
    return TableEstimate(
        height=float(np.median(band[:, 2])), source="fit", inliers=int(band.shape[0]), tilt_deg=tilt
    )


def resolve_table(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    given: float | None,
    fit: TableFitConfig | None,
) -> TableEstimate:
    """The table for a cloud: ``given`` if set, else :func:`fit_table` if ``fit``, else the lowest point.

    A fit that finds no plane falls back to the lowest point, and says so in ``source``.
    """
    if given is not None:
        if not math.isfinite(given):
            raise InvalidInputError(f"table_height must be finite, got {given}", field="table_height")
        return TableEstimate(height=float(given), source="given")
    if fit is not None:
        found = fit_table(points, normals, fit)
        if found is not None:
            return found
    return TableEstimate(height=float(np.min(points[:, 2])), source="lowest")
