"""Training examples: one neighbourhood per labelled object, its grasps as orbit targets.

An example is cut from a bundle scene (:class:`~orbitgrasp.model.data.bundle.TrainingBundle`)
around the centre of one object's labelled contacts (the mask centre): the same
:func:`~orbitgrasp.model.cloud.build_neighbourhoods` the detector uses, with that centre
given (object-centric mode), so the network sees training contexts built like
inference contexts. The targets are the object's grasps whose contact lies in the inner
ball: ``(row in the neighbourhood, approach, label)``.

Augmentation: a rotation about world z of the mean-centred points, normals and
approaches. (The network is exactly rotation-equivariant, so this only exercises its
numerics; it is kept because it is cheap and the reference recipe includes it.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from orbitgrasp.model.cloud import NeighbourhoodConfig, build_neighbourhoods
from orbitgrasp.model.data import REASONS
from orbitgrasp.model.data.bundle import TrainingBundle
from orbitgrasp.model.errors import OrbitGraspError

__all__ = ["Example", "build_examples", "feasible_mask", "rotate_about_z", "split_scenes"]


@dataclass
class Example:
    """One neighbourhood and its labelled grasps (CPU tensors, float32).

    Attributes:
        points: ``(P, 3)`` mean-centred context points; ``normals`` ``(P, 3)``.
        rows: ``(G,)`` int64 row (in ``points``) of each grasp's contact.
        approaches: ``(G, 3)`` unit approach directions; ``labels`` ``(G,)`` float 0/1.
        scene: bundle scene index; ``object``: placement index.
    """

    points: Tensor
    normals: Tensor
    rows: Tensor
    approaches: Tensor
    labels: Tensor
    scene: int
    object: int

    @property
    def positives(self) -> int:
        return int(self.labels.sum())


def split_scenes(
    num_scenes: int, val_fraction: float, seed: int, *, prefix: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Scene indices ``(train, val)``: a seeded split by scene, so no scene is in both.

    ``prefix``: the first ``prefix`` scenes are split as a bundle of ``prefix`` scenes
    would be, and the scenes after them on their own (the same fraction and seed), so a
    bundle grown from an earlier one (``orbitgrasp prepare --data OLD.npz NEW_FOLDER``)
    holds out the scenes that a run on the earlier one held out, and none it trained on.
    """
    if prefix is not None:
        if not 0 < prefix <= num_scenes:
            raise ValueError(f"split prefix must be in 1..{num_scenes} (the bundle's scenes), got {prefix}")
        head = split_scenes(prefix, val_fraction, seed)
        if prefix == num_scenes:
            return head
        tail = [part + prefix for part in split_scenes(num_scenes - prefix, val_fraction, seed)]
        return np.concatenate([head[0], tail[0]]), np.concatenate([head[1], tail[1]])
    order = np.random.default_rng(seed).permutation(num_scenes)
    n_val = round(val_fraction * num_scenes) if num_scenes > 1 else 0
    n_val = min(max(n_val, 1 if val_fraction > 0 and num_scenes > 1 else 0), num_scenes - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def feasible_mask(bundle: TrainingBundle, min_angle_to_up_deg: float = 75.0) -> np.ndarray:
    """``(G,)`` True for grasps the detector can output: not rejected by the table
    back-off, and not approaching upwards (:func:`~orbitgrasp.model.orbit.upward_approach_mask`)."""
    up_ok = bundle.approach[:, 2] < math.cos(math.radians(min_angle_to_up_deg))
    return up_ok & (bundle.reason != REASONS.index("table"))


def _view_config(view: str) -> NeighbourhoodConfig:
    """The neighbourhoods of a scene of this view (``"single"`` or ``"multi"``)."""
    return NeighbourhoodConfig.multi_view() if view == "multi" else NeighbourhoodConfig()


def build_examples(
    bundle: TrainingBundle,
    scenes: np.ndarray,
    *,
    table_height: float = 0.05,
    config: NeighbourhoodConfig | None = None,
    grasps: np.ndarray | None = None,
) -> list[Example]:
    """One example per (scene, object) with labels, in scene/object order.

    ``config``: the neighbourhoods of every scene; ``None`` (the default) follows each
    scene's view, as the reference does: :class:`NeighbourhoodConfig` (a 700-800-point
    context) for single-view scenes, :meth:`NeighbourhoodConfig.multi_view` (800-900) for
    multi-view ones. ``grasps``: optional ``(G,)`` bool mask of the bundle's grasps to use
    (e.g. :func:`feasible_mask`); the others are left out of the targets.
    """
    out: list[Example] = []
    use = np.ones(len(bundle.label), bool) if grasps is None else np.asarray(grasps, bool)
    for s in scenes.tolist():
        scene_config = config if config is not None else _view_config(bundle.scenes[s].get("view", "single"))
        pts, nrm = bundle.cloud(s)
        sel = np.flatnonzero((bundle.grasp_scene == s) & use)
        for obj in np.unique(bundle.grasp_object[sel]).tolist():
            g = sel[bundle.grasp_object[sel] == obj]
            rows_scene = bundle.grasp_row[g].astype(np.int64)
            centre = pts[np.unique(rows_scene)].mean(axis=0, keepdims=True)
            try:
                hood = build_neighbourhoods(pts, nrm, table_height=table_height, config=scene_config, centers=centre)
            except OrbitGraspError:
                continue
            inner_rows = torch.nonzero(hood.inner).flatten()
            lookup = {int(r): i for i, r in zip(inner_rows.tolist(), hood.scene_index[inner_rows].tolist())}
            keep = [i for i, r in enumerate(rows_scene.tolist()) if r in lookup]
            if not keep:
                continue
            k = np.asarray(keep)
            out.append(
                Example(
                    points=hood.points.float(),
                    normals=hood.normals.float(),
                    rows=torch.tensor([lookup[int(r)] for r in rows_scene[k]], dtype=torch.int64),
                    approaches=torch.from_numpy(bundle.approach[g[k]]).float(),
                    labels=torch.from_numpy(bundle.label[g[k]].astype(np.float32)),
                    scene=s,
                    object=int(obj),
                )
            )
    return out


def rotate_about_z(example: Example, angle: float) -> Example:
    """The example rotated by ``angle`` (radians) about world z."""
    c, s = math.cos(angle), math.sin(angle)
    r = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=example.points.dtype)
    return Example(
        points=example.points @ r.T,
        normals=example.normals @ r.T,
        rows=example.rows,
        approaches=example.approaches @ r.T,
        labels=example.labels,
        scene=example.scene,
        object=example.object,
    )
