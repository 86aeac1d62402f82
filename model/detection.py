"""The one detection pipeline: cloud in, ranked grasps out.

``preprocess -> table -> neighbourhoods -> network -> orbit -> filters -> select``. Each
stage is a function with named thresholds; :class:`Detector` owns a network and runs the
chain. The service, the benchmark's model planner and the CLI all call it.

The chain has three steps so that a server can merge the network inputs of concurrent
requests into one forward pass: :meth:`Detector.prepare` (preprocess, table, target,
neighbourhoods: per cloud), :meth:`Detector.predict` (the network over the
neighbourhoods of one or several clouds, :func:`predict_coefficients_batch`) and
:meth:`Detector.finish` (orbit, filters, selection: per cloud). :meth:`Detector.detect`
is the three in a row for one cloud; the service's batcher calls the same three.

Frames: input points are z-up (world or robot base), metres. Grasp poses are
``T_world_grasp`` in the hand frame of :mod:`orbitgrasp.model.grasp`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from .cloud import (
    Cloud,
    NeighbourhoodConfig,
    Neighbourhoods,
    PreprocessConfig,
    PreprocessStats,
    Workspace,
    build_neighbourhoods,
    preprocess,
)
from .collision import CollisionConfig, collision_filter
from .errors import InvalidInputError
from .grasp import PANDA, GripperSpec
from .orbit import (
    hand_rotations,
    orbit_directions,
    orbit_logits,
    table_backoff,
    tcp_positions,
    upward_approach_mask,
)
from .parallel import forward_in_groups
from .so3 import matrix_to_quaternion
from .table import (
    RimNormals,
    TableEstimate,
    TableFitConfig,
    TableNormals,
    horizontal_rims,
    level_normals_near_table,
    resolve_table,
)
from .target import Target, target_center, target_mask

__all__ = [
    "Candidates",
    "Detection",
    "DetectionConfig",
    "Detector",
    "Funnel",
    "Grasps",
    "Prepared",
    "cloud_collision_filter",
    "object_widths",
    "orbit_candidates",
    "predict_coefficients",
    "predict_coefficients_batch",
    "restrict_to_target",
    "rotation_nms",
    "select_grasps",
]


#: Least distance (metres) at which target indices are matched to the preprocessed cloud.
TARGET_MATCH_MIN = 0.001

#: Points less than this (metres) above a known table are not part of an object's width.
OBJECT_WIDTH_TABLE_MARGIN = 0.004


@dataclass(frozen=True)
class DetectionConfig:
    """Thresholds of the orbit, filter and selection stages.

    Attributes:
        orbit_samples: approach directions per point (evenly spaced on its orbit).
        min_quality: grasps with a lower success probability are dropped.
        top_k: at most this many grasps are returned (``None``: all).
        min_angle_to_up_deg: approaches whose angle to world +z is at most this are
            dropped (the reference's "more than 15 degrees upwards").
        max_approach_angle_deg: if set, approaches more than this from straight down
            (``-z``) are dropped too.
        table_height: the given table, the z of its plane (metres). ``None``: fitted
            when ``table_fit`` is set, else the lowest point of the cloud (then no
            table filter: the lowest point is no table). The table used, given or not,
            is :attr:`Detection.table`: neighbourhood centres are drawn above it and,
            with ``table_filter``, the stages get it where it is known.
        table_filter: where the table is known (given or fitted), back the finger boxes
            off it (:func:`orbitgrasp.model.orbit.table_backoff`) and check the swept
            hand against it (:func:`cloud_collision_filter`).
        table_fit: thresholds of :func:`orbitgrasp.model.table.fit_table`, used when
            ``table_height`` is ``None``; ``None``: no fitting.
        collision: thresholds of the hand-versus-cloud check
            (:func:`cloud_collision_filter`; default: on, the Panda hand); ``None``: no
            check. In the packed benchmark it took a trained model's grasp success from
            55% to 91% (most failures were hands meeting a neighbouring object).
        nms_translation: grasps closer than this (metres) ...
        nms_rotation_deg: ... and with orientations closer than this (degrees, up to the
            hand's half-turn symmetry about the approach) as a better one are suppressed;
            ``nms_translation = 0`` disables NMS.
        rank_by: ``"quality"`` (best first) or ``"height"`` (the reference benchmark
            policy: highest TCP first among the grasps that passed ``min_quality``).
        table_normals: where the table is known, level the normals of the points in this
            band above it (:func:`orbitgrasp.model.table.level_normals_near_table`) before
            the neighbourhoods are built (default: 1 to 15 mm, the OrbitGrasp reference
            code's step); ``None``: normals as estimated. The voxel normals of a low
            object's sides lean upwards, so without it the orbit's approaches run into the
            table and flat objects end pile rounds with no grasp (on the validation split
            it took pile DR from 89.4 to 92.7 %, README "Near the table").
        rim_normals: where the table is known and filtered against, decode the orbits of
            the rims of flat objects with horizontal normals
            (:func:`orbitgrasp.model.table.horizontal_rims`; by default only when the
            plain decoding leaves no grasp, reusing the network's output: on the
            validation split it changed only the 3 of 50 pile rounds that ended so, and
            each then cleared its flat last object, README "Near the table"); ``None``:
            never.
    """

    orbit_samples: int = 36
    min_quality: float = 0.5
    top_k: int | None = None
    min_angle_to_up_deg: float = 75.0
    max_approach_angle_deg: float | None = None
    table_height: float | None = None
    nms_translation: float = 0.01
    nms_rotation_deg: float = 30.0
    rank_by: str = "quality"
    gripper: GripperSpec = PANDA
    table_filter: bool = True
    table_fit: TableFitConfig | None = None
    collision: CollisionConfig | None = field(default_factory=CollisionConfig)
    table_normals: TableNormals | None = field(default_factory=TableNormals)
    rim_normals: RimNormals | None = field(default_factory=RimNormals)

    def __post_init__(self) -> None:
        if self.orbit_samples < 1:
            raise ValueError(f"orbit_samples must be >= 1, got {self.orbit_samples}")
        if not 0.0 <= self.min_quality <= 1.0:
            raise ValueError(f"min_quality must lie in [0, 1], got {self.min_quality}")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.rank_by not in ("quality", "height"):
            raise ValueError(f"rank_by must be 'quality' or 'height', got {self.rank_by!r}")
        if self.max_approach_angle_deg is not None and not 0.0 < self.max_approach_angle_deg <= 180.0:
            raise ValueError(f"max_approach_angle_deg must lie in (0, 180], got {self.max_approach_angle_deg}")
        if self.nms_translation < 0 or not 0.0 <= self.nms_rotation_deg <= 180.0:
            raise ValueError("nms_translation must be >= 0 and nms_rotation_deg in [0, 180]")


@dataclass
class Grasps:
    """Ranked grasps, best first; every array has ``G`` rows. World frame, metres.

    Attributes:
        positions: ``(G, 3)`` tool centre points.
        rotations: ``(G, 3, 3)`` hand frames ``[x, y, z]`` (z approach, y closing).
        widths: ``(G,)`` opening to pre-shape the hand to (the gripper's maximum opening).
        qualities: ``(G,)`` predicted success probabilities.
        contacts: ``(G, 3)`` the point the near finger rests by; normals ``(G, 3)`` there.
        scene_index: ``(G,)`` row of the contact in the preprocessed cloud.
        object_widths: ``(G,)`` extent along the closing axis (hand ``y``) of the observed
            points between the open finger pads (:func:`object_widths`), metres; NaN where
            not measured. A lower bound where the camera sees one side of the object only.
    """

    positions: np.ndarray
    rotations: np.ndarray
    widths: np.ndarray
    qualities: np.ndarray
    contacts: np.ndarray
    normals: np.ndarray
    scene_index: np.ndarray
    object_widths: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.object_widths is None:
            self.object_widths = np.full(len(self), np.nan)

    def __len__(self) -> int:
        return int(self.qualities.shape[0])

    @property
    def poses(self) -> np.ndarray:
        """``(G, 4, 4)`` homogeneous ``T_world_grasp``."""
        t = np.zeros((len(self), 4, 4), dtype=np.float64)
        t[:, :3, :3] = self.rotations
        t[:, :3, 3] = self.positions
        t[:, 3, 3] = 1.0
        return t

    @property
    def quaternions_xyzw(self) -> np.ndarray:
        """``(G, 4)`` orientations as ``(x, y, z, w)``, ``w >= 0``."""
        return matrix_to_quaternion(torch.from_numpy(self.rotations.astype(np.float64))).numpy()

    def take(self, index: np.ndarray) -> Grasps:
        return Grasps(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})


@dataclass(frozen=True)
class Funnel:
    """How much of a cloud survived each stage of the pipeline (why an answer is empty).

    Up to ``collision`` the counts are candidate orientations (a point's orbit holds
    ``orbit_samples`` of them), from ``grasps`` on they are grasps (one per point at most).

    Attributes:
        input_points: points received.
        points: points after preprocessing (workspace crop, outliers, voxel grid).
        candidates: orbit orientations of the points predicted for (the inner points of
            the neighbourhoods).
        approach: those whose approach passes the direction filters (not upwards, within
            ``max_approach_angle_deg`` of straight down).
        table: those whose finger boxes clear the known table (after backing off).
        target: those whose contact is on the target (all of them without a target).
        quality: those predicted at or above ``min_quality``.
        collision: those whose hand, swept over the approach, meets neither the cloud nor
            the table (the most probable ``max_checks`` are checked, more in batches up to
            ``max_checks_total`` while none is clear, the rest dropped; no check: ``quality``).
        grasps: points left with a grasp (their best remaining orientation).
        nms: grasps left after non-maximum suppression.
        returned: grasps returned (``top_k``).
    """

    input_points: int = 0
    points: int = 0
    candidates: int = 0
    approach: int = 0
    table: int = 0
    target: int = 0
    quality: int = 0
    collision: int = 0
    grasps: int = 0
    nms: int = 0
    returned: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts in pipeline order."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    def empty_stage(self) -> str | None:
        """The first stage that left nothing (``None`` when grasps were returned)."""
        return next((name for name, n in self.as_dict().items() if n == 0), None)


@dataclass
class Detection:
    """What :meth:`Detector.detect` returns: grasps and what led to them.

    Attributes:
        grasps: ranked grasps.
        points, normals: the preprocessed cloud ``(M, 3)`` the grasps index into.
        coefficients: ``(M, K)`` SH coefficients per cloud point predicted for (rows of
            points outside every inner ball are NaN), or ``None`` when not requested.
        point_quality: ``(M,)`` best probability over each point's filtered orbit
            (NaN where no prediction, 0 where every orientation was filtered out).
        stats: counts of the preprocessing stages.
        timing: seconds per stage (``preprocess``, ``inference``, ``postprocess``).
        table: the table plane used (given, fitted or the lowest point).
        target: ``(M,)`` bool, the target's points, or ``None`` without a target.
        collisions: candidate orientations dropped by the cloud collision check.
        funnel: counts after each stage (:class:`Funnel`).
        rim_fallback: whether the grasps come from decoding the rims with horizontal
            normals after the plain decoding left none
            (:attr:`DetectionConfig.rim_normals`); the funnel and ``collisions`` are
            then that decoding's.
    """

    grasps: Grasps
    points: np.ndarray
    normals: np.ndarray
    coefficients: np.ndarray | None
    point_quality: np.ndarray
    stats: PreprocessStats
    timing: dict[str, float] = field(default_factory=dict)
    table: TableEstimate | None = None
    target: np.ndarray | None = None
    collisions: int = 0
    funnel: Funnel = field(default_factory=Funnel)
    rim_fallback: bool = False


@dataclass
class Prepared:
    """One cloud made ready for the network (:meth:`Detector.prepare`).

    Attributes:
        cloud: the preprocessed cloud.
        hoods: its neighbourhoods, the network's input.
        table: the table plane used for the centres and (if known) the table filter.
        target: ``(M,)`` bool target points, or ``None``.
        seconds: time the preparation took.
    """

    cloud: Cloud
    hoods: Neighbourhoods
    table: TableEstimate
    target: np.ndarray | None
    seconds: float

    @property
    def num_neighbourhoods(self) -> int:
        return int(self.hoods.offsets.shape[0] - 1)


@torch.no_grad()
def predict_coefficients(
    network: torch.nn.Module, hoods: Neighbourhoods, device: torch.device | str = "cpu", *, all_rows: bool = False
) -> Tensor:
    """One forward pass over all neighbourhoods: ``(P, K)`` coefficients, float32, on CPU
    (rows outside the inner balls NaN unless ``all_rows``; see :func:`predict_coefficients_batch`)."""
    return predict_coefficients_batch(network, [hoods], device, all_rows=all_rows)[0]


@torch.no_grad()
def predict_coefficients_batch(
    network: torch.nn.Module,
    hoods: Sequence[Neighbourhoods],
    device: torch.device | str = "cpu",
    *,
    workers: int = 1,
    all_rows: bool = False,
) -> list[Tensor]:
    """One forward pass over the neighbourhoods of several clouds.

    The neighbourhoods are concatenated into one ragged batch (segment ids offset per
    cloud) and the output is split back: ``[(P_i, K)]`` float32 on CPU, one per cloud.
    Only the inner points' rows are computed (the rows grasps are decoded from): the
    network's up path runs only where those rows depend on them (its ``needed``), and
    the other rows are NaN; ``all_rows`` computes every row.
    The network treats every neighbourhood on its own, so each cloud's coefficients equal
    those of a pass over that cloud alone up to float rounding (measured: 2e-9).
    ``workers > 1`` (CPU) splits the batch into that many groups of neighbourhoods run in
    parallel threads (:func:`~orbitgrasp.model.parallel.forward_in_groups`; equal up to
    float rounding).
    """
    if not hoods:
        return []
    sizes = [int(h.points.shape[0]) for h in hoods]
    if len(hoods) == 1:
        points, normals, batch, inner = hoods[0].points, hoods[0].normals, hoods[0].batch, hoods[0].inner
    else:
        shifts, total = [], 0
        for h in hoods:
            shifts.append(total)
            total += int(h.offsets.shape[0] - 1)
        points = torch.cat([h.points for h in hoods])
        normals = torch.cat([h.normals for h in hoods])
        batch = torch.cat([h.batch + s for h, s in zip(hoods, shifts)])
        inner = torch.cat([h.inner for h in hoods])
    was_training = network.training
    network.eval()
    try:
        out = forward_in_groups(
            network, points.to(device), normals.to(device), batch.to(device),
            workers if torch.device(device).type == "cpu" else 1,
            needed=None if all_rows else inner.to(device),
        )
    finally:
        network.train(was_training)
    return list(out.float().cpu().split(sizes))


@dataclass
class Candidates:
    """Every orbit orientation of every inner point: ``Q`` points x ``A`` approaches.

    Attributes:
        scene_index: ``(Q,)`` rows of the cloud; contacts ``(Q, 3)`` world; normals ``(Q, 3)``.
        approaches: ``(Q, A, 3)``; rotations ``(Q, A, 3, 3)``; positions ``(Q, A, 3)`` TCPs.
        logits: ``(Q, A)``; valid ``(Q, A)`` bool after the geometric filters.
        coefficients: ``(Q, K)``.
        counts: valid orientations after each filter so far (``candidates``, ``approach``,
            ``table``, and ``target`` after :func:`restrict_to_target`).
    """

    scene_index: Tensor
    contacts: Tensor
    normals: Tensor
    approaches: Tensor
    rotations: Tensor
    positions: Tensor
    logits: Tensor
    valid: Tensor
    coefficients: Tensor
    counts: dict[str, int] = field(default_factory=dict)


def orbit_candidates(
    hoods: Neighbourhoods,
    coefficients: Tensor,
    config: DetectionConfig,
    *,
    table_height: float | None,
    generator: torch.Generator | None = None,
    rims: RimNormals | None = None,
) -> Candidates:
    """Decode the orbit of every inner point into poses, logits and filter masks.

    ``table_height``: z of the table the finger boxes are backed off from
    (:func:`~orbitgrasp.model.orbit.table_backoff`; metres); ``None``: no back-off.
    ``rims``: with a ``table_height``, decode the rims' orbits with horizontal normals
    (:func:`~orbitgrasp.model.table.horizontal_rims`); ``None``: the points' own.
    """
    inner = hoods.inner
    contacts = hoods.points[inner] + hoods.means[hoods.batch[inner]]
    normals = hoods.normals[inner]
    if rims is not None and table_height is not None:
        normals, _ = horizontal_rims(contacts, normals, table_height, rims)
    coeffs = coefficients[inner]
    approaches = orbit_directions(normals, config.orbit_samples, generator=generator)
    logits = orbit_logits(coeffs, approaches)
    rotations = hand_rotations(normals, approaches)
    positions = tcp_positions(contacts, normals, config.gripper)[:, None, :].expand_as(approaches)
    valid = upward_approach_mask(approaches, config.min_angle_to_up_deg)
    if config.max_approach_angle_deg is not None:
        valid &= -approaches[..., 2] >= math.cos(math.radians(config.max_approach_angle_deg))
    counts = {"candidates": int(valid.numel()), "approach": int(valid.sum())}
    if table_height is not None:
        positions, clear = table_backoff(positions, rotations, table_height, config.gripper)
        valid &= clear
    counts["table"] = int(valid.sum())
    return Candidates(
        scene_index=hoods.scene_index[inner],
        contacts=contacts,
        normals=normals,
        approaches=approaches,
        rotations=rotations,
        positions=positions,
        logits=logits,
        valid=valid,
        coefficients=coeffs,
        counts=counts,
    )


def restrict_to_target(cand: Candidates, target: np.ndarray) -> Candidates:
    """Keep only the candidates whose contact is a target point (``target`` ``(M,)`` bool)."""
    on_target = torch.from_numpy(np.asarray(target, dtype=bool))[cand.scene_index]
    valid = cand.valid & on_target[:, None]
    return replace(cand, valid=valid, counts={**cand.counts, "target": int(valid.sum())})


def cloud_collision_filter(
    cand: Candidates,
    obstacles: np.ndarray,
    config: DetectionConfig,
    *,
    table_height: float | None,
) -> tuple[Candidates, int]:
    """Drop candidate orientations whose hand meets the observed cloud or the table.

    :func:`orbitgrasp.model.collision.collision_filter` with ``config.collision``, the
    candidates ranked by success probability: the ``max_checks`` most probable valid
    orientations at or above ``config.min_quality`` are checked against the cloud and,
    where the table is known (``table_height``) and ``config.table_filter`` is on,
    against the table plane (so a point whose best orientation collides can still offer
    its next best); every other orientation is dropped, unchecked. Returns the candidates
    and how many checked ones collided.
    """
    collision = config.collision
    if collision is None:
        return cand, 0
    prob = torch.sigmoid(cand.logits).masked_fill(~cand.valid, -1.0)
    free, collided = collision_filter(
        prob.flatten().numpy(),
        cand.positions.reshape(-1, 3).double().numpy(),
        cand.rotations.reshape(-1, 3, 3).double().numpy(),
        obstacles,
        min_score=config.min_quality,
        gripper=config.gripper,
        config=collision,
        table_height=table_height,
        table_filter=config.table_filter,
    )
    return replace(cand, valid=torch.from_numpy(free).view_as(cand.valid)), collided


def rotation_nms(positions: Tensor, rotations: Tensor, translation: float, rotation_deg: float) -> Tensor:
    """Greedy non-maximum suppression; inputs sorted best first. Returns kept indices.

    A grasp is suppressed by a better kept one closer than ``translation`` metres whose
    orientation differs by less than ``rotation_deg`` degrees, the hand's half-turn about
    its approach axis counting as the same orientation.
    """
    n = positions.shape[0]
    if n == 0 or translation <= 0:
        return torch.arange(n)
    close = torch.cdist(positions, positions) < translation
    cos_limit = math.cos(math.radians(rotation_deg))
    # trace(R1^T R2) = 1 + 2 cos(angle); the half turn about z flips the x and y columns.
    rel = torch.einsum("aij,bij->ab", rotations, rotations)
    flip = torch.einsum("aij,bij->ab", rotations[..., :2], -rotations[..., :2]) + torch.einsum(
        "ai,bi->ab", rotations[..., 2], rotations[..., 2]
    )
    cos_angle = (torch.maximum(rel, flip) - 1.0) / 2.0
    similar = (close & (cos_angle > cos_limit)).numpy()
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        if keep[i]:
            keep[i + 1 :] &= ~similar[i, i + 1 :]
    return torch.from_numpy(np.nonzero(keep)[0])


def object_widths(
    positions: np.ndarray,
    rotations: np.ndarray,
    points: np.ndarray,
    gripper: GripperSpec = PANDA,
    *,
    table_height: float | None = None,
) -> np.ndarray:
    """The width of what each grasp holds: the observed points' extent along the closing axis.

    A point counts when it lies in the finger pads' footprint: in the hand frame
    (:mod:`orbitgrasp.model.grasp`), ``|x| <= finger_box[0] / 2`` (the pads' width),
    ``tip_ahead_of_tcp - finger_depth <= z <= tip_ahead_of_tcp`` (the pads' length) and
    ``|y| <= max_opening / 2`` (between the open pads). The width is ``max y - min y``
    over those points.

    Args:
        positions: ``(G, 3)`` TCPs, world frame, metres.
        rotations: ``(G, 3, 3)`` hand frames (columns ``x, y, z``).
        points: ``(M, 3)`` observed world points.
        gripper: the hand.
        table_height: z of a known table; points less than
            :data:`OBJECT_WIDTH_TABLE_MARGIN` above it are left out. ``None``: all count.

    Returns:
        ``(G,)`` metres, at most ``max_opening``; NaN where no point lies between the pads.
        The camera often sees one side of an object only, so this is a lower bound.
    """
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if table_height is not None:
        pts = pts[pts[:, 2] >= table_height + OBJECT_WIDTH_TABLE_MARGIN]
    widths = np.full(pos.shape[0], np.nan)
    if pos.shape[0] == 0 or pts.shape[0] == 0:
        return widths
    half_x, half_y = gripper.finger_box[0] / 2.0, gripper.max_opening / 2.0
    z_hi = gripper.tip_ahead_of_tcp
    z_lo = z_hi - gripper.finger_depth
    reach = math.sqrt(half_x**2 + half_y**2 + max(abs(z_lo), abs(z_hi)) ** 2)
    tree = cKDTree(pts)
    for i, near in enumerate(tree.query_ball_point(pos, reach, return_sorted=False)):
        if not near:
            continue
        local = (pts[near] - pos[i]) @ rot[i]  # rows R^T (p - t): hand-frame coordinates
        inside = (np.abs(local[:, 0]) <= half_x) & (np.abs(local[:, 1]) <= half_y)
        inside &= (local[:, 2] >= z_lo) & (local[:, 2] <= z_hi)
        if inside.any():
            y = local[inside, 1]
            widths[i] = float(y.max() - y.min())
    return widths


def select_grasps(
    cand: Candidates, config: DetectionConfig, *, max_candidates: int = 2000
) -> tuple[Grasps, Tensor, dict[str, int]]:
    """Best valid orientation per point, quality threshold, ranking, NMS, top-k.

    Returns the grasps, the best probability per candidate point ``(Q,)`` and the counts
    ``grasps`` (points with an orientation at or above ``min_quality``), ``nms`` (left
    after NMS, of the ``max_candidates`` best) and ``returned`` (after ``top_k``).
    """
    prob = torch.sigmoid(cand.logits).masked_fill(~cand.valid, 0.0)
    best_prob, best = prob.max(dim=1)
    rows = torch.nonzero(best_prob >= max(config.min_quality, 1e-12)).squeeze(-1)
    counts = {"grasps": int(rows.numel())}
    rows = rows[torch.argsort(best_prob[rows], descending=True, stable=True)][:max_candidates]
    cols = best[rows]
    positions = cand.positions[rows, cols]
    rotations = cand.rotations[rows, cols]
    if config.rank_by == "height":
        order = torch.argsort(positions[:, 2], descending=True, stable=True)
        rows, cols, positions, rotations = rows[order], cols[order], positions[order], rotations[order]
    keep = rotation_nms(positions.double(), rotations.double(), config.nms_translation, config.nms_rotation_deg)
    counts["nms"] = int(keep.numel())
    if config.top_k is not None:
        keep = keep[: config.top_k]
    rows, cols = rows[keep], cols[keep]
    g = len(rows)
    counts["returned"] = g
    grasps = Grasps(
        positions=cand.positions[rows, cols].double().numpy(),
        rotations=cand.rotations[rows, cols].double().numpy(),
        widths=np.full(g, config.gripper.max_opening),
        qualities=prob[rows, cols].double().numpy(),
        contacts=cand.contacts[rows].double().numpy(),
        normals=cand.normals[rows].double().numpy(),
        scene_index=cand.scene_index[rows].numpy(),
    )
    return grasps, best_prob, counts


class Detector:
    """The detection pipeline around one network.

    Args:
        network: maps ``(points, normals, batch)`` of mean-centred neighbourhoods to
            ``(P, K)`` SH coefficients (:class:`orbitgrasp.model.network.GraspQualityNet`).
        preprocess_config, neighbourhood_config: defaults of the first two stages.
        device: where the network runs.
        forward_workers: on CPU, threads that share each forward pass, each taking a group
            of whole neighbourhoods (:mod:`orbitgrasp.model.parallel`; run with
            ``torch.set_num_threads(1)``). 1 (the default) is one plain pass.
    """

    def __init__(
        self,
        network: torch.nn.Module,
        *,
        preprocess_config: PreprocessConfig = PreprocessConfig(),
        neighbourhood_config: NeighbourhoodConfig = NeighbourhoodConfig(),
        device: torch.device | str = "cpu",
        forward_workers: int = 1,
    ) -> None:
        if not isinstance(forward_workers, int) or forward_workers < 1:
            raise ValueError(f"forward_workers must be an int >= 1, got {forward_workers!r}")
        self.network = network.to(device).eval()
        self.preprocess_config = preprocess_config
        self.neighbourhood_config = neighbourhood_config
        self.device = torch.device(device)
        self.forward_workers = forward_workers

    # ------------------------------------------------------------------ stages
    def prepare(
        self,
        points: np.ndarray,
        *,
        normals: np.ndarray | None = None,
        camera_position: np.ndarray | None = None,
        config: DetectionConfig = DetectionConfig(),
        num_centers: int | None = None,
        centers: np.ndarray | None = None,
        workspace: Workspace | None = None,
        target: Target | None = None,
    ) -> Prepared:
        """Preprocess, table, target and neighbourhoods of one cloud ``(N, 3)`` (z-up, metres).

        ``workspace`` replaces the detector's crop for this cloud (``None``: keep it).
        With a ``target``, one neighbourhood is centred on it (``num_centers`` and
        ``centers`` must then be left out).
        """
        t0 = time.perf_counter()
        pre = self.preprocess_config if workspace is None else replace(self.preprocess_config, workspace=workspace)
        if config.table_normals is not None:
            pre = replace(pre, horizontal_z=True)
        cloud = preprocess(points, normals=normals, camera_position=camera_position, config=pre)
        table = resolve_table(cloud.points, cloud.normals, given=config.table_height, fit=config.table_fit)
        if config.table_normals is not None and table.known and cloud.horizontal_z is not None:
            normals = level_normals_near_table(
                cloud.points, cloud.normals, cloud.horizontal_z, table.height, config.table_normals
            )
            cloud = replace(cloud, normals=normals)
        hood_config = self.neighbourhood_config
        if num_centers is not None:
            hood_config = replace(hood_config, num_centers=num_centers)
        mask = None
        if target is not None:
            if centers is not None:
                raise InvalidInputError("give either a target or centers, not both", field="target")
            voxel = pre.voxel_size or 0.0
            match = max(voxel * math.sqrt(3.0), TARGET_MATCH_MIN)
            mask = target_mask(cloud.points, target, np.asarray(points, dtype=np.float32), match_distance=match)
            centers = target_center(cloud.points, mask)
        hoods = build_neighbourhoods(
            cloud.points, cloud.normals, table_height=table.height, config=hood_config, centers=centers
        )
        return Prepared(cloud=cloud, hoods=hoods, table=table, target=mask, seconds=time.perf_counter() - t0)

    def predict(self, hoods: Sequence[Neighbourhoods]) -> list[Tensor]:
        """The network over the neighbourhoods of one or several clouds (one forward pass)."""
        return predict_coefficients_batch(self.network, hoods, self.device, workers=self.forward_workers)

    def finish(
        self,
        prepared: Prepared,
        coefficients: Tensor,
        config: DetectionConfig = DetectionConfig(),
        *,
        return_coefficients: bool = False,
        inference_seconds: float = 0.0,
    ) -> Detection:
        """Orbit, filters (table, target, collision) and selection for one prepared cloud."""
        t0 = time.perf_counter()
        cloud, table = prepared.cloud, prepared.table
        rims = config.rim_normals
        first = None if rims is not None and rims.fallback else rims
        cand, grasps, best_prob, funnel, collisions = self._decode(prepared, coefficients, config, first)
        rim_fallback = (rims is not None and rims.fallback and len(grasps) == 0 and table.known
                        and config.table_filter)
        if rim_fallback:  # the same network output, the rims' orbits decoded with horizontal normals
            cand, grasps, best_prob, funnel, collisions = self._decode(prepared, coefficients, config, rims)
        m = cloud.points.shape[0]
        point_quality = np.full(m, np.nan)
        np.fmax.at(point_quality, cand.scene_index.numpy(), best_prob.double().numpy())
        coeffs = None
        if return_coefficients:
            coeffs = np.full((m, coefficients.shape[1]), np.nan, dtype=np.float32)
            coeffs[cand.scene_index.numpy()] = cand.coefficients.numpy()
        return Detection(
            grasps=grasps,
            points=cloud.points,
            normals=cloud.normals,
            coefficients=coeffs,
            point_quality=point_quality,
            stats=cloud.stats,
            timing={
                "preprocess": prepared.seconds,
                "inference": inference_seconds,
                "postprocess": time.perf_counter() - t0,
            },
            table=table,
            target=prepared.target,
            collisions=collisions,
            funnel=funnel,
            rim_fallback=rim_fallback,
        )

    def _decode(
        self, prepared: Prepared, coefficients: Tensor, config: DetectionConfig, rims: RimNormals | None
    ) -> tuple[Candidates, Grasps, Tensor, Funnel, int]:
        """Orbit, filters and selection: ``(candidates, grasps, best probability per
        candidate point, funnel, collisions)``."""
        cloud, hoods, table = prepared.cloud, prepared.hoods, prepared.table
        known_height = table.height if table.known else None
        backoff_height = known_height if config.table_filter else None
        cand = orbit_candidates(hoods, coefficients, config, table_height=backoff_height, rims=rims)
        if prepared.target is not None:
            cand = restrict_to_target(cand, prepared.target)
        quality_floor = max(config.min_quality, 1e-12)
        passing = (torch.sigmoid(cand.logits) >= quality_floor) & cand.valid
        counts = {"target": cand.counts["table"], **cand.counts, "quality": int(passing.sum())}
        cand, collisions = cloud_collision_filter(cand, cloud.points, config, table_height=known_height)
        counts["collision"] = int(((torch.sigmoid(cand.logits) >= quality_floor) & cand.valid).sum())
        grasps, best_prob, selected = select_grasps(cand, config)
        grasps.object_widths = object_widths(
            grasps.positions, grasps.rotations, cloud.points, config.gripper, table_height=known_height
        )
        funnel = Funnel(input_points=cloud.stats.input, points=int(cloud.points.shape[0]), **counts, **selected)
        return cand, grasps, best_prob, funnel, collisions

    def detect(
        self,
        points: np.ndarray,
        *,
        normals: np.ndarray | None = None,
        camera_position: np.ndarray | None = None,
        config: DetectionConfig = DetectionConfig(),
        num_centers: int | None = None,
        centers: np.ndarray | None = None,
        return_coefficients: bool = False,
        workspace: Workspace | None = None,
        target: Target | None = None,
    ) -> Detection:
        """Run the whole chain on one cloud ``(N, 3)`` (z-up, metres): prepare, predict, finish."""
        prepared = self.prepare(
            points,
            normals=normals,
            camera_position=camera_position,
            config=config,
            num_centers=num_centers,
            centers=centers,
            workspace=workspace,
            target=target,
        )
        t0 = time.perf_counter()
        (coefficients,) = self.predict([prepared.hoods])
        seconds = time.perf_counter() - t0
        return self.finish(
            prepared, coefficients, config, return_coefficients=return_coefficients, inference_seconds=seconds
        )
