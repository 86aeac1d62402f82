"""Command lines of the simulator: ``orbitgrasp benchmark`` and ``orbitgrasp datagen``."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from orbitgrasp.model.grasp import GRIPPERS

from .policy import POLICIES

__all__ = ["benchmark_main", "benchmark_parser", "datagen_main", "datagen_parser", "prepare_main"]


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _point_window(text: str) -> tuple[int, int]:
    """``"700,800"`` -> ``(700, 800)``: two positive integers, the first not above the second."""
    parts = text.split(",")
    try:
        lo, hi = (int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX (two integers), got {text!r}") from None
    if not 1 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"expected 1 <= MIN <= MAX, got {text!r}")
    return lo, hi


def _scene_arguments(p: argparse.ArgumentParser, split: str) -> None:
    """The options benchmark and datagen share: scene, view, seed, objects, hand."""
    p.add_argument("--scene", choices=["pile", "packed"], default="pile")
    p.add_argument("--view", choices=["single", "multi"], default="single")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--objects", type=Path, default=None,
                   help=f"root of a VGN-layout object folder (its <scene>/{split} split); default: the built-in set")
    p.add_argument("--hand", default=None,
                   help="hand URDF, or 'builtin'; default: <objects>/panda/hand.urdf when present, else built in")


def benchmark_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="orbitgrasp benchmark",
        description="Clutter-removal benchmark in PyBullet (VGN protocol): GSR and DR per run.",
    )
    _scene_arguments(p, "test")
    p.add_argument("--split", choices=["test", "train"], default="test",
                   help="object split: 'train' for validation scenes (tune here; seeds disjoint from datagen's), "
                   "'test' (default) for reported numbers only")
    p.add_argument("--rounds", type=int, default=100, help="rounds per run (default 100)")
    p.add_argument("--runs", type=int, default=1, help="independent runs (default 1; the protocol uses 5)")
    p.add_argument("--gripper", choices=sorted(GRIPPERS), default="panda",
                   help="the simulated hand and the geometry the planner decodes grasps for (default panda)")
    p.add_argument("--planner", default="model",
                   help="'model' (the bundled default), 'model:NAME' (a bundled model: robotiq_2f85, cpu_l3m2), "
                   "'baseline', a .safetensors path, or a service URL")
    p.add_argument("--protocol", choices=["orbitgrasp", "vgn"], default="orbitgrasp",
                   help="perception: 'orbitgrasp' (back-projected depth, point noise; default) or 'vgn' (depth "
                   "noise, TSDF fusion, the VGN crop, up to 3 new views when nothing is found)")
    p.add_argument("--policy", choices=list(POLICIES), default="best",
                   help="which grasp is executed: 'best' (the planner's first; default) or 'reference' (the "
                   "OrbitGrasp paper's: pile, the best, looking again up to twice while it is below 0.95; packed, "
                   "above 0.98 (else 0.95) the best within 1 cm of the highest)")
    p.add_argument("--camera", choices=["orbitgrasp", "edgegrasp"], default=None,
                   help="single-view camera distribution (default: the protocol's, orbitgrasp / edgegrasp)")
    p.add_argument("--noise", type=float, default=None,
                   help="noise std (m): on points (orbitgrasp protocol, default 0.0005) or on depth (vgn, 0.0008)")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel processes over rounds (default: all cores; results do not depend on it)")
    p.add_argument("--gui", action="store_true", help="watch in the PyBullet GUI (needs a display)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for config.json, rounds.csv, grasps.csv, timing.csv, summary.json; "
                   "rerunning with the same folder resumes")
    p.add_argument("--save-images", action="store_true",
                   help="also draw each attempt into <out>/images/ (off by default; needs --out)")
    p.add_argument("--no-progress", action="store_true")
    d = p.add_argument_group(
        "detection (model and service planners; the collision options also apply to 'baseline'; "
        "defaults: the library's)"
    )
    d.add_argument("--num-centers", type=int, default=None, help="neighbourhood centres k (default 10)")
    d.add_argument("--min-quality", type=float, default=None, help="quality threshold (default 0.5)")
    d.add_argument("--rank-by", choices=["quality", "height"], default=None,
                   help="order of the attempts: best quality first (default) or highest TCP first")
    d.add_argument("--precision", choices=["fp32", "bf16", "auto"], default=None,
                   help="the in-process model's per-edge matmuls: fp32 (default; the same grasps on every "
                   "machine), bf16, or auto (bf16 only where the CPU has AMX or AVX512-BF16)")
    d.add_argument("--device", choices=["cpu", "cuda"], default=None,
                   help="where the in-process model runs (default cpu; every worker shares the GPU with cuda)")
    d.add_argument("--table-normals", action=argparse.BooleanOptionalAction, default=None,
                   help="level the normals 1-15 mm above the table before the neighbourhoods are built "
                   "(the detector's default; --no-table-normals: normals as estimated)")
    d.add_argument("--rim-normals", choices=["fallback", "always", "off"], default=None,
                   help="decode the rims of flat objects (1-15 mm above the table, normal |z| below --rim-below) "
                   "with horizontal normals: where nothing else is left (the default), always, or never")
    d.add_argument("--rim-below", type=float, default=None, metavar="Z",
                   help="the largest |z| of a rim's normal (default 0.5)")
    d.add_argument("--min-center-height", type=float, default=None,
                   help="neighbourhood centres among points this far above the table, metres (default 0.005)")
    d.add_argument("--fewer-centers", action=argparse.BooleanOptionalAction, default=None,
                   help="centre on every eligible point where fewer than k are (the default; "
                   "--no-fewer-centers: plan nothing there)")
    d.add_argument("--context-points", type=_point_window, default=None, metavar="MIN,MAX",
                   help="the context window of a neighbourhood in points (default 700,800, the single-view "
                   "reference and the training data's; the reference gives 800,900 for multi-view)")
    d.add_argument("--no-collision-check", action="store_true",
                   help="keep grasps whose hand meets the observed cloud (and the table)")
    d.add_argument("--approach-clearance", type=float, default=None,
                   help="metres of approach swept by the collision check (default 0.05; 0: the grasp pose only)")
    d.add_argument("--max-checks-total", type=int, default=None,
                   help="while a batch of 1024 checked candidates is all in collision, check the next, up to "
                   "this many in all (default: one batch)")
    return p


def _planner_options(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict[str, Any]:
    """Keyword arguments of the planner from the detection options: every option for the
    model and service planners; for ``baseline``, the collision check alone (the same
    :class:`~orbitgrasp.model.collision.CollisionConfig` either way, so that an ablation
    filters both planners alike)."""
    from dataclasses import replace

    from orbitgrasp.model.collision import CollisionConfig
    from orbitgrasp.model.detection import DetectionConfig
    from orbitgrasp.model.table import RimNormals, TableNormals

    from .baseline import BaselineConfig

    changes: dict[str, Any] = {}
    if args.min_quality is not None:
        changes["min_quality"] = args.min_quality
    if args.rank_by is not None:
        changes["rank_by"] = args.rank_by
    if args.table_normals is not None:
        changes["table_normals"] = TableNormals() if args.table_normals else None
    if args.rim_below is not None and args.rim_normals == "off":
        parser.error("--rim-below needs the rim normals")
    if args.rim_normals == "off":
        changes["rim_normals"] = None
    elif args.rim_normals is not None or args.rim_below is not None:
        below = {} if args.rim_below is None else {"below": args.rim_below}
        # a bad value: benchmark_main's usage error
        changes["rim_normals"] = RimNormals(fallback=args.rim_normals != "always", **below)
    collision = {name: getattr(args, name) for name in ("approach_clearance", "max_checks_total")
                 if getattr(args, name) is not None}
    if args.no_collision_check:
        if collision:
            parser.error(f"--{next(iter(collision)).replace('_', '-')} needs the collision check")
        changes["collision"] = None
    elif collision:
        changes["collision"] = CollisionConfig(**collision)  # a bad value: benchmark_main's usage error
    planner = args.planner.strip().lower()
    if planner == "baseline":
        if (set(changes) - {"collision"} or args.num_centers is not None or args.precision is not None
                or args.device is not None or args.min_center_height is not None or args.fewer_centers is not None
                or args.context_points is not None):
            parser.error("of the detection options only --no-collision-check, --approach-clearance and "
                         "--max-checks-total apply to 'baseline'")
        return {"config": replace(BaselineConfig(), **changes)} if changes else {}
    options: dict[str, Any] = {}
    if changes:
        options["config"] = replace(DetectionConfig(), **changes)
    if args.num_centers is not None:
        options["num_centers"] = args.num_centers
    hood: dict[str, Any] = {}
    if args.min_center_height is not None:
        hood["min_center_height"] = args.min_center_height
    if args.fewer_centers is not None:
        hood["fewer_centers"] = args.fewer_centers
    if args.context_points is not None:
        hood["context_min"], hood["context_max"] = args.context_points
    if hood:
        if planner.startswith(("http://", "https://")):
            parser.error("--min-center-height, --fewer-centers and --context-points are the in-process model's")
        from orbitgrasp.model.cloud import NeighbourhoodConfig

        options["neighbourhood"] = NeighbourhoodConfig(**hood)
    for name in ("precision", "device"):
        value = getattr(args, name)
        if value is None:
            continue
        if planner.startswith(("http://", "https://")):
            parser.error(f"--{name} is the in-process model's; a service runs its own (ORBITGRASP_{name.upper()})")
        options[name] = value
    return options


def benchmark_main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["compare"]:
        from .compare import compare_main

        return compare_main(argv[1:])
    parser = benchmark_parser()
    args = parser.parse_args(argv)
    if args.save_images and args.out is None:
        parser.error("--save-images needs --out")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from orbitgrasp.model.network import configure_cpu_allocator

    from .benchmark import BenchmarkConfig, default_workers, run_benchmark

    configure_cpu_allocator()  # for rounds run in this process (--workers 1); workers set their own

    config = BenchmarkConfig(
        scene=args.scene,
        view=args.view,
        rounds=args.rounds,
        runs=args.runs,
        seed=args.seed,
        split=args.split,
        objects=str(args.objects.resolve()) if args.objects is not None else None,  # absolute: folders compare by it
        hand=args.hand,
        gripper=args.gripper,
        noise_std=args.noise if args.noise is not None else (0.0008 if args.protocol == "vgn" else 0.0005),
        camera=args.camera or ("edgegrasp" if args.protocol == "vgn" else "orbitgrasp"),
        protocol=args.protocol,
        policy=args.policy,
        gui=args.gui,
        save_images=args.save_images,
    )
    try:
        options = _planner_options(args, parser)
    except ValueError as e:
        parser.error(str(e))
    workers = default_workers() if args.workers is None else args.workers
    try:
        summary = run_benchmark(config, args.planner, out=args.out, workers=workers,
                                progress=not args.no_progress, planner_options=options)
    except ValueError as e:  # e.g. an --out folder that holds other settings
        parser.error(str(e))
    print(
        f"{args.scene}/{args.view} planner={args.planner} gripper={args.gripper}: "
        f"GSR {100 * summary.gsr['mean']:.1f} ± {100 * summary.gsr['std']:.1f} %, "
        f"DR {100 * summary.dr['mean']:.1f} ± {100 * summary.dr['std']:.1f} % "
        f"over {summary.rounds} rounds, {summary.attempts} attempts; "
        f"{summary.seconds_per_attempt:.2f} s/attempt, {summary.seconds_per_round:.2f} s/round"
    )
    print("outcomes: " + json.dumps(summary.failure_reasons))
    if args.out is not None:
        print(f"wrote {args.out / 'summary.json'}")
    return 0


def datagen_parser() -> argparse.ArgumentParser:
    from .datagen import CONTACT_SAMPLINGS

    p = argparse.ArgumentParser(
        prog="orbitgrasp datagen",
        description="Label orbit grasps in simulation into resumable shards (rerun to resume).",
    )
    _scene_arguments(p, "train")
    p.add_argument("--scenes", type=int, required=True, help="number of scenes")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (shards, manifest.json)")
    p.add_argument("--scenes-per-shard", type=int, default=None,
                   help="scenes per shard file (default: the folder's job's when resuming, else 1; "
                   "a killed job loses the shards in progress)")
    p.add_argument("--points-per-object", type=int, default=20)
    p.add_argument("--orientations", type=int, default=36)
    p.add_argument("--contact-sampling", choices=list(CONTACT_SAMPLINGS), default="fps",
                   help="how each object's contacts are drawn: farthest-point sampling (default) or weighted by "
                   "1 - |n_z| + 0.03, favouring side faces (the OrbitGrasp paper's code)")
    p.add_argument("--table-normals", action="store_true",
                   help="level the normals of points 1-15 mm above the table before labelling (the OrbitGrasp "
                   "paper's code); a model trained on it is run with the detector's table_normals")
    p.add_argument("--gripper", choices=sorted(GRIPPERS), default="panda",
                   help="the simulated hand and the geometry the labels are for (default panda)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the shards as Ray tasks on this cluster ('auto', 'ray://host:10001', or 'local')")
    p.add_argument("--max-shards", type=int, default=None, help="stop after this many new shards")
    p.add_argument("--skip-failed", action="store_true",
                   help="leave the shards that failed in an earlier run recorded as failed (default: retry them)")
    p.add_argument("--no-progress", action="store_true")
    return p


def datagen_main(argv: Sequence[str] | None = None) -> int:
    args = datagen_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from .datagen import DatagenConfig, recorded_config, run_datagen

    if args.scenes_per_shard is None:  # a rerun in a folder of an older job goes on with its layout
        previous = recorded_config(args.out) or {}
        args.scenes_per_shard = int(previous.get("scenes_per_shard", DatagenConfig.scenes_per_shard))
    config = DatagenConfig(
        scene=args.scene,
        view=args.view,
        scenes=args.scenes,
        seed=args.seed,
        objects=str(args.objects) if args.objects is not None else None,
        hand=args.hand,
        scenes_per_shard=args.scenes_per_shard,
        points_per_object=args.points_per_object,
        orientations=args.orientations,
        contact_sampling=args.contact_sampling,
        table_normals=args.table_normals,
        gripper=args.gripper,
    )
    # SIGTERM (kill, a scheduler's stop) unwinds like Ctrl-C: the workers are stopped and
    # the manifest lists the finished shards; a rerun of the command goes on from there.
    previous_handler = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        m = run_datagen(config, args.out, workers=args.workers, ray_address=args.ray,
                        progress=not args.no_progress, max_shards=args.max_shards,
                        retry_failed=not args.skip_failed)
    except KeyboardInterrupt:
        print(f"interrupted: finished shards are kept in {args.out}; rerun the command to go on", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
    for setting, v in m["settings"].items():
        print(
            f"{setting}: {v['scenes']} scenes ({v['skipped_scenes']} skipped: no labels), {v['labels']} labels, "
            f"positive rate {v['positive_rate']:.3f}, {v['executed_trials']} trials executed"
        )
    print(
        f"shards {m['shards']['done']}/{m['shards']['total']}; {m['labels_per_core_hour']:.0f} labels per core-hour; "
        f"worker peak RSS {m['max_worker_rss_mb']:.0f} MB; wrote {args.out / 'manifest.json'}"
    )
    if m["failed"]:
        for f in m["failed"]:
            print(f"failed: {f['file']} (scenes {f['scenes']}): {f['error']}", file=sys.stderr)
        print(f"{len(m['failed'])} shards failed (tracebacks in the manifest's 'failed' and in the .failed.json "
              "files); rerun the command to retry them", file=sys.stderr)
        return 1
    return 0


def prepare_main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="orbitgrasp prepare",
        description="Rebuild the observed clouds of datagen shards from their scene specs into one "
        "training bundle (.npz) that training reads without the simulator.",
    )
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="datagen output folders, or bundles (.npz) of an earlier run to add to as they are")
    p.add_argument("--out", type=Path, required=True, help="bundle file to write (.npz)")
    p.add_argument("--objects", type=Path, default=None, help="object root the data was generated with")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from .prepare import prepare_bundle

    b = prepare_bundle(args.data, args.out, objects_root=args.objects, progress=not args.no_progress)
    print(f"{args.out}: {b.num_scenes} scenes, {len(b.label)} grasps, {int(b.label.sum())} positive, "
          f"{len(b.points)} cloud points")
    return 0
