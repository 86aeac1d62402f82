"""The clutter-removal benchmark (VGN protocol): rounds of 5 objects, GSR and DR per run.

One round: a fresh pile or packed scene of ``objects_per_round`` objects; then, until
the table is clear or ``max_consecutive_failures`` grasps in a row have failed (or the
planner finds nothing): observe (a new random camera per attempt, or the 3 fixed
cameras), plan, execute the best grasp, remove the held body and anything that left
the workspace, wait for the rest to settle.

Metrics, pooled per run: GSR = successful grasps / attempts; DR = objects removed by
grasps / objects placed. A run's randomness comes from one generator seeded with
``(seed, run)``, so the same seed and planner give the same result, and runs are
independent of each other (they may run in parallel processes).

The planner is anything satisfying :class:`~.planners.GraspPlanner`: the local model,
the HTTP service through the client, or the geometric baseline.
"""

from __future__ import annotations

import csv
import json
import logging
import multiprocessing as mp
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orbitgrasp.model.detection import Grasps
from orbitgrasp.model.grasp import GRIPPERS, gripper_preset

from .bullet import World
from .camera import Observation, multi_view, observe, random_view
from .execution import ExecutionConfig, GraspOutcome, execute_grasp
from .hand import Hand, resolve_hand_urdf
from .objects import ObjectSet, resolve
from .plan_types import GraspPlanner
from .planners import make_planner
from .scene import TABLE_HEIGHT, Scene

__all__ = [
    "AttemptRecord",
    "BenchmarkConfig",
    "RoundRecord",
    "RunResult",
    "Summary",
    "run_benchmark",
    "run_one",
    "summarize",
]

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class BenchmarkConfig:
    """Settings of a benchmark (defaults: the protocol of the brief, section 3)."""

    scene: str = "pile"
    view: str = "single"
    rounds: int = 100
    runs: int = 1
    seed: int = 0
    objects: str | None = None  # root of a VGN-layout folder; None: the built-in set
    hand: str | None = None  # a hand URDF; None: <objects>/panda/hand.urdf if present (Panda), else built in
    gripper: str = "panda"  # a GRIPPERS preset: the simulated hand and the planner's geometry
    objects_per_round: int = 5
    max_consecutive_failures: int = 2
    max_attempts_per_round: int = 20
    noise_std: float = 0.0005
    camera: str = "orbitgrasp"  # "orbitgrasp" or "edgegrasp" single-view distribution
    gui: bool = False  # show the PyBullet GUI (one run at a time)
    save_images: bool = False  # draw each attempt into <out>/images (figures.save_attempt_image)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        if self.scene not in ("pile", "packed"):
            raise ValueError(f"scene must be 'pile' or 'packed', got {self.scene!r}")
        if self.view not in ("single", "multi"):
            raise ValueError(f"view must be 'single' or 'multi', got {self.view!r}")
        if self.rounds < 1 or self.runs < 1:
            raise ValueError("rounds and runs must be >= 1")
        if self.gripper not in GRIPPERS:
            raise ValueError(f"gripper must be one of {', '.join(sorted(GRIPPERS))}, got {self.gripper!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class AttemptRecord:
    """One executed (or impossible) grasp attempt: a row of ``grasps.csv``."""

    run: int
    round: int
    attempt: int
    outcome: str  # GraspOutcome value, or "no_grasp" when the planner found none
    quality: float
    approach_angle_deg: float  # from straight down
    x: float
    y: float
    z: float
    width: float
    object: str
    candidates: int
    points: int
    observe_s: float
    plan_s: float
    execute_s: float


@dataclass
class RoundRecord:
    """One round: a row of ``rounds.csv``."""

    run: int
    round: int
    placed: int
    removed: int
    attempts: int
    successes: int
    end: str  # "cleared", "failures", "no_grasp", "max_attempts"
    seconds: float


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
    """``summary.json``: GSR and DR (fractions in [0, 1]) per run, mean and std over runs."""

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
    return {"mean": float(arr.mean()), "std": float(arr.std()), "runs": [float(v) for v in arr]}


def summarize(results: list[RunResult], config: BenchmarkConfig, planner: str) -> Summary:
    """Pool per run, then mean +- (population) std over runs."""
    attempts = [a for r in results for a in r.attempts if a.outcome != "no_grasp"]
    rounds = [rd for r in results for rd in r.rounds]
    reasons: dict[str, int] = {}
    for a in (a for r in results for a in r.attempts):
        reasons[a.outcome] = reasons.get(a.outcome, 0) + 1
    total_s = sum(rd.seconds for rd in rounds)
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


def _approach_angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(-rotation[2, 2], -1.0, 1.0))))


