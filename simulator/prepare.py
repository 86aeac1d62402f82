"""Rebuild each shard scene's observed cloud from its spec, and pack a training bundle.

A scene entry of :mod:`orbitgrasp.model.data.records` holds the settled object poses,
the cameras, the renderer and the noise seed. Restoring the objects (no physics),
rendering the same cameras and drawing the same noise reproduces the observation; the
preprocessing of data generation then gives back the very cloud the contacts were
sampled from. :func:`prepare_bundle` checks that: every labelled contact must be a point
of the rebuilt cloud (to 1e-6 m), else the scene is reported and left out.
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from orbitgrasp.model.cloud import Cloud, PreprocessConfig, preprocess
from orbitgrasp.model.data import GraspRecords, read_shard
from orbitgrasp.model.data.bundle import TrainingBundle
from orbitgrasp.model.table import TableNormals, level_normals_near_table

from .bullet import World
from .camera import Camera, Intrinsics, observe
from .hand import Hand
from .scene import TABLE_HEIGHT, Scene, SceneSpec

__all__ = ["camera_from_dict", "prepare_bundle", "rebuild_cloud"]

log = logging.getLogger(__name__)


def camera_from_dict(d: dict[str, Any]) -> Camera:
    w, h, fx, fy, cx, cy = d["intrinsics"]
    return Camera(
        Intrinsics(int(w), int(h), float(fx), float(fy), float(cx), float(cy)),
        np.asarray(d["t_world_camera"], dtype=np.float64).reshape(4, 4),
        near=float(d["near"]),
        far=float(d["far"]),
    )


def _relocate(spec: dict[str, Any], old_root: str | None, new_root: Path | None) -> dict[str, Any]:
    """The spec with object files under ``old_root`` moved to ``new_root`` (another machine)."""
    if old_root is None or new_root is None or Path(old_root) == Path(new_root):
        return spec
    placements = []
    for p in spec["placements"]:
        path = Path(p["urdf"])
        if path.is_relative_to(old_root):
            path = Path(new_root) / path.relative_to(old_root)
        placements.append({**p, "urdf": str(path)})
    return {**spec, "placements": placements}


def rebuild_cloud(
    world: World,
    entry: dict[str, Any],
    *,
    objects_root: Path | None = None,
    generated_with: str | None = None,
) -> Cloud:
    """The preprocessed cloud of one scene entry, rebuilt in ``world`` (which is reset).

    ``generated_with`` is the object root the data was generated with (the dataset's
    ``config.json``); object paths under it are looked up under ``objects_root`` instead.
    """
    renderer = "egl" if world.egl else "tiny"
    if entry.get("renderer", renderer) != renderer:
        raise RuntimeError(f"scene {entry['id']} was rendered with {entry['renderer']}, this world uses {renderer}")
    world.reset()
    scene = Scene(world, objects_root)
    scene.restore(SceneSpec.from_dict(_relocate(entry["spec"], generated_with, objects_root)))
    Hand(world)  # at home, as when the scene was observed
    cameras = [camera_from_dict(c) for c in entry["cameras"]]
    obs = observe(world, cameras, noise_std=entry["noise_std"], rng=np.random.default_rng(entry["noise_seed"]))
    return scene_cloud(obs.points, obs.point_camera_positions, entry)


def scene_cloud(points: np.ndarray, camera_positions: np.ndarray, entry: dict[str, Any]) -> Cloud:
    """The training cloud of a scene's observation (``(N, 3)`` world points, each point's
    camera ``(N, 3)``) under the settings its entry records: the benchmark crop and
    reference preprocessing with the entry's ``std_ratio`` and, where the entry has
    ``table_normals`` (``{"low": .., "high": ..}``), the near-table normals levelled at the
    scene's table (:func:`orbitgrasp.model.table.level_normals_near_table`). Data
    generation and the rebuild for training both call it, so their clouds are the same.
    """
    band = entry.get("table_normals")
    config = replace(PreprocessConfig.benchmark(std_ratio=entry["std_ratio"]), horizontal_z=band is not None)
    cloud = preprocess(points, camera_position=camera_positions, config=config)
    if band is None:
        return cloud
    normals = level_normals_near_table(cloud.points, cloud.normals, cloud.horizontal_z, TABLE_HEIGHT,
                                       TableNormals(**band))
    return replace(cloud, normals=normals)


def _job_config(folder: Path) -> dict[str, Any]:
    """A dataset folder's ``config.json`` (``{}`` without one); jobs recorded before the
    ``gripper`` setting were Panda jobs."""
    config = folder / "config.json"
    return json.loads(config.read_text()) if config.exists() else {}


def _bundle_of_shard(
    world: World, path: Path, objects_root: Path | None, generated_with: str | None, source: str,
    gripper: str = "panda",
) -> tuple[TrainingBundle, int]:
    shard = read_shard(path)
    parts, skipped = [], 0
    for local, entry in enumerate(shard.scenes):
        recs: GraspRecords = shard.records.take(np.flatnonzero(shard.records.scene == local))
        if len(recs) == 0:
            continue
        cloud = rebuild_cloud(world, entry, objects_root=objects_root, generated_with=generated_with)
        dist, rows = cKDTree(cloud.points.astype(np.float64)).query(recs.point.astype(np.float64), k=1)
        if dist.max() > 1e-6:
            log.warning("%s scene %s: %d contacts are not in the rebuilt cloud (max %.2e m); skipped",
                        path.name, entry["id"], int((dist > 1e-6).sum()), dist.max())
            skipped += 1
            continue
        n = len(recs)
        parts.append(
            TrainingBundle(
                points=cloud.points, normals=cloud.normals,
                offsets=np.array([0, len(cloud.points)]),
                grasp_scene=np.zeros(n, np.int32), grasp_row=rows.astype(np.int32),
                grasp_object=recs.object, approach=recs.approach, label=recs.label, reason=recs.reason,
                scenes=[{"id": entry["id"], "kind": entry["kind"], "view": entry["view"], "source": source,
                         "gripper": gripper}],
            )
        )
    return (TrainingBundle.concatenate(parts) if parts else None), skipped  # type: ignore[return-value]


def prepare_bundle(
    datasets: list[Path], out: Path, *, objects_root: Path | None = None, progress: bool = True
) -> TrainingBundle:
    """Rebuild every scene of the shards in ``datasets`` (dataset folders) into one bundle at ``out``."""
    shards = [(d, p) for d in datasets for p in sorted(Path(d).glob("shard-*.npz"))]
    if not shards:
        raise FileNotFoundError(f"no shards in {', '.join(map(str, datasets))}")
    from tqdm import tqdm

    jobs = {Path(d): _job_config(Path(d)) for d in datasets}
    grippers = {c.get("gripper", "panda") for c in jobs.values()}
    if len(grippers) > 1:
        raise ValueError(f"the datasets label grasps for different grippers ({', '.join(sorted(grippers))}): "
                         "a model learns one hand's grasp quality, bundle them separately")
    parts, skipped = [], 0
    with World() as world:
        for d, p in tqdm(shards, desc="rebuild clouds", unit="shard", disable=not progress):
            job = jobs[Path(d)]
            b, s = _bundle_of_shard(world, p, objects_root, job.get("objects"), source=f"{Path(d).name}/{p.name}",
                                    gripper=job.get("gripper", "panda"))
            skipped += s
            if b is not None:
                parts.append(b)
    bundle = TrainingBundle.concatenate(parts)
    bundle.save(out)
    log.info("bundle %s: %d scenes, %d grasps, %d scenes skipped", out, bundle.num_scenes, len(bundle.label), skipped)
    return bundle
