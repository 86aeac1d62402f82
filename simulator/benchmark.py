"""The clutter-removal benchmark (VGN protocol): rounds of 5 objects, GSR and DR per run.

One round: a fresh pile or packed scene of ``objects_per_round`` objects; then, until
the table is clear or ``max_consecutive_failures`` grasps in a row have failed (or the
planner finds nothing, or raises): observe (a new random camera per attempt, or the 3
fixed cameras), plan, execute the grasp the policy picks (:mod:`.policy`: the planner's
best by default), remove the held body and anything that left the workspace, wait for the
rest to settle. A policy may look again from a new camera before acting (``review`` rows).

Two perception protocols: ``orbitgrasp`` (the default: back-projected depth with 0.5 mm
point noise, the OrbitGrasp camera) and ``vgn`` (VGN / EdgeGrasp: 0.8 mm depth noise, the
depth fused into a TSDF of 180 voxels over 0.3 m, its surface cropped to x, y in
[0.02, 0.28] and z >= 0.055, their camera distribution, and up to 3 new views in a row
when nothing is found: ``review`` rows, which are not attempts; :mod:`.tsdf`).

Metrics, pooled per run: GSR = successful grasps / attempts; DR = objects removed by
grasps / objects placed; mean and sample standard deviation over runs.

**Paired by construction.** Each round draws from three generators of its own, seeded by
``(seed, split, run, round, stream)``: the scene, the cameras and the depth noise. The
same ``(seed, run, round)`` therefore gives every planner the same scene and the same first
camera, whatever happened in earlier rounds, and a round's result does not depend on
which process ran it or in what order (``workers``). ``split="train"`` (validation)
draws scenes from the ``<scene>/train`` objects with seeds disjoint from data
generation's ``(seed, i)``; ``"test"`` (the default) is for reported numbers only.

**Durable.** With an output folder, each finished round's rows are appended (flushed) to
``grasps.csv``, ``timing.csv`` and last ``rounds.csv``; rerunning with the same folder
resumes at the unfinished rounds (rows of a round cut off mid-way are dropped), and at
the end the files are rewritten in ``(run, round, attempt)`` order, so a resumed or
parallel benchmark gives the files of an unbroken serial one (timings, which vary, are in
``timing.csv`` only). A planner that raises on an attempt (a bug, an HTTP 5xx, a lost
connection) ends that round with ``planner_error``; the traceback goes to ``errors.log``
and the benchmark goes on.

The planner is anything satisfying :class:`~.plan_types.GraspPlanner`: the local model,
the HTTP service through the client, or the geometric baseline.
"""

from __future__ import annotations

import csv
import json
import logging
import multiprocessing as mp
import os
import queue as queue_module
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orbitgrasp.model.cpu import usable_cores
from orbitgrasp.model.detection import Grasps
from orbitgrasp.model.grasp import GRIPPERS, gripper_preset

from .bullet import RENDER_REVISION, World
from .camera import Observation, multi_view, observe, random_view
from .execution import ExecutionConfig, GraspOutcome, execute_grasp
from .hand import Hand, resolve_hand_urdf
from .objects import ObjectSet, resolve
from .plan_types import GraspPlanner
from .planners import make_planner
from .policy import GraspPolicy
from .scene import TABLE_HEIGHT, Scene
from .tsdf import observe_tsdf

__all__ = [
    "SPLITS",
    "AttemptRecord",
    "BenchmarkConfig",
    "RoundContext",
    "RoundRecord",
    "RoundResult",
    "RunResult",
    "Summary",
    "TimingRecord",
    "round_rng",
    "run_benchmark",
    "run_round",
    "summarize",
]

log = logging.getLogger(__name__)

#: Object splits: ``test`` for reported numbers, ``train`` for tuning (validation scenes).
SPLITS = ("test", "train")
#: Perception protocols: OrbitGrasp's back-projected depth, or VGN / EdgeGrasp's TSDF.
PROTOCOLS = ("orbitgrasp", "vgn")
#: Seed words that keep the splits' streams apart (data generation seeds ``[seed, i]``).
_SPLIT_WORD = {"test": 0x7E57, "train": 0x7A11}
#: One generator per kind of randomness in a round.
_STREAMS = {"scene": 0, "camera": 1, "noise": 2}


