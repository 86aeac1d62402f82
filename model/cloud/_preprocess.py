"""Scene-scale point-cloud preprocessing (numpy + scipy): crop, outlier removal, normals, voxels.

The reference pipeline of the brief (section 3, "cloud processing"), in this order:
crop to the workspace, statistical outlier removal, radius outlier removal, normal
estimation (oriented towards the camera), voxel downsampling. All points are in the
world frame (z-up, metres); ``camera_position`` is in the same frame. Each filter
returns a boolean keep-mask so that the caller can carry per-point data (normals)
along; :func:`preprocess` runs the chain and counts the points after every stage, so
every dropped point is accounted for.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ..cpu import usable_cores
from ..errors import EmptyCloudError, InvalidInputError, NonFiniteError
from ..parallel import map_in_threads
from ._validate import validate_normals, validate_points

__all__ = [
    "Cloud",
    "NormalEstimate",
    "NormalEstimationConfig",
    "PreprocessConfig",
    "PreprocessStats",
    "RadiusOutlierConfig",
    "StatisticalOutlierConfig",
    "VoxelGrid",
    "Workspace",
    "crop_to_workspace",
    "estimate_normals",
    "preprocess",
    "radius_outlier_mask",
    "statistical_outlier_mask",
    "voxel_downsample",
]


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned box in the world frame, bounds inclusive, metres.

    Attributes:
        lower: ``(x, y, z)`` minimum corner.
        upper: ``(x, y, z)`` maximum corner, ``>= lower`` component-wise.
    """

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, up = np.asarray(self.lower, dtype=np.float64), np.asarray(self.upper, dtype=np.float64)
        if (
            lo.shape != (3,)
            or up.shape != (3,)
            or not (np.isfinite(lo).all() and np.isfinite(up).all())
        ):
            raise InvalidInputError("workspace bounds must be finite 3-tuples", field="workspace")
        if (lo > up).any():
            raise InvalidInputError(
                f"workspace lower {tuple(lo.tolist())} exceeds upper {tuple(up.tolist())}", field="workspace"
            )
        object.__setattr__(self, "lower", tuple(float(v) for v in lo))
        object.__setattr__(self, "upper", tuple(float(v) for v in up))

    @classmethod
    def benchmark(cls) -> Workspace:
        """The clutter-removal crop: x, y in [0, 0.3], z in [0.05, 0.35] (table at z = 0.05)."""
        return cls(lower=(0.0, 0.0, 0.05), upper=(0.3, 0.3, 0.35))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` world points -> ``(N,)`` bool, True inside the closed box."""
        lo = np.asarray(self.lower, dtype=points.dtype)
        up = np.asarray(self.upper, dtype=points.dtype)
        return ((points >= lo) & (points <= up)).all(axis=1)


@dataclass(frozen=True)
class StatisticalOutlierConfig:
    """Statistical outlier removal: see :func:`statistical_outlier_mask`."""

    num_neighbors: int = 30
    std_ratio: float = 4.0  # the brief: 4.0 at test time, 3.0 for training data


@dataclass(frozen=True)
class RadiusOutlierConfig:
    """Radius outlier removal: ``min_points`` others within ``radius``.

    See :func:`radius_outlier_mask`.
    """

    radius: float = 0.03
    min_points: int = 30


@dataclass(frozen=True)
class NormalEstimationConfig:
    """PCA normals: see :func:`estimate_normals`."""

    radius: float = 0.04
    max_neighbors: int = 30


@dataclass(frozen=True)
class PreprocessConfig:
    """Settings of :func:`preprocess`; defaults are the reference values of the brief.

    A stage set to ``None`` is skipped (its count in :class:`PreprocessStats` equals the
    previous one). ``normals=None`` only skips estimation: :func:`preprocess` then
    needs normals from the caller.

    Attributes:
        workspace: crop box, or ``None`` for no crop (default: the caller's cloud is
            taken as given; :meth:`benchmark` sets :meth:`Workspace.benchmark`).
        statistical: statistical outlier removal (30 neighbours, std ratio 4.0).
        radius: radius outlier removal (>= 30 other points within 0.03 m, as open3d counts).
        normals: normal estimation (neighbours within 0.04 m, at most 30).
        voxel_size: voxel edge in metres (0.0055), or ``None``.
        horizontal_z: also keep, per voxel, the z of its most horizontal normal
            (:attr:`Cloud.horizontal_z`; off by default, set by the stages that use it).
    """

    workspace: Workspace | None = None
    statistical: StatisticalOutlierConfig | None = field(default_factory=StatisticalOutlierConfig)
    radius: RadiusOutlierConfig | None = field(default_factory=RadiusOutlierConfig)
    normals: NormalEstimationConfig | None = field(default_factory=NormalEstimationConfig)
    voxel_size: float | None = 0.0055
    horizontal_z: bool = False

    @classmethod
    def benchmark(cls, *, std_ratio: float = 4.0) -> PreprocessConfig:
        """Reference settings with the benchmark workspace; ``std_ratio=3.0`` for training data."""
        return cls(
            workspace=Workspace.benchmark(),
            statistical=StatisticalOutlierConfig(std_ratio=std_ratio),
        )


@dataclass(frozen=True)
class PreprocessStats:
    """Point counts after each stage of :func:`preprocess` (a skipped stage repeats the last count).

    ``input - cropped`` points lay outside the workspace, ``cropped - statistical``
    were statistical outliers, ``statistical - radius`` radius outliers, and
    ``radius - voxel`` were merged into voxels. ``normal_fallbacks`` counts points whose
    normal is the fallback of :func:`estimate_normals` (0 when normals were given).
    """

    input: int
    cropped: int
    statistical: int
    radius: int
    voxel: int
    normals_estimated: bool
    normal_fallbacks: int


@dataclass(frozen=True)
class Cloud:
    """A preprocessed scene cloud in the world frame.

    Attributes:
        points: ``(M, 3)`` float32, metres.
        normals: ``(M, 3)`` float32 unit vectors (oriented towards the camera, or +z).
        stats: what each stage kept.
        horizontal_z: ``(M,)`` float32, per voxel the z of its most horizontal normal before
            averaging (:attr:`VoxelGrid.horizontal_z`); ``None`` unless
            :attr:`PreprocessConfig.horizontal_z` is set and the voxel stage runs.
    """

    points: np.ndarray
    normals: np.ndarray
    stats: PreprocessStats
    horizontal_z: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


class NormalEstimate(NamedTuple):
    """Result of :func:`estimate_normals`."""

    normals: np.ndarray  #: (N, 3) float32 unit, oriented
    fallback: np.ndarray  #: (N,) bool, True where the fallback direction was used


class VoxelGrid(NamedTuple):
    """Result of :func:`voxel_downsample`."""

    points: np.ndarray  #: (M, 3) float32 centroids
    normals: np.ndarray | None  #: (M, 3) float32 unit, or None when none were given
    counts: np.ndarray  #: (M,) int64 input points per voxel
    #: (M,) float32: per voxel, the z of its most horizontal input normal (smallest
    #: ``|n_z|``, unit length; the first in the canonical order on a tie), or None
    horizontal_z: np.ndarray | None = None


# --------------------------------------------------------------------------- helpers

#: Rows per chunk of the PCA work of the normals (bounds the temporaries to a few MB).
_CHUNK = 8192


def _positive(value: Any, name: str, *, integer: bool = False) -> None:
    ok = (
        isinstance(value, (int, np.integer))
        if integer
        else isinstance(value, (int, float, np.number))
    )
    if not ok or isinstance(value, bool) or not np.isfinite(value) or value <= 0:
        kind = "a positive int" if integer else "a positive finite number"
        raise InvalidInputError(f"{name} must be {kind}, got {value!r}", field=name)


def _camera(camera_position: Any, num_points: int | None = None) -> np.ndarray | None:
    """``(3,)``, or ``(N, 3)`` per point (several cameras) when ``num_points`` is given."""
    if camera_position is None:
        return None
    try:
        cam = np.asarray(camera_position, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(
            f"camera_position must be 3 numbers: {exc}", field="camera_position"
        ) from exc
    if cam.shape != (3,) and not (num_points is not None and cam.shape == (num_points, 3)):
        allowed = "(3,)" if num_points is None else f"(3,) or ({num_points}, 3)"
        raise InvalidInputError(
            f"camera_position must have shape {allowed}, got {cam.shape}", field="camera_position"
        )
    if not np.isfinite(cam).all():
        raise NonFiniteError("camera_position is not finite", field="camera_position", count=1)
    return cam


def _query(tree: cKDTree, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(N, k)`` ascending distances and indices of the ``k`` nearest tree points.

    One threaded call over all rows: the output is ``(N, k)`` whatever the chunking, and
    scipy splits the rows among its threads once instead of once per chunk.
    """
    d, i = tree.query(points, k=k, workers=-1)
    n = points.shape[0]
    return np.asarray(d, dtype=np.float64).reshape(n, k), np.asarray(i, dtype=np.intp).reshape(n, k)


#: Largest offset (metres) of the fixed jitter the k-d tree searches run on. A k-d tree
#: cannot split exact duplicates, and a cloud of many identical points made its searches
#: quadratic (50k copies of one point: 9 s; the 300k a request may send: minutes); a
#: nanometre breaks the ties without changing any distance that matters.
_TIE_BREAK = 1e-9


def _tree(search: np.ndarray) -> cKDTree:
    """The k-d tree of the k-nearest-neighbour searches, split by the sliding-midpoint rule.

    The same neighbours as scipy's default median split (the search is exact), and on a
    camera cloud the queries are faster (README, "Benchmarks": the full-frame figures).
    """
    return cKDTree(search, balanced_tree=False)


def _search_coordinates(points: np.ndarray) -> np.ndarray:
    """``points`` as float64 plus a fixed (seeded) jitter of at most :data:`_TIE_BREAK`."""
    rng = np.random.default_rng(0x5EED)
    return points.astype(np.float64) + rng.uniform(-_TIE_BREAK, _TIE_BREAK, size=points.shape)


class _Knn:
    """The ``k`` nearest neighbours (the point itself included) of every point of a cloud.

    :meth:`subset` gives the same table for a filtered cloud without a full new search:
    a row whose ``k`` neighbours all survive the filter is still exact (the survivors
    hold its k nearest), only the other rows are searched again; :meth:`column` gives one
    column of that table without building it. :func:`preprocess` thereby runs one k-d
    tree search for SOR, ROR and normals together. Results can differ from a fresh
    search only in the choice among exactly equidistant points.
    """

    def __init__(
        self,
        points: np.ndarray,
        k: int,
        dist: np.ndarray | None = None,
        index: np.ndarray | None = None,
        search: np.ndarray | None = None,
    ) -> None:
        self.points = points
        self.k = min(k, points.shape[0])
        #: the coordinates searched: ``points`` with ties broken (:func:`_search_coordinates`)
        self.search = _search_coordinates(points) if search is None else search
        if dist is None or index is None:
            dist, index = _query(_tree(self.search), self.search, self.k)
        self.dist, self.index = dist, index

    def subset(self, keep: np.ndarray) -> _Knn:
        pts = self.points[keep]
        if keep.all():
            return self
        search = self.search[keep]
        if pts.shape[0] < self.k:
            return _Knn(pts, self.k, search=search)
        new_id = np.cumsum(keep) - 1
        new_id[~keep] = -1
        index = new_id[self.index[keep]]
        dist = self.dist[keep]
        stale = np.flatnonzero((index < 0).any(axis=1))
        if stale.size:
            d, i = _query(_tree(search), search[stale], self.k)
            dist[stale], index[stale] = d, i
        return _Knn(pts, self.k, dist, index, search)

    def column(self, keep: np.ndarray, j: int) -> np.ndarray:
        """``self.subset(keep).dist[:, j]`` (the ``(j + 1)``-th nearest distance, the point
        included) without building the subset's table: ``(keep.sum(),)`` float64.

        A row whose ``k`` neighbours all survive keeps its distance; the others are
        searched again among the survivors. Needs ``j < min(k, keep.sum())``.
        """
        if keep.all():
            return self.dist[:, j].copy()
        search = self.search[keep]
        if search.shape[0] < self.k:
            return _Knn(self.points[keep], self.k, search=search).dist[:, j]
        col = self.dist[keep, j]
        stale = np.flatnonzero((~keep)[self.index].any(axis=1)[keep])
        if stale.size:
            col[stale] = _query(_tree(search), search[stale], j + 1)[0][:, j]
        return col


# --------------------------------------------------------------------------- stages


def crop_to_workspace(points: Any, workspace: Workspace) -> np.ndarray:
    """Keep-mask of the points inside ``workspace`` (closed box).

    ``(N, 3)`` world points (metres) -> ``(N,)`` bool.
    """
    pts = validate_points(points)
    if not isinstance(workspace, Workspace):
        raise InvalidInputError("workspace must be a Workspace", field="workspace")
    return workspace.contains(pts)


def _check_sor(num_neighbors: Any, std_ratio: Any) -> None:
    _positive(num_neighbors, "num_neighbors", integer=True)
    if not (isinstance(std_ratio, (int, float)) and np.isfinite(std_ratio) and std_ratio >= 0):
        raise InvalidInputError(
            f"std_ratio must be finite and >= 0, got {std_ratio!r}", field="std_ratio"
        )


def _sor_mask(knn: _Knn, num_neighbors: int, std_ratio: float) -> np.ndarray:
    n = knn.points.shape[0]
    if n < 2:
        return np.ones(n, dtype=bool)
    mean_d = knn.dist[:, : min(num_neighbors, n)].mean(axis=1)
    threshold = mean_d.mean() + std_ratio * mean_d.std(ddof=1)
    return mean_d <= threshold * (1.0 + 1e-9)  # tolerance: an exactly regular cloud stays whole


def statistical_outlier_mask(points: Any, num_neighbors: int, std_ratio: float) -> np.ndarray:
    """Keep-mask of statistical outlier removal (open3d's definition).

    For each point, ``m_i`` = mean distance to its ``num_neighbors`` nearest points, the
    point itself included (as in open3d, so 30 means the point and 29 others; fewer when
    the cloud is smaller). A point is kept when ``m_i <= mean(m) + std_ratio * std(m)``
    (sample standard deviation). Unlike open3d, ``<=`` keeps a perfectly regular cloud
    (std 0) and isolated duplicates (``m_i = 0``). Clouds of one point are kept.

    ``(N, 3)`` points -> ``(N,)`` bool. Distances are in the units of ``points``.
    """
    pts = validate_points(points)
    _check_sor(num_neighbors, std_ratio)
    return _sor_mask(_Knn(pts, int(num_neighbors)), int(num_neighbors), float(std_ratio))


def _ror_mask(knn: _Knn, radius: float, min_points: int, keep: np.ndarray | None = None) -> np.ndarray:
    """ROR keep-mask of ``knn``'s points, or of those ``keep`` selects (read from the
    table with :meth:`_Knn.column`, without building the subset's table)."""
    n = knn.points.shape[0] if keep is None else int(keep.sum())
    if min_points + 1 > n:
        return np.zeros(n, dtype=bool)
    kth = knn.dist[:, min_points] if keep is None else knn.column(keep, min_points)
    return kth <= radius  # column 0 is the point itself


def radius_outlier_mask(points: Any, radius: float, min_points: int) -> np.ndarray:
    """Keep-mask of radius outlier removal (open3d's definition).

    A point is kept when at least ``min_points`` *other* points lie within ``radius``
    (inclusive). This is open3d's ``remove_radius_outlier(nb_points, radius)``, whose
    count includes the point itself and must exceed ``nb_points``; the reference's
    "30 points within 3 cm" therefore means the point and 30 others. Computed as "the
    ``(min_points + 1)``-th nearest distance, the point included, is ``<= radius``",
    the same test without enumerating whole balls.

    ``(N, 3)`` points -> ``(N,)`` bool; ``radius`` in the units of ``points``.
    """
    pts = validate_points(points)
    _positive(radius, "radius")
    _positive(min_points, "min_points", integer=True)
    if min_points + 1 > pts.shape[0]:
        return np.zeros(pts.shape[0], dtype=bool)
    return _ror_mask(_Knn(pts, int(min_points) + 1), float(radius), int(min_points))


def _check_normals_args(radius: Any, max_neighbors: Any) -> None:
    _positive(radius, "radius")
    _positive(max_neighbors, "max_neighbors", integer=True)
    if max_neighbors < 3:
        raise InvalidInputError(
            f"max_neighbors must be >= 3, got {max_neighbors}", field="max_neighbors"
        )


def _smallest_eigenvector(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit eigenvectors of the smallest eigenvalue of symmetric ``(n, 3, 3)`` matrices.

    Closed form (no iterative solver): eigenvalues by the trigonometric solution of
    the characteristic cubic, the eigenvector as the longest cross product of two rows
    of ``A - l_min I``. Returns ``(vectors (n, 3), separated (n,) bool)``; ``separated``
    is False where ``l_mid - l_min <= 1e-8 * l_max`` (the eigenvector is not defined:
    neighbours on a line, at one place, or isotropic), and the vector is then ``+z``.
    """
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00**2 + b11**2 + b22**2 + 2.0 * (a01**2 + a02**2 + a12**2)) / 6.0)
    ps = np.where(p > 0, p, 1.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    r = np.clip(det / (2.0 * ps**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    l_max = q + 2.0 * p * np.cos(phi)
    l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l_mid = 3.0 * q - l_max - l_min
    m = cov - l_min[:, None, None] * np.eye(3)
    crosses = np.stack(
        [np.cross(m[:, 0], m[:, 1]), np.cross(m[:, 0], m[:, 2]), np.cross(m[:, 1], m[:, 2])], 1
    )
    norms = np.linalg.norm(crosses, axis=2)
    best = norms.argmax(axis=1)
    rows = np.arange(cov.shape[0])
    vec, length = crosses[rows, best], norms[rows, best]
    separated = (l_mid - l_min > 1e-8 * np.abs(l_max)) & (length > 0)
    vec = np.where(
        separated[:, None], vec / np.where(length > 0, length, 1.0)[:, None], [0.0, 0.0, 1.0]
    )
    return vec, separated


def _normals(
    knn: _Knn, radius: float, max_neighbors: int, cam: np.ndarray | None
) -> NormalEstimate:
    pts = knn.points
    n = pts.shape[0]
    k = min(max_neighbors, knn.k)
    normals = np.empty((n, 3), dtype=np.float64)
    fallback = np.empty(n, dtype=bool)

    axes = [np.ascontiguousarray(pts[:, a]) for a in range(3)]

    def chunk(lo: int) -> None:
        hi = min(lo + _CHUNK, n)
        inside = knn.dist[lo:hi, :k] <= radius  # column 0 is the point itself (distance 0)
        count = inside.sum(axis=1)
        idx = knn.index[lo:hi, :k]
        # Per axis, the (m, k) offsets from the point (float32, exact to ~1e-9 m at scene
        # scale), then float64; the six covariance entries as row-wise dot products.
        off = [(c[idx] - c[lo:hi, None]).astype(np.float64) * inside for c in axes]
        cnt = np.maximum(count, 1).astype(np.float64)
        mean = np.stack([o.sum(axis=1) for o in off], axis=1) / cnt[:, None]
        cov = np.empty((hi - lo, 3, 3))
        for a in range(3):
            for b in range(a, 3):
                cov[:, a, b] = cov[:, b, a] = np.einsum("nk,nk->n", off[a], off[b])
        cov /= cnt[:, None, None]
        cov -= mean[:, :, None] * mean[:, None, :]
        normals[lo:hi], separated = _smallest_eigenvector(cov)
        fallback[lo:hi] = (count < 3) | ~separated

    # numpy releases the GIL in these chunks' array work: one thread per core, as the k-d tree
    map_in_threads(chunk, range(0, n, _CHUNK), usable_cores(), "preprocess")

    p64 = pts.astype(np.float64)
    up = np.array([0.0, 0.0, 1.0])
    view = cam - p64 if cam is not None else np.broadcast_to(up, p64.shape)
    if fallback.any():
        v = view[fallback]
        length = np.linalg.norm(v, axis=1, keepdims=True)
        normals[fallback] = np.where(length > 0, v / np.where(length > 0, length, 1.0), up)
    normals[(normals * view).sum(axis=1) < 0] *= -1.0
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return NormalEstimate(normals.astype(np.float32), fallback)


def estimate_normals(
    points: Any,
    radius: float,
    max_neighbors: int,
    camera_position: Any = None,
) -> NormalEstimate:
    """Unit normals by PCA of each point's neighbourhood, oriented.

    Neighbourhood: the ``max_neighbors`` nearest points within ``radius`` (inclusive),
    the point itself included (open3d's hybrid search). The normal is the eigenvector
    of the smallest eigenvalue of the neighbourhood covariance (float64, closed form).

    Orientation: ``n . (camera_position - p) >= 0`` when a camera is given, else
    ``n_z >= 0`` (towards +z).

    Fallback, flagged in ``fallback``: where the plane is undefined -- fewer than 3
    points in the neighbourhood, or a covariance whose two smallest eigenvalues
    coincide (difference <= 1e-8 of the largest: neighbours on one line, at one place,
    or isotropic) -- the normal is the unit direction towards the camera (``+z``
    without camera; ``+z`` also for a point exactly at the camera).

    Args:
        points: ``(N, 3)`` world points, metres.
        radius: neighbourhood radius, metres.
        max_neighbors: at most this many neighbours (the point included), ``>= 3``.
        camera_position: ``(3,)`` world position of the camera, ``(N, 3)`` one per point,
            or ``None``.

    Returns:
        :class:`NormalEstimate` with ``normals`` ``(N, 3)`` float32 and ``fallback`` ``(N,)`` bool.
    """
    pts = validate_points(points)
    _check_normals_args(radius, max_neighbors)
    cam = _camera(camera_position, pts.shape[0])
    return _normals(_Knn(pts, int(max_neighbors)), float(radius), int(max_neighbors), cam)


def voxel_downsample(points: Any, voxel_size: float, normals: Any = None, *, horizontal_z: bool = False) -> VoxelGrid:
    """One point per occupied voxel: the centroid of the points in it.

    Voxels are the cells ``floor(p / voxel_size)`` of a grid anchored at the world
    origin (so the grid does not depend on which points are present). Output order is
    lexicographic in the voxel's integer ``(x, y, z)`` cell. The points of each voxel are
    summed in a canonical order (sorted by coordinates), so the output is bitwise
    independent of the input order.

    Normals, when given, are summed per voxel and renormalised; where they cancel
    (sum shorter than 1e-6 per point) the normal of the voxel's first point in the
    canonical order is used. With ``horizontal_z`` (and normals), each voxel also keeps the
    z of its most horizontal input normal (for :func:`orbitgrasp.model.table.level_normals_near_table`).

    Args:
        points: ``(N, 3)`` world points, metres.
        voxel_size: voxel edge, metres.
        normals: optional ``(N, 3)`` normals (need not be unit; validated).

    Returns:
        :class:`VoxelGrid` ``(points (M, 3) float32, normals (M, 3) float32 | None, counts (M,),
        horizontal_z (M,) float32 | None)``.
    """
    pts = validate_points(points)
    _positive(voxel_size, "voxel_size")
    nrm = None if normals is None else validate_normals(normals, pts.shape[0])
    p64 = pts.astype(np.float64)
    cells = np.floor(p64 / voxel_size).astype(np.int64)
    c0 = cells - cells.min(axis=0)
    ext = c0.max(axis=0) + 1
    if float(ext[0]) * float(ext[1]) * float(ext[2]) < 2.0**62:
        key = (c0[:, 0] * ext[1] + c0[:, 1]) * ext[2] + c0[:, 2]  # lexicographic cell order
        cell_keys = [key]
    else:  # absurd extent for the voxel size: sort on the three cell indices
        cell_keys = [cells[:, 2], cells[:, 1], cells[:, 0]]
    # Canonical order: by cell, then by coordinates (then by normal, only needed for
    # exact duplicate points), so the sums below do not depend on the input order. The
    # sort is on (cell, x); the few runs of points of a cell that share their x are then
    # ordered by (y, z) in place, which is the order of a sort on all three.
    order = np.lexsort([pts[:, 0], *cell_keys])
    c = cells[order]
    new = np.ones(len(c), dtype=bool)
    new[1:] = (c[1:] != c[:-1]).any(axis=1)
    sx = pts[order, 0]
    tie = ~new[1:] & (sx[1:] == sx[:-1])  # position i + 1 continues the run of position i
    if tie.any():
        run = np.cumsum(np.append(True, ~tie)) - 1  # run id per sorted position
        rows = np.flatnonzero(np.append(tie, False) | np.append(False, tie))
        sub = order[rows]
        order[rows] = sub[np.lexsort([pts[sub, 2], pts[sub, 1], run[rows]])]
        if nrm is not None:
            sp = pts[order]
            if (sp[1:] == sp[:-1]).all(axis=1).any():
                order = np.lexsort(
                    [nrm[:, 2], nrm[:, 1], nrm[:, 0], pts[:, 2], pts[:, 1], pts[:, 0], *cell_keys]
                )
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(c)))
    sums = np.add.reduceat(p64[order], starts, axis=0)
    centroids = (sums / counts[:, None]).astype(np.float32)
    out_n = most_horizontal = None
    if nrm is not None:
        n64 = nrm[order].astype(np.float64)
        s = np.add.reduceat(n64, starts, axis=0)
        length = np.linalg.norm(s, axis=1)
        cancel = length < 1e-6 * counts
        s[cancel] = n64[starts[cancel]]
        length[cancel] = np.linalg.norm(s[cancel], axis=1)
        out_n = (s / length[:, None]).astype(np.float32)
        if horizontal_z:
            most_horizontal = _most_horizontal_z(n64, starts)
    return VoxelGrid(centroids, out_n, counts.astype(np.int64), most_horizontal)


def _most_horizontal_z(normals: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per segment (``normals`` ``(N, 3)`` in segments beginning at ``starts``), the z of the
    unit normal with the smallest ``|z|``, the first such one on a tie: ``(M,)`` float32."""
    z = normals[:, 2] / np.linalg.norm(normals, axis=1)
    key = np.abs(z)
    sizes = np.diff(np.append(starts, len(z)))
    hits = np.flatnonzero(key == np.repeat(np.minimum.reduceat(key, starts), sizes))
    segment = np.repeat(np.arange(len(starts)), sizes)[hits]
    first = hits[np.append(True, segment[1:] != segment[:-1])]  # every segment has a hit
    return z[first].astype(np.float32)


# --------------------------------------------------------------------------- pipeline


def preprocess(
    points: Any,
    *,
    normals: Any = None,
    camera_position: Any = None,
    config: PreprocessConfig = PreprocessConfig(),
) -> Cloud:
    """The reference cloud pipeline: crop, SOR, ROR, normals, voxel (each optional).

    Args:
        points: ``(N, 3)`` world points (metres), e.g. a back-projected depth image.
        normals: optional ``(N, 3)`` normals; validated, normalised and carried through
            (no estimation, and ``camera_position`` is then unused).
        camera_position: ``(3,)`` world camera position for normal orientation
            (``None``: towards +z), or ``(N, 3)``: each point's own camera (a cloud merged
            from several views).
        config: stage settings (:class:`PreprocessConfig`).

    Returns:
        :class:`Cloud` with float32 points and unit normals, and the per-stage counts.

    Raises:
        InvalidInputError, NonFiniteError, EmptyCloudError, ZeroNormalError: bad input
            (see :func:`validate_points`, :func:`validate_normals`); ``InvalidInputError``
            (field ``config.normals``) when estimation is disabled and no normals are given.
        EmptyCloudError: no point survives a stage; the message names the stage.
    """
    pts = validate_points(points)
    nrm = None if normals is None else validate_normals(normals, pts.shape[0])
    cam = _camera(camera_position, pts.shape[0])
    if nrm is None and config.normals is None:
        raise InvalidInputError(
            "normal estimation is disabled (config.normals=None) and no normals were given",
            field="config.normals",
        )
    n_input = pts.shape[0]

    def apply(mask: np.ndarray, stage: str) -> None:
        nonlocal pts, nrm, cam
        pts = pts[mask]
        if nrm is not None:
            nrm = nrm[mask]
        if cam is not None and cam.ndim == 2:
            cam = cam[mask]
        if pts.shape[0] == 0:
            raise EmptyCloudError(
                f"no points left after {stage} (of {n_input} input points)", field="points"
            )

    if config.workspace is not None:
        apply(config.workspace.contains(pts), "crop to workspace")
    n_crop = pts.shape[0]

    # One k-nearest-neighbour table serves SOR, ROR and normals (see _Knn.subset).
    sor, ror = config.statistical, config.radius
    est = config.normals if nrm is None else None
    ks = []
    if sor is not None:
        _check_sor(sor.num_neighbors, sor.std_ratio)
        ks.append(sor.num_neighbors)
    if ror is not None:
        _positive(ror.radius, "radius")
        _positive(ror.min_points, "min_points", integer=True)
        ks.append(ror.min_points + 1)  # the point itself and min_points others
    if est is not None:
        _check_normals_args(est.radius, est.max_neighbors)
        ks.append(est.max_neighbors)
    knn = _Knn(pts, max(ks)) if ks else None

    # The table is compacted once, after both filters: ROR only needs one column of the
    # SOR survivors' table (_Knn.column), and the survivors of both filters get the
    # exact table of the final cloud either way.
    kept = None if knn is None else np.ones(pts.shape[0], dtype=bool)  # rows of knn still in pts
    if sor is not None:
        keep = _sor_mask(knn, sor.num_neighbors, float(sor.std_ratio))
        apply(keep, "statistical outlier removal")
        kept = keep
    n_sor = pts.shape[0]
    if ror is not None:
        keep = _ror_mask(knn, float(ror.radius), ror.min_points, kept)
        apply(keep, "radius outlier removal")
        kept[kept] = keep
    n_ror = pts.shape[0]
    if knn is not None:
        knn = knn.subset(kept)
    estimated = nrm is None
    fallbacks = 0
    if est is not None:
        result = _normals(knn, float(est.radius), est.max_neighbors, cam)
        nrm, fallbacks = result.normals, int(result.fallback.sum())
    horizontal_z = None
    if config.voxel_size is not None:
        grid = voxel_downsample(pts, config.voxel_size, nrm, horizontal_z=config.horizontal_z)
        pts, nrm, horizontal_z = grid.points, grid.normals, grid.horizontal_z
    assert nrm is not None
    stats = PreprocessStats(
        input=n_input,
        cropped=n_crop,
        statistical=n_sor,
        radius=n_ror,
        voxel=pts.shape[0],
        normals_estimated=estimated,
        normal_fallbacks=fallbacks,
    )
    return Cloud(points=np.ascontiguousarray(pts), normals=np.ascontiguousarray(nrm), stats=stats,
                 horizontal_z=horizontal_z)