def run_one(
    config: BenchmarkConfig,
    planner: GraspPlanner,
    run: int,
    *,
    on_round: Callable[[RoundRecord], None] | None = None,
    image_dir: Path | None = None,
) -> RunResult:
    """All rounds of one run, in one PyBullet world.

    With ``image_dir``, each attempt is drawn there (:func:`~.figures.save_attempt_image`);
    drawing draws no random numbers and its time is left out of the round's seconds.
    """
    rng = np.random.default_rng([config.seed, run])
    object_set: ObjectSet = resolve(config.objects, config.scene, "test")
    spec = gripper_preset(config.gripper)
    hand_urdf = resolve_hand_urdf(config.hand, config.objects, spec)
    objects_root = Path(config.objects) if config.objects is not None else None
    rounds: list[RoundRecord] = []
    attempts: list[AttemptRecord] = []
    drawing_s = 0.0  # seconds spent drawing images in the current round

    def draw(rnd: int, attempt: int, obs: Observation, grasps: Grasps | None, outcome: str) -> None:
        nonlocal drawing_s
        if image_dir is None:
            return
        from .figures import save_attempt_image

        t = time.perf_counter()
        view = obs.camera_positions[0] if len(obs.camera_positions) else None
        save_attempt_image(image_dir, rnd, attempt, obs.points, grasps, outcome, camera=view,
                           title=f"{config.scene}/{config.view}, run {run}, ")
        drawing_s += time.perf_counter() - t

    with World(gui=config.gui) as world:
        for rnd in range(config.rounds):
            t_round = time.perf_counter()
            drawing_s = 0.0
            world.reset()
            scene = Scene(world, objects_root)
            scene.setup_table()
            scene.generate(config.scene, object_set, config.objects_per_round, rng)
            hand = Hand(world, spec, urdf=hand_urdf)
            static = {scene.table}
            placed = len(scene.object_bodies())
            removed = successes = n_attempts = failures_in_row = 0
            end = "cleared"
            while scene.object_bodies():
                if failures_in_row >= config.max_consecutive_failures:
                    end = "failures"
                    break
                if n_attempts >= config.max_attempts_per_round:
                    end = "max_attempts"
                    break
                t0 = time.perf_counter()
                cameras = [random_view(rng, kind=config.camera)] if config.view == "single" else multi_view()
                obs = observe(world, cameras, noise_std=config.noise_std, rng=rng)
                cam = obs.camera_positions[0] if len(cameras) == 1 else obs.camera_positions[obs.view_index]
                t1 = time.perf_counter()
                result = planner.plan(obs.points, cam, table_height=TABLE_HEIGHT) if len(obs.points) else None
                t2 = time.perf_counter()
                grasps = result.grasps if result is not None else None
                if grasps is None or len(grasps) == 0:
                    attempts.append(
                        AttemptRecord(run, rnd, n_attempts, "no_grasp", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "", 0,
                                      len(obs.points), t1 - t0, t2 - t1, 0.0)
                    )
                    draw(rnd, n_attempts, obs, None, "no_grasp")
                    end = "no_grasp"
                    break
                best = grasps.take(np.array([0]))
                t_grasp = best.poses[0]
                names = dict(scene.body_names)
                outcome = execute_grasp(
                    world, hand, t_grasp, static_bodies=static, remove=scene.remove_object, config=config.execution
                )
                name = names.get(outcome.body, "") if outcome.body is not None else ""
                scene.settle()
                t3 = time.perf_counter()
                n_attempts += 1
                if outcome.success:
                    successes += 1
                    removed += 1
                    failures_in_row = 0
                else:
                    failures_in_row += 1
                attempts.append(
                    AttemptRecord(
                        run, rnd, n_attempts - 1, outcome.outcome.value, float(best.qualities[0]),
                        _approach_angle_deg(best.rotations[0]), *map(float, best.positions[0]),
                        float(best.widths[0]), name, len(grasps), len(obs.points), t1 - t0, t2 - t1, t3 - t2,
                    )
                )
                draw(rnd, n_attempts - 1, obs, grasps, outcome.outcome.value)
            else:
                end = "cleared"
            seconds = time.perf_counter() - t_round - drawing_s
            record = RoundRecord(run, rnd, placed, removed, n_attempts, successes, end, seconds)
            rounds.append(record)
            if on_round is not None:
                on_round(record)
    return RunResult(run, rounds, attempts)


