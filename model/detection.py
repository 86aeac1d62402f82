"""The one detection pipeline: cloud in, ranked grasps out.

``preprocess -> neighbourhoods -> network -> orbit -> filters -> select``. Each stage is a
function with named thresholds; :class:`Detector` owns a network and runs the chain. The
service, the benchmark's model planner and the CLI all call :meth:`Detector.detect`.

Frames: input points are z-up (world or robot base), metres. Grasp poses are
``T_world_grasp`` in the hand frame of :mod:`orbitgrasp.model.grasp`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from .cloud import (
    NeighbourhoodConfig,
    Neighbourhoods,
    PreprocessConfig,
    PreprocessStats,
    build_neighbourhoods,
    preprocess,
)
from .grasp import PANDA, GripperSpec
from .orbit import (
    hand_rotations,
    orbit_directions,
    orbit_logits,
    table_backoff,
    tcp_positions,
    upward_approach_mask,
)
from .so3 import matrix_to_quaternion

__all__ = [
    "Candidates",
    "Detection",
    "DetectionConfig",
    "Detector",
    "Grasps",
    "orbit_candidates",
    "predict_coefficients",
    "rotation_nms",
    "select_grasps",
]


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
        table_height: z of the table plane (metres); finger boxes are kept above it by
            backing off (:func:`orbitgrasp.model.orbit.table_backoff`). ``None``: no check.
        nms_translation: grasps closer than this (metres) ...
        nms_rotation_deg: ... and with orientations closer than this (degrees, up to the
            hand's half-turn symmetry about the approach) as a better one are suppressed;
            ``nms_translation = 0`` disables NMS.
        rank_by: ``"quality"`` (best first) or ``"height"`` (the reference benchmark
            policy: highest TCP first among the grasps that passed ``min_quality``).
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

    def __post_init__(self) -> None:
        if self.orbit_samples < 1:
            raise ValueError(f"orbit_samples must be >= 1, got {self.orbit_samples}")
        if not 0.0 <= self.min_quality <= 1.0:
            raise ValueError(f"min_quality must lie in [0, 1], got {self.min_quality}")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if self.rank_by not in ("quality", "height"):
            raise ValueError(f"rank_by must be 'quality' or 'height', got {self.rank_by!r}")


@dataclass
class Grasps:
    """Ranked grasps, best first; every array has ``G`` rows. World frame, metres.

    Attributes:
        positions: ``(G, 3)`` tool centre points.
        rotations: ``(G, 3, 3)`` hand frames ``[x, y, z]`` (z approach, y closing).
        widths: ``(G,)`` opening to pre-shape the hand to.
        qualities: ``(G,)`` predicted success probabilities.
        contacts: ``(G, 3)`` the point the near finger rests by; normals ``(G, 3)`` there.
        scene_index: ``(G,)`` row of the contact in the preprocessed cloud.
    """

    positions: np.ndarray
    rotations: np.ndarray
    widths: np.ndarray
    qualities: np.ndarray
    contacts: np.ndarray
    normals: np.ndarray
    scene_index: np.ndarray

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
    """

    grasps: Grasps
    points: np.ndarray
    normals: np.ndarray
    coefficients: np.ndarray | None
    point_quality: np.ndarray
    stats: PreprocessStats
    timing: dict[str, float] = field(default_factory=dict)


@torch.no_grad()
def predict_coefficients(network: torch.nn.Module, hoods: Neighbourhoods, device: torch.device | str = "cpu") -> Tensor:
    """One forward pass over all neighbourhoods: ``(P, K)`` coefficients, float32, on CPU."""
    was_training = network.training
    network.eval()
    try:
        out = network(hoods.points.to(device), hoods.normals.to(device), hoods.batch.to(device))
    finally:
        network.train(was_training)
    return out.float().cpu()