@dataclass(frozen=True)
class BenchmarkConfig:
    """Settings of a benchmark (defaults: the protocol of the brief, section 3)."""

    scene: str = "pile"
    view: str = "single"
    rounds: int = 100
    runs: int = 1
    seed: int = 0
    split: str = "test"  # "test": reported numbers; "train": validation scenes for tuning
    objects: str | None = None  # root of a VGN-layout folder; None: the built-in set
    hand: str | None = None  # a hand URDF; None: <objects>/panda/hand.urdf if present (Panda), else built in
    gripper: str = "panda"  # a GRIPPERS preset: the simulated hand and the planner's geometry
    objects_per_round: int = 5
    max_consecutive_failures: int = 2
    max_attempts_per_round: int = 20
    noise_std: float = 0.0005
    camera: str = "orbitgrasp"  # "orbitgrasp" or "edgegrasp" single-view distribution
    # perception: "orbitgrasp" (back-projected depth with point noise) or "vgn" (depth noise,
    # TSDF fusion, the VGN crop, and up to `reviews` new views when nothing is found)
    protocol: str = "orbitgrasp"
    reviews: int | None = None  # None: 3 with the vgn protocol, else 0
    # which grasp is executed and when the robot looks again first (simulator.policy):
    # "best" (the planner's first grasp) or "reference" (the OrbitGrasp paper's policy)
    policy: str = "best"
    gui: bool = False  # show the PyBullet GUI (one run at a time)
    save_images: bool = False  # draw each attempt into <out>/images (figures.save_attempt_image)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        if self.scene not in ("pile", "packed"):
            raise ValueError(f"scene must be 'pile' or 'packed', got {self.scene!r}")
        if self.view not in ("single", "multi"):
            raise ValueError(f"view must be 'single' or 'multi', got {self.view!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {self.protocol!r}")
        if self.reviews is not None and self.reviews < 0:
            raise ValueError(f"reviews must be >= 0, got {self.reviews}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be 'test' or 'train', got {self.split!r}")
        if self.rounds < 1 or self.runs < 1:
            raise ValueError("rounds and runs must be >= 1")
        if self.gripper not in GRIPPERS:
            raise ValueError(f"gripper must be one of {', '.join(sorted(GRIPPERS))}, got {self.gripper!r}")
        GraspPolicy(self.policy)  # refuses unknown names

    @property
    def max_reviews(self) -> int:
        """New views a planner gets, in a row, when it finds nothing (they are not attempts)."""
        if self.reviews is not None:
            return self.reviews
        return 3 if self.protocol == "vgn" else 0

    def to_dict(self) -> dict:
        return asdict(self)


def round_rng(config: BenchmarkConfig, run: int, rnd: int, stream: str) -> np.random.Generator:
    """The generator of one kind of randomness (``scene``, ``camera``, ``noise``) of one round."""
    return np.random.default_rng([config.seed, _SPLIT_WORD[config.split], run, rnd, _STREAMS[stream]])


@dataclass
class AttemptRecord:
    """One executed (or impossible) grasp attempt: a row of ``grasps.csv``."""

    run: int
    round: int
    attempt: int  # the row's index within its round
    outcome: str  # GraspOutcome value, "no_grasp" (nothing found), "review" (nothing found, a new view), "planner_error"
    quality: float
    approach_angle_deg: float  # from straight down
    x: float
    y: float
    z: float
    width: float
    object: str
    candidates: int
    points: int


@dataclass
class RoundRecord:
    """One round: a row of ``rounds.csv``."""

    run: int
    round: int
    placed: int
    removed: int
    attempts: int
    successes: int
    end: str  # "cleared", "failures", "no_grasp", "max_attempts", "planner_error"


