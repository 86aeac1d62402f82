"""The table plane: given by the caller, fitted to the cloud, or the lowest point.

Frames are z-up (world or robot base), metres; the table is a horizontal plane
``z = height``. Its height serves twice in the pipeline: neighbourhood centres are
drawn above it (:func:`orbitgrasp.model.cloud.build_neighbourhoods`), and the finger
boxes of a grasp are kept above it (:func:`orbitgrasp.model.orbit.table_backoff`).

:func:`fit_table` is deterministic (no random sampling): among the points whose normal
is close to vertical, it takes the horizontal band of width ``2 * band`` holding the
most of them (the lowest such band on a tie), checks the least-squares plane through
the band's points for tilt, and reports the median height of the band.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .errors import InvalidInputError

__all__ = ["TableEstimate", "TableFitConfig", "fit_table", "resolve_table"]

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