@dataclass
class Candidates:
    """Every orbit orientation of every inner point: ``Q`` points x ``A`` approaches.

    Attributes:
        scene_index: ``(Q,)`` rows of the cloud; contacts ``(Q, 3)`` world; normals ``(Q, 3)``.
        approaches: ``(Q, A, 3)``; rotations ``(Q, A, 3, 3)``; positions ``(Q, A, 3)`` TCPs.
        logits: ``(Q, A)``; valid ``(Q, A)`` bool after the geometric filters.
        coefficients: ``(Q, K)``.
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


def orbit_candidates(
    hoods: Neighbourhoods, coefficients: Tensor, config: DetectionConfig, *, generator: torch.Generator | None = None
) -> Candidates:
    """Decode the orbit of every inner point into poses, logits and filter masks."""
    inner = hoods.inner
    contacts = hoods.points[inner] + hoods.means[hoods.batch[inner]]
    normals = hoods.normals[inner]
    coeffs = coefficients[inner]
    approaches = orbit_directions(normals, config.orbit_samples, generator=generator)
    logits = orbit_logits(coeffs, approaches)
    rotations = hand_rotations(normals, approaches)
    positions = tcp_positions(contacts, normals, config.gripper)[:, None, :].expand_as(approaches)
    valid = upward_approach_mask(approaches, config.min_angle_to_up_deg)
    if config.max_approach_angle_deg is not None:
        valid &= -approaches[..., 2] >= math.cos(math.radians(config.max_approach_angle_deg))
    if config.table_height is not None:
        positions, clear = table_backoff(positions, rotations, config.table_height, config.gripper)
        valid &= clear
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
    )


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


def select_grasps(cand: Candidates, config: DetectionConfig, *, max_candidates: int = 2000) -> tuple[Grasps, Tensor]:
    """Best valid orientation per point, quality threshold, ranking, NMS, top-k.

    Returns the grasps and the best probability per candidate point ``(Q,)``.
    """
    prob = torch.sigmoid(cand.logits).masked_fill(~cand.valid, 0.0)
    best_prob, best = prob.max(dim=1)
    rows = torch.nonzero(best_prob >= max(config.min_quality, 1e-12)).squeeze(-1)
    rows = rows[torch.argsort(best_prob[rows], descending=True, stable=True)][:max_candidates]
    cols = best[rows]
    positions = cand.positions[rows, cols]
    rotations = cand.rotations[rows, cols]
    if config.rank_by == "height":
        order = torch.argsort(positions[:, 2], descending=True, stable=True)
        rows, cols, positions, rotations = rows[order], cols[order], positions[order], rotations[order]
    keep = rotation_nms(positions.double(), rotations.double(), config.nms_translation, config.nms_rotation_deg)
    if config.top_k is not None:
        keep = keep[: config.top_k]
    rows, cols = rows[keep], cols[keep]
    g = len(rows)
    grasps = Grasps(
        positions=cand.positions[rows, cols].double().numpy(),
        rotations=cand.rotations[rows, cols].double().numpy(),
        widths=np.full(g, config.gripper.max_opening),
        qualities=prob[rows, cols].double().numpy(),
        contacts=cand.contacts[rows].double().numpy(),
        normals=cand.normals[rows].double().numpy(),
        scene_index=cand.scene_index[rows].numpy(),
    )
    return grasps, best_prob


class Detector:
    """The detection pipeline around one network.

    Args:
        network: maps ``(points, normals, batch)`` of mean-centred neighbourhoods to
            ``(P, K)`` SH coefficients (:class:`orbitgrasp.model.network.GraspQualityNet`).
        preprocess_config, neighbourhood_config: defaults of the first two stages.
        device: where the network runs.
    """

    def __init__(
        self,
        network: torch.nn.Module,
        *,
        preprocess_config: PreprocessConfig = PreprocessConfig(),
        neighbourhood_config: NeighbourhoodConfig = NeighbourhoodConfig(),
        device: torch.device | str = "cpu",
    ) -> None:
        self.network = network.to(device).eval()
        self.preprocess_config = preprocess_config
        self.neighbourhood_config = neighbourhood_config
        self.device = torch.device(device)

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
    ) -> Detection:
        """Run the whole chain on one cloud ``(N, 3)`` (z-up, metres)."""
        t0 = time.perf_counter()
        cloud = preprocess(points, normals=normals, camera_position=camera_position, config=self.preprocess_config)
        hood_config = self.neighbourhood_config
        if num_centers is not None:
            hood_config = replace(hood_config, num_centers=num_centers)
        table = config.table_height if config.table_height is not None else float(cloud.points[:, 2].min())
        hoods = build_neighbourhoods(cloud.points, cloud.normals, table_height=table, config=hood_config, centers=centers)
        t1 = time.perf_counter()
        coefficients = predict_coefficients(self.network, hoods, self.device)
        t2 = time.perf_counter()
        cand = orbit_candidates(hoods, coefficients, config)
        grasps, best_prob = select_grasps(cand, config)
        m = cloud.points.shape[0]
        point_quality = np.full(m, np.nan)
        np.fmax.at(point_quality, cand.scene_index.numpy(), best_prob.double().numpy())
        coeffs = None
        if return_coefficients:
            coeffs = np.full((m, coefficients.shape[1]), np.nan, dtype=np.float32)
            coeffs[cand.scene_index.numpy()] = cand.coefficients.numpy()
        t3 = time.perf_counter()
        return Detection(
            grasps=grasps,
            points=cloud.points,
            normals=cloud.normals,
            coefficients=coeffs,
            point_quality=point_quality,
            stats=cloud.stats,
            timing={"preprocess": t1 - t0, "inference": t2 - t1, "postprocess": t3 - t2},
        )
