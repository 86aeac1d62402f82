"""Training data: mask-centred orbit grasps labelled by executing them in physics.

For each scene (pile or packed, ``Poisson(4) + 1`` training objects, one random camera or
the three fixed ones, 0.8 mm point noise): preprocess the observed cloud exactly as at
inference (training outlier ratio 3.0); for every visible object (the simulator's
segmentation), ``points_per_object`` contact points spread over it by farthest point
sampling; for each point, ``orientations`` approaches on its orbit (stratified random);
each grasp labelled by :func:`~.execution.execute_grasp` -- the benchmark's own execution
and physics. Cheap rejections come first and record their reason: finger boxes below
the table (never executed) and a colliding pregrasp (no physics stepped). A label is 1
only when the fingers lifted the object the contact point lies on.

Scenes are numbered globally; scene ``i`` draws everything from generators seeded with
``(seed, i)``, so a shard's content does not depend on workers, order or restarts. Shard
``k`` holds scenes ``[k * scenes_per_shard, (k + 1) * scenes_per_shard)`` (one scene by
default, so a killed job loses at most the scenes in progress) and is written atomically.

Long jobs. A shard that raises does not end the job: its traceback goes to
``shard-KKKKK.failed.json`` and the manifest's ``failed`` list, and the other shards go
on. A rerun skips the shards that exist and retries the failed ones (``retry_failed``;
a failure of the scene content itself recurs, one of the machine -- memory, a missing
file -- may not). A scene that gives no labels (its cloud did not survive preprocessing,
or no object had enough visible points) is kept in its shard with the reason under
``"skipped"`` and counted in the manifest. The local runner uses all cores by default;
given a Ray address the same shard tasks run on a Ray cluster.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import resource
import time
import traceback
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from orbitgrasp.model.cloud import farthest_point_sampling
from orbitgrasp.model.data import REASONS, GraspRecords, Shard, read_shard, shard_name, write_shard
from orbitgrasp.model.errors import OrbitGraspError
from orbitgrasp.model.grasp import GRIPPERS, GripperSpec, gripper_preset
from orbitgrasp.model.orbit import hand_rotations, orbit_directions, table_backoff, tcp_positions
from orbitgrasp.model.table import TableNormals

from .bullet import RENDER_REVISION, World, pose
from .camera import Camera, multi_view, observe, random_view
from .execution import GraspOutcome, execute_grasp
from .hand import Hand, resolve_hand_urdf
from .objects import resolve
from .prepare import scene_cloud
from .scene import TABLE_HEIGHT, Scene

__all__ = [
    "DatagenConfig",
    "ShardFailure",
    "ShardStats",
    "failure_name",
    "generate_shard",
    "label_grasps",
    "label_scene",
    "recorded_config",
    "run_datagen",
]

log = logging.getLogger(__name__)

_REASON = {name: i for i, name in enumerate(REASONS)}
_OUTCOME_REASON = {
    GraspOutcome.COLLISION_PREGRASP: "collision_pregrasp",
    GraspOutcome.NOTHING_GRASPED: "nothing_grasped",
    GraspOutcome.DROPPED: "dropped",
    GraspOutcome.TABLE: "table_contact",
}


@dataclass(frozen=True)
class DatagenConfig:
    """What to generate. Defaults follow the brief (sections 1 and 3)."""

    scene: str = "pile"
    view: str = "single"
    scenes: int = 100
    seed: int = 0
    objects: str | None = None  # VGN-layout root (its <scene>/train split); None: built-in set
    hand: str | None = None  # hand URDF; None: <objects>/panda/hand.urdf if present (Panda), else built in
    gripper: str = "panda"  # a GRIPPERS preset: the simulated hand and the labelled grasps' geometry
    scenes_per_shard: int = 1
    mean_objects: float = 4.0  # objects per scene ~ Poisson(mean) + 1
    max_objects: int = 10
    points_per_object: int = 20
    orientations: int = 36
    min_object_points: int = 10  # visible points (after preprocessing) for an object to be sampled
    min_point_height: float = 0.002  # contacts at least this far above the table (m)
    noise_std: float = 0.0008
    std_ratio: float = 3.0
    camera: str = "orbitgrasp"
    # how an object's contacts are drawn: "fps" (farthest-point sampling over its points) or
    # "normal_weighted" (without replacement, weighted by 1 - |n_z| + 0.03, favouring side
    # faces, as the OrbitGrasp paper's code does)
    contact_sampling: str = "fps"
    # level the normals of points 1-15 mm above the table (orbitgrasp.model.table.
    # level_normals_near_table), as the OrbitGrasp paper's code does; the detector must
    # then run with DetectionConfig(table_normals=TableNormals())
    table_normals: bool = False

    def __post_init__(self) -> None:
        if self.contact_sampling not in CONTACT_SAMPLINGS:
            raise ValueError(f"contact_sampling must be one of {', '.join(CONTACT_SAMPLINGS)}, "
                             f"got {self.contact_sampling!r}")
        if self.scene not in ("pile", "packed"):
            raise ValueError(f"scene must be 'pile' or 'packed', got {self.scene!r}")
        if self.view not in ("single", "multi"):
            raise ValueError(f"view must be 'single' or 'multi', got {self.view!r}")
        if self.scenes < 1 or self.scenes_per_shard < 1:
            raise ValueError("scenes and scenes_per_shard must be >= 1")
        if self.gripper not in GRIPPERS:
            raise ValueError(f"gripper must be one of {', '.join(sorted(GRIPPERS))}, got {self.gripper!r}")

    @property
    def num_shards(self) -> int:
        return math.ceil(self.scenes / self.scenes_per_shard)

    def shard_scenes(self, index: int) -> range:
        return range(index * self.scenes_per_shard, min(self.scenes, (index + 1) * self.scenes_per_shard))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class ShardStats:
    """Counts and cost of one shard (summed into ``manifest.json``)."""

    index: int
    scenes: int
    labels: int
    positives: int
    executed: int
    reasons: dict[str, int]
    cpu_s: float
    wall_s: float
    max_rss_mb: float = 0.0
    # scenes that gave no labels: {"id", "reason", "detail"} each
    skipped: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class ShardFailure:
    """A shard whose generation raised: its scenes, the error and the traceback (text)."""

    index: int
    scenes: list[int]
    error: str
    traceback: str

    @classmethod
    def of(cls, config: DatagenConfig, index: int, exc: BaseException) -> ShardFailure:
        return cls(
            index=index,
            scenes=list(config.shard_scenes(index)),
            error=f"{type(exc).__name__}: {exc}",
            traceback="".join(traceback.format_exception(exc)),
        )


def failure_name(index: int) -> str:
    """File name of the failure record of shard ``index`` (beside its ``shard_name``)."""
    return shard_name(index).removesuffix(".npz") + ".failed.json"


def _camera_dict(camera: Camera) -> dict[str, Any]:
    k = camera.intrinsics
    return {
        "t_world_camera": np.asarray(camera.t_world_camera, dtype=np.float64).reshape(-1).tolist(),
        "intrinsics": [k.width, k.height, k.fx, k.fy, k.cx, k.cy],
        "near": camera.near,
        "far": camera.far,
    }


#: The contact samplers of :class:`DatagenConfig`.
CONTACT_SAMPLINGS = ("fps", "normal_weighted")


def _sample_contacts(
    points: torch.Tensor, normals: np.ndarray, k: int, kind: str, rng: np.random.Generator
) -> torch.Tensor:
    """Indices of ``k`` of an object's ``(M, 3)`` points to label (all of them, in index
    order, when ``M <= k``): FPS from a random start, or drawn without replacement with
    weights ``1 - |n_z| + 0.03`` (``normals`` ``(M, 3)``, unit)."""
    m = points.shape[0]
    if kind == "normal_weighted":
        if k >= m:
            return torch.arange(m)
        w = 1.0 - np.abs(np.asarray(normals, np.float64)[:, 2]) + 0.03
        return torch.from_numpy(np.sort(rng.choice(m, size=k, replace=False, p=w / w.sum())))
    start = int(rng.integers(m))
    return torch.arange(m) if k >= m else farthest_point_sampling(points, k, start=start)


def _object_points(cloud_points: np.ndarray, obs_points: np.ndarray, obs_bodies: np.ndarray) -> np.ndarray:
    """Body id under each preprocessed point: that of its nearest observed point."""
    _, idx = cKDTree(obs_points).query(cloud_points, k=1)
    return obs_bodies[idx]


def label_scene(
    world: World,
    config: DatagenConfig,
    scene_id: int,
    *,
    hand_urdf: Path | None = None,
) -> tuple[dict[str, Any], GraspRecords, int]:
    """Build scene ``scene_id`` in ``world`` and label its grasps.

    Returns ``(scene entry, records, number of executed trials)``; the entry (JSON-safe)
    rebuilds the observed cloud: restore the spec, render the cameras, add noise drawn
    from ``default_rng(noise_seed)``.
    """
    rng = np.random.default_rng([config.seed, scene_id])
    objects_root = Path(config.objects) if config.objects is not None else None
    object_set = resolve(config.objects, config.scene, "train")
    world.reset()
    scene = Scene(world, objects_root)
    scene.setup_table()
    count = int(min(config.max_objects, rng.poisson(config.mean_objects) + 1))
    spec = scene.generate(config.scene, object_set, count, rng, seed=scene_id)
    placement_of = {b: i for i, b in enumerate(scene.object_bodies())}
    gripper_spec = gripper_preset(config.gripper)
    hand = Hand(world, gripper_spec, urdf=hand_urdf)
    cameras = [random_view(rng, kind=config.camera)] if config.view == "single" else multi_view()
    noise_seed = int(rng.integers(2**63))
    obs = observe(world, cameras, noise_std=config.noise_std, rng=np.random.default_rng(noise_seed))
    entry = {
        "id": scene_id,
        "kind": config.scene,
        "view": config.view,
        "spec": spec.to_dict(),
        "cameras": [_camera_dict(c) for c in cameras],
        "noise_std": config.noise_std,
        "noise_seed": noise_seed,
        "renderer": "egl" if world.egl else "tiny",
        "render_revision": RENDER_REVISION,
        "std_ratio": config.std_ratio,
    }
    if config.table_normals:
        entry["table_normals"] = asdict(TableNormals())
    try:
        cloud = scene_cloud(obs.points, obs.point_camera_positions, entry)
    except OrbitGraspError as exc:
        log.warning("scene %d skipped: preprocessing failed: %s", scene_id, exc)
        entry["skipped"] = {"reason": "preprocess", "detail": f"{type(exc).__name__}: {exc}"}
        return entry, GraspRecords.empty(), 0
    bodies = _object_points(cloud.points, obs.points, obs.bodies)
    high = cloud.points[:, 2] > TABLE_HEIGHT + config.min_point_height
    gen = torch.Generator().manual_seed(int(rng.integers(2**63)))

    parts: list[GraspRecords] = []
    executed = 0
    state = world.save_state()
    for body in scene.object_bodies():
        rows = np.flatnonzero((bodies == body) & high)
        if rows.size < config.min_object_points:
            continue
        pts = torch.from_numpy(cloud.points[rows]).double()
        k = min(config.points_per_object, rows.size)
        chosen = _sample_contacts(pts, cloud.normals[rows], k, config.contact_sampling, rng)
        contacts = pts[chosen]
        normals = torch.from_numpy(cloud.normals[rows[chosen]]).double()
        normals = normals / normals.norm(dim=1, keepdim=True)
        approaches = orbit_directions(normals, config.orientations, generator=gen)  # (k, A, 3)
        label, reason, n_exec = label_grasps(
            world, hand, contacts, normals, approaches, target=body, static_bodies={scene.table}, state=state,
            gripper=gripper_spec,
        )
        executed += n_exec
        n = k * config.orientations
        parts.append(
            GraspRecords(
                scene=np.zeros(n, np.int32),
                object=np.full(n, placement_of[body], np.int16),
                point=contacts[:, None, :].expand(-1, config.orientations, -1).reshape(-1, 3).numpy(),
                normal=normals[:, None, :].expand(-1, config.orientations, -1).reshape(-1, 3).numpy(),
                approach=approaches.reshape(-1, 3).numpy(),
                label=label.reshape(-1),
                reason=reason.reshape(-1),
            )
        )
    world.remove_state(state)
    if not parts:
        entry["skipped"] = {
            "reason": "no_contacts",
            "detail": f"no object had {config.min_object_points} visible points above the table",
        }
    return entry, GraspRecords.concatenate(parts), executed


def label_grasps(
    world: World,
    hand: Hand,
    contacts: torch.Tensor,
    normals: torch.Tensor,
    approaches: torch.Tensor,
    *,
    target: int,
    static_bodies: set[int],
    state: int,
    table_height: float = TABLE_HEIGHT,
    gripper: GripperSpec | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Label orbit grasps on one object by executing them.

    Args:
        contacts, normals: ``(K, 3)`` float64 contact points and unit outward normals.
        approaches: ``(K, A, 3)`` unit approach directions on each contact's orbit.
        target: the body the contacts lie on; only lifting it is a success.
        state: a saved world state to return to after each executed trial.
        gripper: the geometry the grasps are decoded for (default: the hand's), which must
            be the simulated hand's.

    Returns:
        ``(label (K, A) uint8, reason (K, A) uint8 index into REASONS, executed trials)``.
    """
    k, a = approaches.shape[:2]
    spec = hand.spec if gripper is None else gripper
    rotations = hand_rotations(normals, approaches)  # (K, A, 3, 3)
    tcps = tcp_positions(contacts, normals, spec)[:, None, :].expand(-1, a, -1)
    tcps, valid = table_backoff(tcps, rotations, table_height, spec)
    reason = np.full((k, a), _REASON["table"], dtype=np.uint8)
    label = np.zeros((k, a), dtype=np.uint8)
    executed = 0
    for i, j in zip(*np.nonzero(valid.numpy())):
        t_grasp = pose(tcps[i, j].numpy(), rotations[i, j].numpy())
        result = execute_grasp(world, hand, t_grasp, static_bodies=static_bodies, remove_held=False)
        if result.outcome is GraspOutcome.COLLISION_PREGRASP:
            reason[i, j] = _REASON["collision_pregrasp"]  # nothing moved: no restore needed
            continue
        executed += 1
        if result.success:
            ok = result.body == target
            label[i, j] = 1 if ok else 0
            reason[i, j] = _REASON["success" if ok else "wrong_object"]
        else:
            reason[i, j] = _REASON[_OUTCOME_REASON[result.outcome]]
        world.restore_state(state)
    return label, reason, executed