@dataclass
class TimingRecord:
    """Seconds of one attempt (``attempt >= 0``) or of a whole round (``attempt = -1``):
    a row of ``timing.csv`` (kept apart because timings differ between identical runs)."""

    run: int
    round: int
    attempt: int
    seconds: float
    observe_s: float = 0.0
    plan_s: float = 0.0
    execute_s: float = 0.0


@dataclass
class RoundResult:
    """Everything one round produced."""

    record: RoundRecord
    attempts: list[AttemptRecord]
    timing: list[TimingRecord]
    error: str | None = None  # the planner's traceback, when it raised


@dataclass
class RunResult:
    run: int
    rounds: list[RoundRecord]
    attempts: list[AttemptRecord]

    @property
    def gsr(self) -> float:
        n = sum(r.attempts for r in self.rounds)
        return sum(r.successes for r in self.rounds) / n if n else 0.0

    @property
    def dr(self) -> float:
        n = sum(r.placed for r in self.rounds)
        return sum(r.removed for r in self.rounds) / n if n else 0.0


@dataclass
class Summary:
    """``summary.json``: GSR and DR (fractions in [0, 1]) per run, mean and sample std over runs."""

    gsr: dict
    dr: dict
    attempts: int
    rounds: int
    seconds_per_attempt: float
    seconds_per_round: float
    failure_reasons: dict[str, int]
    config: dict
    planner: str

    def to_dict(self) -> dict:
        return asdict(self)


def _stat(values: list[float]) -> dict:
    arr = np.asarray(values, dtype=np.float64)
    std = float(arr.std(ddof=1)) if arr.size > 1 else 0.0
    return {"mean": float(arr.mean()), "std": std, "runs": [float(v) for v in arr]}


def summarize(
    results: list[RunResult], config: BenchmarkConfig, planner: str, timing: Sequence[TimingRecord] = ()
) -> Summary:
    """Pool per run, then mean +- sample std over runs (0 for one run); seconds from ``timing``."""
    attempts = [a for r in results for a in r.attempts if a.outcome not in _NOT_ATTEMPTS]
    rounds = [rd for r in results for rd in r.rounds]
    reasons: dict[str, int] = {}
    for a in (a for r in results for a in r.attempts):
        reasons[a.outcome] = reasons.get(a.outcome, 0) + 1
    total_s = sum(t.seconds for t in timing if t.attempt < 0)
    return Summary(
        gsr=_stat([r.gsr for r in results]),
        dr=_stat([r.dr for r in results]),
        attempts=len(attempts),
        rounds=len(rounds),
        seconds_per_attempt=total_s / max(1, len(attempts)),
        seconds_per_round=total_s / max(1, len(rounds)),
        failure_reasons=dict(sorted(reasons.items())),
        config=config.to_dict(),
        planner=planner,
    )


#: Rows of grasps.csv that are not grasp attempts.
_NOT_ATTEMPTS = ("no_grasp", "review", "planner_error")


def _approach_angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(-rotation[2, 2], -1.0, 1.0))))


class RoundContext:
    """What the rounds of one process share: the world, the object set of the split, the hand."""

    def __init__(self, config: BenchmarkConfig, world: World) -> None:
        self.config = config
        self.world = world
        self.object_set: ObjectSet = resolve(config.objects, config.scene, config.split)
        self.spec = gripper_preset(config.gripper)
        self.hand_urdf = resolve_hand_urdf(config.hand, config.objects, self.spec)
        self.objects_root = Path(config.objects) if config.objects is not None else None