def _worker(
    args: tuple[BenchmarkConfig, str, dict[str, Any], int, mp.Queue[RoundRecord], Path | None],
) -> RunResult:
    config, planner_spec, planner_options, run, queue, image_dir = args
    import torch

    torch.set_num_threads(1)
    planner = make_planner(planner_spec, gripper=gripper_preset(config.gripper), **planner_options)
    return run_one(config, planner, run, on_round=queue.put, image_dir=image_dir)


def _write_csv(path: Path, rows: list) -> None:
    if not rows:
        path.write_text("")
        return
    names = list(asdict(rows[0]).keys())
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))


def _progress(total: int, desc: str) -> Iterator[Callable[[RoundRecord], None]]:
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="round", dynamic_ncols=True)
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


def run_benchmark(
    config: BenchmarkConfig,
    planner: str,
    *,
    out: Path | None = None,
    workers: int = 1,
    progress: bool = True,
    planner_options: Mapping[str, Any] | None = None,
) -> Summary:
    """Run ``config.runs`` runs with the planner named by ``planner`` (see
    :func:`~.planners.make_planner`; ``planner_options`` are its keyword arguments, e.g.
    ``{"config": DetectionConfig(...), "num_centers": 10}`` for a model planner), write ``summary.json``, ``rounds.csv`` and
    ``grasps.csv`` (and ``config.json``) under ``out``, and return the summary.

    The planner gets the geometry of ``config.gripper`` (the hand it is executed with).
    ``workers > 1`` runs runs in parallel processes (one planner each). With
    ``config.save_images``, each attempt is drawn into ``out/images/`` (with several runs,
    ``out/images/run{k:02d}/``) as ``round{r:04d}_attempt{a:02d}.png``.
    """
    if config.save_images and out is None:
        raise ValueError("save_images needs an output folder (out)")

    def image_dir(run: int) -> Path | None:
        if not config.save_images or out is None:
            return None
        return out / "images" / (f"run{run:02d}" if config.runs > 1 else "")

    total = config.rounds * config.runs
    options = dict(planner_options or {})
    import contextlib

    gen = _progress(total, f"{config.scene}/{config.view}") if progress else None
    update = next(gen) if gen is not None else (lambda r: None)
    try:
        if workers <= 1 or config.runs == 1:
            p = make_planner(planner, gripper=gripper_preset(config.gripper), **options)
            results = [run_one(config, p, run, on_round=update, image_dir=image_dir(run)) for run in range(config.runs)]
        else:
            ctx = mp.get_context("spawn")
            with ctx.Manager() as manager:
                queue = manager.Queue()
                with ctx.Pool(min(workers, config.runs)) as pool:
                    pending = pool.map_async(
                        _worker, [(config, planner, options, run, queue, image_dir(run)) for run in range(config.runs)]
                    )
                    done = 0
                    while done < total:
                        with contextlib.suppress(Exception):
                            update(queue.get(timeout=0.5))
                            done += 1
                            continue
                        if pending.ready():
                            break
                    results = pending.get()
                    while not queue.empty():
                        update(queue.get())
    finally:
        if gen is not None:
            gen.close()
    results.sort(key=lambda r: r.run)
    summary = summarize(results, config, planner)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
        record = {"benchmark": config.to_dict(), "planner": planner, "planner_options": _jsonable(options)}
        (out / "config.json").write_text(json.dumps(record, indent=2) + "\n")
        _write_csv(out / "rounds.csv", [r for res in results for r in res.rounds])
        _write_csv(out / "grasps.csv", [a for res in results for a in res.attempts])
    return summary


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