def generate_shard(config: DatagenConfig, index: int) -> tuple[Shard, ShardStats]:
    """Label the scenes of shard ``index`` in a fresh world (EGL unless this process
    already has a live EGL world; the renderer is recorded per scene)."""
    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    entries, parts, executed = [], [], 0
    with World() as world:
        for local, scene_id in enumerate(config.shard_scenes(index)):
            hand_urdf = resolve_hand_urdf(config.hand, config.objects, gripper_preset(config.gripper))
            entry, records, n_exec = label_scene(world, config, scene_id, hand_urdf=hand_urdf)
            records.scene[:] = local
            entries.append(entry)
            parts.append(records)
            executed += n_exec
    # The cost of a shard travels inside it, so the manifest can be rebuilt from the files.
    entries[0]["_stats"] = {
        "executed": executed,
        "cpu_s": time.process_time() - c0,
        "wall_s": time.perf_counter() - t0,
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    shard = Shard(scenes=entries, records=GraspRecords.concatenate(parts))
    return shard, _stats_of(shard, index)


def _attempt(config: DatagenConfig, index: int) -> tuple[Shard, ShardStats] | ShardFailure:
    """:func:`generate_shard`, an exception returned as a :class:`ShardFailure` (so that a
    pool or a Ray job goes on with the other shards)."""
    try:
        return generate_shard(config, index)
    except Exception as exc:  # any error of one shard is recorded, not fatal
        return ShardFailure.of(config, index, exc)


def _skipped_scenes(shard: Shard) -> list[dict[str, Any]]:
    """The scenes of ``shard`` that gave no labels, with the recorded reason."""
    out = []
    labelled = set(np.unique(shard.records.scene).tolist())
    for local, entry in enumerate(shard.scenes):
        if "skipped" in entry:
            out.append({"id": entry["id"], **entry["skipped"]})
        elif local not in labelled:  # a shard written before skips were recorded
            out.append({"id": entry["id"], "reason": "no_labels", "detail": "no reason recorded"})
    return out


def _stats_of(shard: Shard, index: int) -> ShardStats:
    r = shard.records
    reasons = {name: int((r.reason == i).sum()) for i, name in enumerate(REASONS)}
    meta = shard.scenes[0].get("_stats", {}) if shard.scenes else {}
    return ShardStats(
        index=index,
        scenes=len(shard.scenes),
        labels=len(r),
        positives=int(r.label.sum()),
        executed=int(meta.get("executed", 0)),
        reasons=reasons,
        cpu_s=float(meta.get("cpu_s", 0.0)),
        wall_s=float(meta.get("wall_s", 0.0)),
        max_rss_mb=float(meta.get("max_rss_mb", 0.0)),
        skipped=_skipped_scenes(shard),
    )


def _finished(out: Path, index: int) -> Shard | None:
    path = out / shard_name(index)
    if not path.exists():
        return None
    try:
        return read_shard(path)
    except (OSError, ValueError) as exc:  # unreadable: regenerate it
        log.warning("regenerating %s: %s", path, exc)
        return None


def _write_json(path: Path, value: Any) -> None:
    """``value`` as indented JSON at ``path``, atomically (temporary file, fsync, rename)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        f.write(json.dumps(value, indent=2) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _recorded_failures(out: Path) -> dict[int, ShardFailure]:
    failures = {}
    for path in sorted(out.glob("shard-*.failed.json")):
        try:
            failure = ShardFailure(**json.loads(path.read_text()))
        except (OSError, ValueError, TypeError) as exc:
            log.warning("ignoring unreadable %s: %s", path, exc)
            continue
        failures[failure.index] = failure
    return failures


_Result = tuple[Shard, ShardStats] | ShardFailure


def _local_tasks(config: DatagenConfig, pending: list[int], workers: int) -> Iterator[_Result]:
    if workers <= 1:
        for i in pending:
            yield _attempt(config, i)
        return
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, maxtasksperchild=50) as pool:
        yield from pool.imap_unordered(_attempt_star, [(config, i) for i in pending])


def _attempt_star(args: tuple[DatagenConfig, int]) -> _Result:
    return _attempt(*args)


def _ray_tasks(config: DatagenConfig, pending: list[int], address: str) -> Iterator[_Result]:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the extra
        raise RuntimeError("--ray needs the 'ray' extra: pip install 'orbitgrasp[ray]'") from exc
    started = False
    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=1)(_attempt)
        refs = {task.remote(config, i): i for i in pending}
        while refs:
            (ref,), _ = ray.wait(list(refs), num_returns=1)
            index = refs.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as exc:  # the task's worker died
                result = ShardFailure.of(config, index, exc)
            yield result
    finally:
        if started:
            ray.shutdown()


def recorded_config(out: Path) -> dict[str, Any] | None:
    """The settings of the job that ``out`` holds (its ``config.json``), or ``None``."""
    path = Path(out) / "config.json"
    return json.loads(path.read_text()) if path.exists() else None


def run_datagen(
    config: DatagenConfig,
    out: Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    max_shards: int | None = None,
    retry_failed: bool = True,
) -> dict[str, Any]:
    """Generate every missing shard of ``config`` under ``out``; write and return the manifest.

    A shard that raises is recorded (``shard-KKKKK.failed.json``, the manifest's
    ``failed``) and the others go on; the caller sees the count in
    ``manifest["shards"]["failed"]``.

    Args:
        workers: local processes (default: all cores); ignored with ``ray_address``.
        ray_address: a Ray cluster address (``"auto"``, ``"ray://host:10001"``) or
            ``"local"`` for a local Ray instance; shards become Ray tasks.
        max_shards: stop after this many new shards (for time-boxed runs; rerun to go on).
        retry_failed: generate the shards that failed in an earlier run again (default);
            ``False`` leaves them recorded as failed.
    """
    out.mkdir(parents=True, exist_ok=True)
    previous = recorded_config(out)
    if previous is not None:
        # jobs recorded before these settings were Panda jobs with FPS contacts, normals as estimated
        previous = {"gripper": "panda", "contact_sampling": "fps", "table_normals": False, **previous}
    if previous is None:
        _write_json(out / "config.json", config.to_dict())
    elif previous != config.to_dict():
        raise ValueError(f"{out} holds a different job ({out / 'config.json'}); use another folder")

    stats: dict[int, ShardStats] = {}
    failures = _recorded_failures(out)
    pending = []
    for i in range(config.num_shards):
        shard = _finished(out, i)
        if shard is not None:
            stats[i] = _stats_of(shard, i)
            if failures.pop(i, None) is not None:  # generated after its failure was recorded
                (out / failure_name(i)).unlink(missing_ok=True)
        elif retry_failed or i not in failures:
            pending.append(i)
    if max_shards is not None:
        pending = pending[:max_shards]
    workers = workers or os.cpu_count() or 1
    tasks: Iterable[_Result]
    tasks = _ray_tasks(config, pending, ray_address) if ray_address else _local_tasks(config, pending, workers)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.num_shards, initial=len(stats), desc=f"datagen {config.scene}/{config.view}", unit="shard")
    try:
        for result in tasks:
            if isinstance(result, ShardFailure):
                log.error("shard %d (scenes %s) failed: %s", result.index, result.scenes, result.error)
                _write_json(out / failure_name(result.index), asdict(result))
                failures[result.index] = result
            else:
                shard, st = result
                write_shard(out / shard_name(st.index), shard)
                stats[st.index] = st
                if failures.pop(st.index, None) is not None:
                    (out / failure_name(st.index)).unlink(missing_ok=True)
            if bar is not None:
                labels = sum(s.labels for s in stats.values())
                pos = sum(s.positives for s in stats.values())
                bar.set_postfix(labels=labels, positive=f"{pos / max(1, labels):.3f}", failed=len(failures))
                bar.update(1)
    finally:
        # Also when interrupted (SIGINT, or SIGTERM through the CLI): closing the task
        # generator terminates the worker pool, and the manifest lists the finished shards.
        close = getattr(tasks, "close", None)
        if close is not None:
            close()
        if bar is not None:
            bar.close()
        manifest = _manifest(config, stats, failures)
        _write_json(out / "manifest.json", manifest)
    return manifest


def _manifest(config: DatagenConfig, stats: dict[int, ShardStats], failures: dict[int, ShardFailure]) -> dict[str, Any]:
    """The job's summary. ``scenes`` counts the scenes of finished shards, of which
    ``skipped_scenes`` gave no labels (listed with the reason under ``skipped``); ``failed``
    lists the shards that raised, with their tracebacks."""
    done = [stats[i] for i in sorted(stats)]
    labels = sum(s.labels for s in done)
    positives = sum(s.positives for s in done)
    cpu = sum(s.cpu_s for s in done)
    reasons: dict[str, int] = {name: 0 for name in REASONS}
    for s in done:
        for k, v in s.reasons.items():
            reasons[k] = reasons.get(k, 0) + v
    skipped = [scene for s in done for scene in s.skipped]
    skip_reasons: dict[str, int] = {}
    for scene in skipped:
        skip_reasons[scene["reason"]] = skip_reasons.get(scene["reason"], 0) + 1
    setting = f"{config.scene}/{config.view}"
    return {
        "config": config.to_dict(),
        "shards": {
            "done": len(done),
            "failed": len(failures),
            "total": config.num_shards,
            "files": [shard_name(s.index) for s in done],
        },
        "settings": {
            setting: {
                "scenes": sum(s.scenes for s in done),
                "skipped_scenes": len(skipped),
                "skip_reasons": skip_reasons,
                "labels": labels,
                "positives": positives,
                "positive_rate": positives / labels if labels else 0.0,
                "executed_trials": sum(s.executed for s in done),
                "reasons": reasons,
            }
        },
        "skipped": skipped,
        "failed": [{"file": failure_name(i), **asdict(failures[i])} for i in sorted(failures)],
        "cpu_hours": cpu / 3600.0,
        "labels_per_core_hour": labels / (cpu / 3600.0) if cpu > 0 else 0.0,
        "max_worker_rss_mb": max((s.max_rss_mb for s in done), default=0.0),
        "gripper": {"name": config.gripper, "max_opening": gripper_preset(config.gripper).max_opening,
                    "tcp_offset": gripper_preset(config.gripper).tcp_offset},
    }