def run_round(
    bench: RoundContext, planner: GraspPlanner, run: int, rnd: int, *, image_dir: Path | None = None
) -> RoundResult:
    """One round, from its own generators (:func:`round_rng`), in ``bench.world``.

    With ``image_dir``, each attempt is drawn there (:func:`~.figures.save_attempt_image`);
    drawing draws no random numbers and its time is left out of the round's seconds.
    """
    config, world = bench.config, bench.world
    scene_rng, camera_rng, noise_rng = (round_rng(config, run, rnd, s) for s in _STREAMS)
    attempts: list[AttemptRecord] = []
    timing: list[TimingRecord] = []
    drawing_s = 0.0
    error: str | None = None

    def draw(attempt: int, obs: Observation, grasps: Grasps | None, outcome: str) -> None:
        nonlocal drawing_s
        if image_dir is None:
            return
        from .figures import save_attempt_image

        t = time.perf_counter()
        view = obs.camera_positions[0] if len(obs.camera_positions) else None
        save_attempt_image(image_dir, rnd, attempt, obs.points, grasps, outcome, camera=view,
                           title=f"{config.scene}/{config.view}, run {run}, ")
        drawing_s += time.perf_counter() - t

    def view_row(kind: str, obs: Observation, grasps: Grasps | None, seconds: tuple[float, ...]) -> None:
        """Log a view that is not an attempt (``review`` or ``no_grasp``): the best quality
        and the count of its grasps, its timing (total, observe, plan) and its picture."""
        nonlocal rows
        quality = float(np.max(grasps.qualities)) if grasps is not None else 0.0
        attempts.append(AttemptRecord(run, rnd, rows, kind, quality, 0.0, 0.0, 0.0, 0.0, 0.0, "",
                                      0 if grasps is None else len(grasps), len(obs.points)))
        timing.append(TimingRecord(run, rnd, rows, *seconds))
        draw(rows, obs, grasps, kind)
        rows += 1

    t_round = time.perf_counter()
    world.reset()
    scene = Scene(world, bench.objects_root)
    scene.setup_table()
    scene.generate(config.scene, bench.object_set, config.objects_per_round, scene_rng)
    hand = Hand(world, bench.spec, urdf=bench.hand_urdf)
    static = {scene.table}
    placed = len(scene.object_bodies())
    removed = successes = n_attempts = failures_in_row = reviews = asked = rows = 0
    policy = GraspPolicy(config.policy)
    # the most confident grasps of the views the policy looked past in this attempt: the
    # scene has not moved since, so they are still valid grasps
    held: tuple[Grasps, Observation] | None = None
    end = "cleared"
    perceive = observe_tsdf if config.protocol == "vgn" else observe
    while scene.object_bodies():
        if failures_in_row >= config.max_consecutive_failures:
            end = "failures"
            break
        if n_attempts >= config.max_attempts_per_round:
            end = "max_attempts"
            break
        t0 = time.perf_counter()
        cameras = [random_view(camera_rng, kind=config.camera)] if config.view == "single" else multi_view()
        obs = perceive(world, cameras, noise_std=config.noise_std, rng=noise_rng)
        cam = obs.camera_positions[0] if len(cameras) == 1 else obs.camera_positions[obs.view_index]
        t1 = time.perf_counter()
        try:
            result = planner.plan(obs.points, cam, table_height=TABLE_HEIGHT) if len(obs.points) else None
        except Exception:  # a bug, an HTTP 5xx, a lost connection: an error, never "nothing to plan"
            error = traceback.format_exc()
            attempts.append(AttemptRecord(run, rnd, rows, "planner_error", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                          "", 0, len(obs.points)))
            timing.append(TimingRecord(run, rnd, rows, time.perf_counter() - t0, t1 - t0,
                                       time.perf_counter() - t1))
            end = "planner_error"
            break
        t2 = time.perf_counter()
        grasps = result.grasps if result is not None else None
        fell_back = (grasps is None or len(grasps) == 0) and held is not None
        if fell_back:  # a view the policy asked for found nothing: act on the earlier views
            view_row("review", obs, None, (t2 - t0, t1 - t0, t2 - t1))
            grasps, obs = held
            t0 = t1 = t2 = time.perf_counter()  # seen and planned in the earlier rows
        if grasps is None or len(grasps) == 0:
            again = reviews < config.max_reviews
            view_row("review" if again else "no_grasp", obs, None, (t2 - t0, t1 - t0, t2 - t1))
            if again:  # a new view, which is not an attempt
                reviews += 1
                continue
            end = "no_grasp"
            break
        reviews = 0
        if not fell_back and policy.wants_another_view(grasps, config.scene, asked):  # a view, not an attempt
            if held is None or np.max(grasps.qualities) > np.max(held[0].qualities):
                held = (grasps, obs)
            view_row("review", obs, grasps, (t2 - t0, t1 - t0, t2 - t1))
            asked += 1
            continue
        if held is not None and np.max(held[0].qualities) > np.max(grasps.qualities):
            grasps, obs = held  # an earlier view was more confident
        held, asked = None, 0
        best = grasps.take(np.array([policy.choose(grasps, config.scene)]))
        names = dict(scene.body_names)
        outcome = execute_grasp(
            world, hand, best.poses[0], static_bodies=static, remove=scene.remove_object, config=config.execution
        )
        name = names.get(outcome.body, "") if outcome.body is not None else ""
        scene.settle()
        t3 = time.perf_counter()
        if outcome.success:
            successes += 1
            removed += 1
            failures_in_row = 0
        else:
            failures_in_row += 1
        attempts.append(
            AttemptRecord(
                run, rnd, rows, outcome.outcome.value, float(best.qualities[0]),
                _approach_angle_deg(best.rotations[0]), *map(float, best.positions[0]),
                float(best.widths[0]), name, len(grasps), len(obs.points),
            )
        )
        timing.append(TimingRecord(run, rnd, rows, t3 - t0, t1 - t0, t2 - t1, t3 - t2))
        draw(rows, obs, grasps, outcome.outcome.value)
        rows += 1
        n_attempts += 1
    seconds = time.perf_counter() - t_round - drawing_s
    record = RoundRecord(run, rnd, placed, removed, n_attempts, successes, end)
    timing.append(TimingRecord(run, rnd, -1, seconds))
    return RoundResult(record, attempts, timing, error)


