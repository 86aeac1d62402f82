"""A geometric antipodal grasp planner: a benchmark baseline that needs no trained model.

It decodes grasps exactly like the model (:mod:`orbitgrasp.model.orbit`): a contact
``p`` with outward normal ``n`` gets the closing direction ``y = n``, the TCP at
``p - tcp_offset n`` and approach directions on its orbit ``{r3 : n . r3 = 0}``; upward
approaches are dropped and finger boxes below the table are backed off. Instead of a
learned quality, each candidate is scored against the observed cloud in its hand frame
(TCP origin, ``z`` approach, ``y`` closing; :mod:`orbitgrasp.model.grasp`):

- **collision** (hard): the detector's stage,
  :func:`orbitgrasp.model.collision.collision_filter`, with the detector's default
  :class:`CollisionConfig`: the fingers, the gap behind the pads and the 20 cm hand body,
  swept back along the approach by ``approach_clearance``, hold no cloud point (points
  within ``table_margin`` of the table are the table's) and stay above the table. As in
  the detector, only the ``max_checks`` best candidates (by quality) are checked (more
  in batches up to ``max_checks_total`` while none is clear), and
  ``collision=None`` turns the stage off (``approach_clearance=0``: the grasp pose only),
  so that both planners can be run under the same filter.
- **support** (hard, then soft): at least ``min_points_between`` points in the closing
  region (between the pads: ``|y| < max_opening / 2``, pad depth along ``z``, finger
  width along ``x``); more points score higher up to ``target_points_between``.
- **antipodality** (soft): the best ``-n_q . n`` over closing-region points ``q`` at least
  ``antipodal_min_separation`` beyond the contact along ``-n`` (an opposite surface
  within the opening, facing the other way). A single view rarely sees that far
  surface, so an object that merely fits between the fingers (nothing observed in the
  far finger) gets ``occluded_antipodal_credit`` at least.
- **top-down** (soft): ``-z_approach``, clipped to [0, 1].
- **height** (soft): TCP height above the table, relative to the highest scene point.

The quality is the weighted mean of the soft terms (weights sum to 1), so it lies in
[0, 1]; candidates failing a hard test are dropped (collision last: it checks the best
candidates first). The best orientation per contact is
kept, then ranking by quality, :func:`rotation_nms` and ``top_k``. Contacts are drawn
with a generator seeded by ``seed`` (the same seed and cloud give the same grasps).

Limitation: only observed points are obstacles. A finger that enters an object through
a face no camera saw (its interior and hidden faces hold no points) is not detected, so
in a single view a tilted approach near the hidden side of a wide object can pass.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from orbitgrasp.model.cloud import PreprocessConfig, preprocess
from orbitgrasp.model.collision import CollisionConfig, collision_filter
from orbitgrasp.model.detection import Grasps, rotation_nms
from orbitgrasp.model.grasp import PANDA, GripperSpec
from orbitgrasp.model.orbit import (
    hand_rotations,
    orbit_directions,
    table_backoff,
    tcp_positions,
    upward_approach_mask,
)

from .plan_types import NOTHING_TO_PLAN, PlanResult, empty_grasps

__all__ = ["BaselineConfig", "BaselinePlanner", "score_candidates"]


@dataclass(frozen=True)
class BaselineConfig:
    """Settings of :class:`BaselinePlanner` (lengths in metres).

    Attributes:
        num_contacts: contacts sampled per cloud.
        orbit_samples: approach directions per contact (evenly spaced, random phase).
        min_contact_height: contacts lie more than this above the table.
        min_angle_to_up_deg: approaches at most this far from world +z are dropped.
        collision: the hand-versus-cloud-and-table check (the detector's default), or
            ``None`` for none (as ``DetectionConfig.collision``). Its ``table_margin``
            (the default's without a check) also says which cloud points are the table
            (no support, no antipodal partner).
        max_neighbors: at most this many cloud points (the nearest to the TCP) are
            looked at per contact for support and antipodality.
        min_points_between: fewer points between the pads reject the candidate.
        target_points_between: this many or more give full support score.
        antipodal_min_separation: an opposite point must lie at least this far beyond
            the contact along ``-n``.
        occluded_antipodal_credit: antipodality score of a fitting object whose far
            side is not observed.
        weight_antipodal, weight_top_down, weight_height, weight_support: weights of
            the soft terms (normalised to sum 1).
        min_quality: candidates scoring lower are dropped.
        top_k: at most this many grasps (``None``: all).
        nms_translation, nms_rotation_deg: as in :class:`DetectionConfig`.
        gripper: the hand.
        preprocess: cloud preprocessing (default: the benchmark crop, reference settings,
            voxel 5.5 mm, normals towards the camera).
    """

    num_contacts: int = 256
    orbit_samples: int = 18
    min_contact_height: float = 0.01
    min_angle_to_up_deg: float = 75.0
    collision: CollisionConfig | None = field(default_factory=CollisionConfig)
    max_neighbors: int = 1024
    min_points_between: int = 3
    target_points_between: int = 20
    antipodal_min_separation: float = 0.005
    occluded_antipodal_credit: float = 0.3
    weight_antipodal: float = 0.4
    weight_top_down: float = 0.3
    weight_height: float = 0.2
    weight_support: float = 0.1
    min_quality: float = 0.0
    top_k: int | None = None
    nms_translation: float = 0.01
    nms_rotation_deg: float = 30.0
    gripper: GripperSpec = PANDA
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig.benchmark)

    def __post_init__(self) -> None:
        for name in ("num_contacts", "orbit_samples", "max_neighbors", "target_points_between"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        weights = (self.weight_antipodal, self.weight_top_down, self.weight_height, self.weight_support)
        if min(weights) < 0 or sum(weights) <= 0:
            raise ValueError("score weights must be >= 0 and not all zero")
        if not 0.0 <= self.min_quality <= 1.0:
            raise ValueError(f"min_quality must lie in [0, 1], got {self.min_quality}")
        if not 0.0 <= self.occluded_antipodal_credit <= 1.0:
            raise ValueError("occluded_antipodal_credit must lie in [0, 1]")
        if self.top_k is not None and self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")

    def table_margin(self) -> float:
        """Cloud points less than this above the table are the table's (metres): the
        collision check's ``table_margin``, or the default check's when it is off."""
        return (self.collision or CollisionConfig()).table_margin

    def pad_radius(self) -> float:
        """Radius about the TCP that holds the closing region (after the largest backoff)."""
        g = self.gripper
        tip = g.tip_ahead_of_tcp
        x = g.finger_box[0] / 2.0
        y = g.max_opening / 2.0
        z = max(abs(tip), abs(tip - g.finger_depth))
        return math.sqrt(x * x + y * y + z * z) + g.table_backoff_max


@dataclass
class _Scores:
    quality: torch.Tensor  # (S, A), 0 where invalid
    valid: torch.Tensor  # (S, A)
    positions: torch.Tensor  # (S, A, 3) TCPs after backoff
    rotations: torch.Tensor  # (S, A, 3, 3)
    collisions: int = 0  # checked candidates dropped by the collision stage


def score_candidates(
    contacts: np.ndarray,
    normals: np.ndarray,
    cloud_points: np.ndarray,
    cloud_normals: np.ndarray,
    *,
    table_height: float,
    scene_top: float,
    config: BaselineConfig = BaselineConfig(),
    generator: torch.Generator | None = None,
) -> _Scores:
    """Geometric quality of every orbit orientation of every contact: ``(S, A)``.

    ``contacts``/``normals`` ``(S, 3)``; ``cloud_points``/``cloud_normals`` ``(M, 3)``
    the obstacle cloud (the table already removed); world frame, metres.
    """
    g = config.gripper
    fx = g.finger_box[0]
    half_open, tip, depth = g.max_opening / 2.0, g.tip_ahead_of_tcp, g.finger_depth
    p = torch.from_numpy(np.asarray(contacts, dtype=np.float64))
    n = torch.from_numpy(np.asarray(normals, dtype=np.float64))
    n = n / n.norm(dim=1, keepdim=True)
    s = p.shape[0]
    approaches = orbit_directions(n, config.orbit_samples, generator=generator)  # (S, A, 3)
    rotations = hand_rotations(n, approaches)  # (S, A, 3, 3)
    tcp0 = tcp_positions(p, n, g)  # (S, 3)
    positions, clear = table_backoff(tcp0[:, None, :].expand_as(approaches), rotations, table_height, g)
    backoff = ((tcp0[:, None, :] - positions) * approaches).sum(-1)  # (S, A), >= 0
    valid = upward_approach_mask(approaches, config.min_angle_to_up_deg) & clear

    a = rotations.shape[1]
    between = torch.zeros(s, a, dtype=torch.int64)
    antipodal = torch.zeros(s, a, dtype=torch.float32)
    m = cloud_points.shape[0]
    pairs = torch.nonzero(valid)  # (V, 2) (contact, approach): only these are checked
    if m and len(pairs):
        k = min(config.max_neighbors, m)
        tree = cKDTree(cloud_points)
        _, idx = tree.query(tcp0.numpy(), k=k, distance_upper_bound=config.pad_radius())
        idx = idx.reshape(s, k)
        present = torch.from_numpy(idx < m)
        idx_t = torch.from_numpy(np.where(idx < m, idx, 0))
        cp = torch.from_numpy(np.asarray(cloud_points, dtype=np.float32))
        cn = torch.from_numpy(np.asarray(cloud_normals, dtype=np.float32))
        offsets = cp[idx_t] - tcp0[:, None, :].float()  # (S, K, 3)
        opposite = (-(cn[idx_t] * n[:, None, :].float()).sum(-1)).clamp(0.0, 1.0)  # (S, K)
        rot32, back32 = rotations.float(), backoff.float()
        y_far = g.tcp_offset - config.antipodal_min_separation
        chunk = max(1, 1_000_000 // k)
        for lo in range(0, len(pairs), chunk):
            si, ai = pairs[lo : lo + chunk].unbind(1)
            # Hand-frame coordinates of the contact's neighbours, (c, K, 3); the backoff
            # moves the TCP along -z, so every point's z grows by the backoff distance.
            h = torch.einsum("ckj,cji->cki", offsets[si], rot32[si, ai])
            x, y = h[..., 0].abs(), h[..., 1]
            z = h[..., 2] + back32[si, ai][:, None]
            pad = (x <= fx / 2.0) & (y.abs() < half_open) & (z >= tip - depth) & (z <= tip) & present[si]
            between[si, ai] = pad.sum(-1)
            antipodal[si, ai] = ((pad & (y < y_far)) * opposite[si]).amax(-1)
    valid &= between >= config.min_points_between

    weights = torch.tensor(
        [config.weight_antipodal, config.weight_top_down, config.weight_height, config.weight_support],
        dtype=torch.float64,
    )
    weights = weights / weights.sum()
    span = max(float(scene_top) - float(table_height), 1e-6)
    terms = torch.stack(
        [
            antipodal.double().clamp_min(config.occluded_antipodal_credit),
            (-approaches[..., 2]).clamp(0.0, 1.0),
            ((positions[..., 2] - table_height) / span).clamp(0.0, 1.0),
            (between.double() / config.target_points_between).clamp(max=1.0),
        ],
        dim=-1,
    )
    quality = (terms @ weights).clamp(0.0, 1.0)
    collisions = 0
    if config.collision is not None:
        free, collisions = collision_filter(
            quality.masked_fill(~valid, -1.0).flatten().numpy(),
            positions.reshape(-1, 3).numpy(),
            rotations.reshape(-1, 3, 3).numpy(),
            cloud_points,
            min_score=config.min_quality,
            gripper=g,
            config=config.collision,
            table_height=float(table_height),
        )
        valid = torch.from_numpy(free).view_as(valid)
    quality = quality.masked_fill(~valid, 0.0)
    return _Scores(quality=quality, valid=valid, positions=positions, rotations=rotations, collisions=collisions)


class BaselinePlanner:
    """The geometric antipodal planner (see the module docstring).

    Args:
        config: :class:`BaselineConfig`.
        seed: seeds the contact sampling and orbit phases of every :meth:`plan` call.
    """

    name = "baseline"

    def __init__(self, config: BaselineConfig | None = None, *, seed: int = 0) -> None:
        self.config = config or BaselineConfig()
        self.seed = int(seed)

    def plan(
        self, points: np.ndarray, camera_position: np.ndarray | None, *, table_height: float
    ) -> PlanResult:
        cfg = self.config
        table = float(table_height)
        t0 = time.perf_counter()
        info: dict[str, Any] = {"planner": self.name, "seed": self.seed}
        try:
            cloud = preprocess(points, camera_position=camera_position, config=cfg.preprocess)
        except NOTHING_TO_PLAN as e:
            info["error"] = str(e)
            return PlanResult(empty_grasps(), {"total": time.perf_counter() - t0}, info)
        info["preprocess"] = asdict(cloud.stats)
        info["cloud_points"] = len(cloud)
        t1 = time.perf_counter()

        rng = np.random.default_rng(self.seed)
        eligible = np.flatnonzero(cloud.points[:, 2] > table + cfg.min_contact_height)
        if eligible.size == 0:
            info["error"] = f"no points more than {cfg.min_contact_height} m above the table"
            return PlanResult(empty_grasps(), {"preprocess": t1 - t0, "total": time.perf_counter() - t0}, info)
        chosen = np.sort(rng.choice(eligible, size=min(cfg.num_contacts, eligible.size), replace=False))
        generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
        obstacle = cloud.points[:, 2] > table + cfg.table_margin()
        scores = score_candidates(
            cloud.points[chosen],
            cloud.normals[chosen],
            cloud.points[obstacle],
            cloud.normals[obstacle],
            table_height=table,
            scene_top=float(cloud.points[:, 2].max()),
            config=cfg,
            generator=generator,
        )
        t2 = time.perf_counter()
        grasps = self._select(scores, cloud.points[chosen], cloud.normals[chosen], chosen)
        t3 = time.perf_counter()
        info["candidates"] = int(scores.valid.numel())
        info["valid_candidates"] = int(scores.valid.sum())
        info["collisions"] = scores.collisions
        timing = {"preprocess": t1 - t0, "score": t2 - t1, "select": t3 - t2, "total": t3 - t0}
        return PlanResult(grasps, timing, info)

    def _select(
        self, scores: _Scores, contacts: np.ndarray, normals: np.ndarray, index: np.ndarray
    ) -> Grasps:
        cfg = self.config
        best_q, best = scores.quality.max(dim=1)
        rows = torch.arange(best_q.shape[0])
        ok = scores.valid[rows, best] & (best_q >= cfg.min_quality)
        rows, cols = rows[ok], best[ok]
        order = torch.argsort(best_q[rows], descending=True, stable=True)
        rows, cols = rows[order], cols[order]
        keep = rotation_nms(
            scores.positions[rows, cols], scores.rotations[rows, cols], cfg.nms_translation, cfg.nms_rotation_deg
        )
        if cfg.top_k is not None:
            keep = keep[: cfg.top_k]
        rows, cols = rows[keep], cols[keep]
        r = rows.numpy()
        return Grasps(
            positions=scores.positions[rows, cols].numpy().astype(np.float64),
            rotations=scores.rotations[rows, cols].numpy().astype(np.float64),
            widths=np.full(len(r), cfg.gripper.max_opening),
            qualities=scores.quality[rows, cols].numpy().astype(np.float64),
            contacts=contacts[r].astype(np.float64).reshape(-1, 3),
            normals=normals[r].astype(np.float64).reshape(-1, 3),
            scene_index=index[r].astype(np.int64),
        )
