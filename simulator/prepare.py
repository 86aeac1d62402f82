"""Rebuild each shard scene's observed cloud from its spec, and pack a training bundle.

A scene entry of :mod:`orbitgrasp.model.data.records` holds the settled object poses,
the cameras, the renderer and the noise seed. Restoring the objects (no physics),
rendering the same cameras and drawing the same noise reproduces the observation; the
preprocessing of data generation then gives back the very cloud the contacts were
sampled from. :func:`prepare_bundle` checks that: every labelled contact must be a point
of the rebuilt cloud (to 1e-6 m). Labels whose contact is not are reported and left out
(:data:`MAX_LOST_FRACTION` of a scene's at most, else the whole scene is). Shards made
before :class:`~.bullet.World` drew a reloaded object at its own scale have such labels: a
second instance of one object in a scene, or one drawn again after a rejected placement,
was rendered at the first instance's size, and its contacts lie on that surface.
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

from .bullet import RENDER_REVISION, World
from .camera import Camera, Intrinsics, observe
from .hand import Hand
from .scene import TABLE_HEIGHT, Scene, SceneSpec

__all__ = ["MAX_LOST_FRACTION", "camera_from_dict", "prepare_bundle", "rebuild_cloud"]

#: A scene whose labels are more than this fraction off its rebuilt cloud is left out whole.
MAX_LOST_FRACTION = 0.5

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
) -> tuple[TrainingBundle | None, int, int]:
    """One shard's scenes as a bundle; also the number of scenes and of labels left out."""
    shard = read_shard(path)
    parts, skipped, dropped = [], 0, 0
    for local, entry in enumerate(shard.scenes):
        recs: GraspRecords = shard.records.take(np.flatnonzero(shard.records.scene == local))
        if len(recs) == 0:
            continue
        cloud = rebuild_cloud(world, entry, objects_root=objects_root, generated_with=generated_with)
        dist, rows = cKDTree(cloud.points.astype(np.float64)).query(recs.point.astype(np.float64), k=1)
        found = dist <= 1e-6
        if not found.all():
            lost = int((~found).sum())
            whole = lost > MAX_LOST_FRACTION * len(recs)
            log.warning("%s scene %s: %d of %d labels have contacts not in the rebuilt cloud (objects %s, "
                        "up to %.2e m off; rendered with revision %d, this simulator's is %d); %s",
                        source, entry["id"], lost, len(recs), sorted({int(o) for o in recs.object[~found]}),
                        dist.max(), entry.get("render_revision", 1), RENDER_REVISION,
                        "scene skipped" if whole else "those labels left out")
            if whole:
                skipped += 1
                dropped += len(recs)
                continue
            dropped += lost
            keep = np.flatnonzero(found)
            recs, rows = recs.take(keep), rows[keep]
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
    return (TrainingBundle.concatenate(parts) if parts else None), skipped, dropped


def prepare_bundle(
    datasets: list[Path], out: Path, *, objects_root: Path | None = None, progress: bool = True
) -> TrainingBundle:
    """Rebuild every scene of the shards in ``datasets`` into one bundle at ``out``.

    Each entry of ``datasets`` is a dataset folder (its shards are rebuilt) or a bundle
    ``.npz`` written by an earlier run (taken as it is, so that adding a dataset rebuilds
    only the new one); the result is their concatenation in the order given, the same
    bundle as one run over all the folders.

    Raises:
        FileNotFoundError: no shards and no bundle.
        ValueError: labels for two grippers, or no scene left once the checks have run.
    """
    bundles = {Path(d): TrainingBundle.load(d) for d in datasets if Path(d).suffix == ".npz"}
    folders = [Path(d) for d in datasets if Path(d) not in bundles]
    shards = {d: sorted(d.glob("shard-*.npz")) for d in folders}
    if not bundles and not any(shards.values()):
        raise FileNotFoundError(f"no shards in {', '.join(map(str, datasets))}")
    from tqdm import tqdm

    jobs = {d: _job_config(d) for d in folders}
    grippers = {c.get("gripper", "panda") for c in jobs.values()}
    grippers |= {s.get("gripper", "panda") for b in bundles.values() for s in b.scenes}
    if len(grippers) > 1:
        raise ValueError(f"the datasets label grasps for different grippers ({', '.join(sorted(grippers))}): "
                         "a model learns one hand's grasp quality, bundle them separately")
    parts, skipped, dropped = [], 0, 0
    bar = tqdm(total=sum(map(len, shards.values())), desc="rebuild clouds", unit="shard", disable=not progress)
    with World() as world, bar:
        for d in map(Path, datasets):
            if d in bundles:
                parts.append(bundles[d])
                continue
            job = jobs[d]
            for p in shards[d]:
                b, s, n = _bundle_of_shard(world, p, objects_root, job.get("objects"),
                                           source=f"{d.name}/{p.name}", gripper=job.get("gripper", "panda"))
                skipped += s
                dropped += n
                if b is not None:
                    parts.append(b)
                bar.update()
    if not parts:
        raise ValueError(f"no scene of {', '.join(map(str, datasets))} left to bundle ({skipped} skipped)")
    bundle = TrainingBundle.concatenate(parts)
    bundle.save(out)
    log.info("bundle %s: %d scenes, %d grasps; %d scenes skipped, %d labels left out", out, bundle.num_scenes,
             len(bundle.label), skipped, dropped)
    return bundle