# --------------------------------------------------------------------------- files

#: The result files, their rows, in the order a finished round is appended (rounds.csv
#: last: a round is finished when its rounds.csv row is there).
_FILES: tuple[tuple[str, type], ...] = (
    ("grasps.csv", AttemptRecord),
    ("timing.csv", TimingRecord),
    ("rounds.csv", RoundRecord),
)


def _parse(row_type: type, row: dict[str, str]) -> Any:
    kinds = {f.name: f.type for f in fields(row_type)}
    values: dict[str, Any] = {}
    for name, kind in kinds.items():
        text = row[name]
        values[name] = int(text) if kind == "int" else float(text) if kind == "float" else text
    return row_type(**values)


def _read_rows(path: Path, row_type: type) -> list[Any]:
    if not path.exists() or path.stat().st_size == 0:
        return []
    with path.open(newline="") as f:
        rows = []
        for row in csv.DictReader(f):
            try:
                rows.append(_parse(row_type, row))
            except (KeyError, TypeError, ValueError):  # a line cut off by a kill
                continue
        return rows


def _sort_key(row: Any) -> tuple[int, int, int]:
    return (row.run, row.round, getattr(row, "attempt", 0))


def _write_rows(path: Path, row_type: type, rows: list[Any]) -> None:
    """Replace ``path`` with ``rows`` (header included), atomically."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[x.name for x in fields(row_type)])
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class _Store:
    """The output folder: finished rounds read back, new ones appended, the end sorted."""

    def __init__(self, out: Path | None) -> None:
        self.out = out
        self.rows: dict[str, list[Any]] = {name: [] for name, _ in _FILES}
        if out is None:
            return
        out.mkdir(parents=True, exist_ok=True)
        done = {(r.run, r.round) for r in _read_rows(out / "rounds.csv", RoundRecord)}
        for name, row_type in _FILES:  # keep only the rows of finished rounds
            kept = [r for r in _read_rows(out / name, row_type) if (r.run, r.round) in done]
            self.rows[name] = kept
            _write_rows(out / name, row_type, kept)

    def done(self) -> set[tuple[int, int]]:
        return {(r.run, r.round) for r in self.rows["rounds.csv"]}

    def add(self, result: RoundResult) -> None:
        parts = {"grasps.csv": result.attempts, "timing.csv": result.timing, "rounds.csv": [result.record]}
        for name, row_type in _FILES:
            self.rows[name].extend(parts[name])
            if self.out is not None and parts[name]:
                with (self.out / name).open("a", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=[x.name for x in fields(row_type)])
                    for r in parts[name]:
                        w.writerow(asdict(r))
                    f.flush()
        if result.error is not None:
            log.error("planner error in run %d, round %d:\n%s", result.record.run, result.record.round, result.error)
            if self.out is not None:
                with (self.out / "errors.log").open("a") as f:
                    f.write(f"--- run {result.record.run}, round {result.record.round}\n{result.error}\n")

    def finish(self, keep: set[tuple[int, int]]) -> None:
        """Sort every file by (run, round, attempt), keeping the rounds of this config."""
        for name, row_type in _FILES:
            rows = sorted((r for r in self.rows[name] if (r.run, r.round) in keep), key=_sort_key)
            self.rows[name] = rows
            if self.out is not None:
                _write_rows(self.out / name, row_type, rows)


# --------------------------------------------------------------------------- running


def _rounds_in_process(
    config: BenchmarkConfig,
    planner: GraspPlanner,
    units: Sequence[tuple[int, int]],
    emit: Callable[[RoundResult], None],
    image_dir: Callable[[int], Path | None],
) -> None:
    with World(gui=config.gui) as world:
        bench = RoundContext(config, world)
        for run, rnd in units:
            emit(run_round(bench, planner, run, rnd, image_dir=image_dir(run)))


def _image_dir(images: Path | None, config: BenchmarkConfig, run: int) -> Path | None:
    """Where run ``run``'s attempt images go (``None``: no images)."""
    return None if images is None else images / (f"run{run:02d}" if config.runs > 1 else "")


def _worker(args: tuple[BenchmarkConfig, str, dict[str, Any], list[tuple[int, int]], Any, Path | None]) -> int:
    config, planner_spec, planner_options, units, results, images = args
    import torch

    from orbitgrasp.model.network import configure_cpu_allocator

    torch.set_num_threads(1)
    configure_cpu_allocator()  # the network's edge tensors stay on the heap (same results, 4-10 % faster)
    planner = make_planner(planner_spec, gripper=gripper_preset(config.gripper), **planner_options)

    _rounds_in_process(config, planner, units, results.put, lambda run: _image_dir(images, config, run))
    return len(units)


def _progress(total: int, done: int, desc: str) -> Iterator[Callable[[RoundRecord], None]]:
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, desc=desc, unit="round", dynamic_ncols=True)
    state = {"att": 0, "ok": 0, "placed": 0, "removed": 0}

    def update(r: RoundRecord) -> None:
        state["att"] += r.attempts
        state["ok"] += r.successes
        state["placed"] += r.placed
        state["removed"] += r.removed
        bar.set_postfix(gsr=f"{state['ok'] / max(1, state['att']):.3f}", dr=f"{state['removed'] / max(1, state['placed']):.3f}")
        bar.update(1)

    try:
        yield update
    finally:
        bar.close()


def _check_resumable(out: Path, record: dict[str, Any]) -> None:
    """Refuse to mix results of different settings in one folder (rounds and runs may grow)."""
    path = out / "config.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    if old.get("render_revision", 1) != record["render_revision"]:
        raise ValueError(f"{out} holds a benchmark rendered with render revision {old.get('render_revision', 1)} "
                         f"(this simulator: {record['render_revision']}; see orbitgrasp.simulator.bullet); "
                         "use another --out")
    mine = {**record, "benchmark": {k: v for k, v in record["benchmark"].items() if k not in ("rounds", "runs")}}
    earlier = {"policy": "best", **old.get("benchmark", {})}  # folders from before the policy setting
    theirs = {**old, "benchmark": {k: v for k, v in earlier.items() if k not in ("rounds", "runs")}}
    if _jsonable(mine) != _jsonable(theirs):
        raise ValueError(f"{out} holds a benchmark with other settings (config.json); use another --out")


def default_workers() -> int:
    """All the cores this process may use."""
    return usable_cores()


def run_benchmark(
    config: BenchmarkConfig,
    planner: str,
    *,
    out: Path | None = None,
    workers: int = 1,
    progress: bool = True,
    planner_options: Mapping[str, Any] | None = None,
) -> Summary:
    """Run ``config.runs`` x ``config.rounds`` rounds with the planner named by ``planner``
    (see :func:`~.planners.make_planner`; ``planner_options`` are its keyword arguments,
    e.g. ``{"config": DetectionConfig(...), "num_centers": 10}`` for a model planner), and
    return the summary. Under ``out``: ``config.json``, ``rounds.csv``, ``grasps.csv``,
    ``timing.csv``, ``summary.json`` (and ``errors.log`` when the planner raised); an
    existing ``out`` of the same settings is resumed.

    The planner gets the geometry of ``config.gripper`` (the hand it is executed with).
    ``workers > 1`` spreads the rounds over processes (one planner and one world each);
    results do not depend on it. With ``config.save_images``, each attempt is drawn into
    ``out/images/`` (with several runs, ``out/images/run{k:02d}/``) as
    ``round{r:04d}_attempt{a:02d}.png``.
    """
    if config.save_images and out is None:
        raise ValueError("save_images needs an output folder (out)")
    options = dict(planner_options or {})
    record = {"benchmark": config.to_dict(), "planner": planner, "planner_options": _jsonable(options),
              "render_revision": RENDER_REVISION}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        _check_resumable(out, record)
        (out / "config.json").write_text(json.dumps(record, indent=2) + "\n")
    store = _Store(out)
    wanted = [(run, rnd) for run in range(config.runs) for rnd in range(config.rounds)]
    done = store.done()
    units = [u for u in wanted if u not in done]
    images = out / "images" if config.save_images and out is not None else None

    def image_dir(run: int) -> Path | None:
        return _image_dir(images, config, run)

    gen = _progress(len(wanted), len(wanted) - len(units), f"{config.scene}/{config.view}") if progress else None
    update = next(gen) if gen is not None else (lambda r: None)

    def emit(result: RoundResult) -> None:
        store.add(result)
        update(result.record)

    try:
        workers = max(1, min(workers, len(units)))
        if units and (workers == 1 or config.gui):
            p = make_planner(planner, gripper=gripper_preset(config.gripper), **options)
            _rounds_in_process(config, p, units, emit, image_dir)
        elif units:
            _run_parallel(config, planner, options, units, workers, emit, images)
    finally:
        if gen is not None:
            gen.close()
    store.finish(set(wanted))
    results = [
        RunResult(run, [r for r in store.rows["rounds.csv"] if r.run == run],
                  [a for a in store.rows["grasps.csv"] if a.run == run])
        for run in range(config.runs)
    ]
    summary = summarize(results, config, planner, store.rows["timing.csv"])
    if out is not None:
        (out / "summary.json").write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    return summary


def _run_parallel(
    config: BenchmarkConfig,
    planner: str,
    options: dict[str, Any],
    units: list[tuple[int, int]],
    workers: int,
    emit: Callable[[RoundResult], None],
    images: Path | None,
) -> None:
    """The rounds dealt round-robin to ``workers`` spawned processes; results streamed back."""
    ctx = mp.get_context("spawn")
    shares = [units[i::workers] for i in range(workers)]
    with ctx.Manager() as manager:
        results = manager.Queue()
        with ctx.Pool(workers) as pool:
            pending = pool.map_async(_worker, [(config, planner, options, share, results, images) for share in shares])
            received = 0
            while received < len(units):
                try:
                    emit(results.get(timeout=0.5))
                    received += 1
                except queue_module.Empty:
                    if pending.ready():
                        pending.get()  # re-raises a worker's exception
                        break
            while True:
                try:
                    emit(results.get_nowait())
                except queue_module.Empty:
                    break


def _jsonable(value: Any) -> Any:
    """Dataclasses as dicts, tuples as lists, anything else unknown as its ``str``."""
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def failure_breakdown(summary: Summary) -> dict[str, int]:
    """Counts of attempts per outcome except success."""
    return {k: v for k, v in summary.failure_reasons.items() if k != GraspOutcome.SUCCESS.value}
