"""The ``orbitgrasp`` command: one entry point, a subcommand per job.

Each subcommand imports its package only when it runs, so ``orbitgrasp serve`` does not
load the simulator and ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


def serve_settings(args: argparse.Namespace):
    """The service :class:`~orbitgrasp.service.settings.Settings` of ``orbitgrasp serve``'s
    options over the environment; ``--model`` is a bundled model's name or a weights file."""
    from orbitgrasp.model.default import BUNDLED_MODELS
    from orbitgrasp.service.settings import Settings

    overrides = {k: v for k, v in vars(args).items() if k in Settings.model_fields and v is not None}
    if args.model is not None and args.model not in BUNDLED_MODELS:
        overrides.pop("model")
        overrides["model_path"] = Path(args.model)
    return Settings(**overrides)


def _serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from orbitgrasp.service.server import serve

    try:
        settings = serve_settings(args)
    except ValidationError as exc:  # an option or ORBITGRASP_* variable out of range: say which, no traceback
        for err in exc.errors():
            name = ".".join(str(p) for p in err["loc"])
            print(f"orbitgrasp serve: {name} (ORBITGRASP_{name.upper()}): {err['msg']}", file=sys.stderr)
        return 2
    serve(settings)
    return 0


def bundled_models_table() -> list[dict[str, object]]:
    """One row per bundled model, from its stored card (nothing is loaded): ``model`` (the
    name ``--model`` takes), ``name``, ``version``, ``preset``, ``parameters``, ``gripper``,
    ``megabytes`` (the weights file), ``val_ap`` (held-out AP of its training bundle,
    ``None`` when the card has none) and ``sha256``."""
    from orbitgrasp.model.default import BUNDLED_MODELS, bundled_model, default_card

    rows: list[dict[str, object]] = []
    for model in BUNDLED_MODELS:
        card, weights = default_card(model), bundled_model(model)[0]
        rows.append({
            "model": model,
            "name": card["name"],
            "version": str(card["version"]),
            "preset": card["preset"],
            "parameters": int(card["parameters"]),
            "gripper": card.get("gripper", "panda"),
            "megabytes": round(weights.stat().st_size / 1e6, 1),
            "val_ap": card.get("validation", {}).get("val_ap"),
            "sha256": card["sha256"],
        })
    return rows


def _models(args: argparse.Namespace) -> int:
    import json

    from orbitgrasp.model.default import DEFAULT_CARD

    rows = bundled_models_table()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'--model':<14} {'name':<26} {'version':<8} {'preset':<10} {'parameters':>10} {'gripper':<13} "
          f"{'MB':>5} {'val AP':>6}  sha256")
    for r in rows:
        ap = "-" if r["val_ap"] is None else f"{r['val_ap']:.3f}"
        print(f"{r['model']:<14} {r['name']:<26} {r['version']:<8} {r['preset']:<10} {r['parameters']:>10,} "
              f"{r['gripper']:<13} {r['megabytes']:>5} {ap:>6}  {str(r['sha256'])[:12]}")
    print(f"(val AP: each model's own held-out scenes, not one common set; the cards: {DEFAULT_CARD.parent}/*.json)")
    return 0


def _bench(argv: list[str]) -> int:
    from orbitgrasp.model.benchmarks.network import main as bench_main

    return bench_main(argv)


def _benchmark(argv: list[str]) -> int:
    from orbitgrasp.simulator.cli import benchmark_main

    return benchmark_main(argv)


def _datagen(argv: list[str]) -> int:
    from orbitgrasp.simulator.cli import datagen_main

    return datagen_main(argv)


def _prepare(argv: list[str]) -> int:
    from orbitgrasp.simulator.cli import prepare_main

    return prepare_main(argv)


def _train(argv: list[str]) -> int:
    from orbitgrasp.model.training.cli import main as train_main

    return train_main(argv)


def _evaluate(argv: list[str]) -> int:
    from orbitgrasp.model.training.cli import evaluate_main

    return evaluate_main(argv)


def _render(argv: list[str]) -> int:
    return render_main(argv)


#: Subcommands that own their whole argument list (their parsers live with their code).
_DELEGATED = {
    "bench": _bench,
    "benchmark": _benchmark,
    "datagen": _datagen,
    "evaluate": _evaluate,
    "prepare": _prepare,
    "render": _render,
    "train": _train,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="orbitgrasp", description="OrbitGrasp grasp detection")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the inference service (default 127.0.0.1:8000)")
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.add_argument("--model", default=None, metavar="NAME_OR_PATH",
                       help="a bundled model (default, robotiq_2f85, cpu_l3m2) or a weights file (.safetensors); "
                       "default: the bundled default")
    serve.add_argument("--device", choices=["cpu", "cuda"], default=None)
    serve.add_argument("--precision", choices=["fp32", "bf16", "auto"], default=None,
                       help="the network's per-edge matmuls (default fp32; auto: bf16 only with AMX/AVX512-BF16)")
    serve.add_argument("--workspace", default=None, metavar="X0,Y0,Z0,X1,Y1,Z1",
                       help="crop every request that sends no workspace to this box (metres; default: no crop), "
                       "so that a fixed camera's controllers can send whole frames")
    serve.add_argument("--grpc-port", dest="grpc_port", type=int, default=None,
                       help="also serve gRPC on this port (default: off)")
    serve.add_argument("--viewer", action="store_true", default=None,
                       help="serve the interactive 3-D viewer at /viewer (default: off)")
    serve.set_defaults(run=_serve)

    models = sub.add_parser("models", help="list the bundled models (the names serve --model takes) and their cards")
    models.add_argument("--json", action="store_true", help="print the rows as JSON")
    models.set_defaults(run=_models)

    sub.add_parser("bench", help="time the network's presets (orbitgrasp bench --help for options)")
    sub.add_parser("benchmark", help="clutter-removal benchmark in PyBullet (orbitgrasp benchmark --help)")
    sub.add_parser("datagen", help="label training grasps in simulation (orbitgrasp datagen --help)")
    sub.add_parser("evaluate", help="score weights on a bundle's held-out grasps (AP; orbitgrasp evaluate --help)")
    sub.add_parser("prepare", help="rebuild the clouds of datagen shards into a training bundle")
    sub.add_parser("render", help="draw grasps, a point's quality sphere or a benchmark as PNG")
    sub.add_parser("train", help="train the network on a bundle (orbitgrasp train --help)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["render"], ["serve"]):  # --camera -0.24,0.48,0.32: a vector, not an option
        try:
            from orbitgrasp_client.cli import join_vector_values
        except ImportError:  # the client is not installed: write --workspace=-0.1,... (render says so when it reads a cloud)
            pass
        else:
            argv = join_vector_values(argv)
    if argv and argv[0] in _DELEGATED:
        return int(_DELEGATED[argv[0]](argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


# --------------------------------------------------------------------------- render
# ``orbitgrasp render grasps|sphere|benchmark``: pictures from orbitgrasp.model.render and
# orbitgrasp.simulator.figures (matplotlib; imported when a subcommand runs).


def _vec3(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        return (float(parts[0]), float(parts[1]), float(parts[2]))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,z, got {text!r}") from None


def read_cloud(path: Path) -> np.ndarray:
    """``(N, 3)`` float32 points (z-up, metres) of a cloud file.

    The client's reader, :func:`orbitgrasp_client.io.read_cloud`, by suffix: ``.ply``
    (ascii or binary, vertex ``x y z``), ``.pcd``, ``.npz`` (array ``points``) or ``.npy``
    (``(N, 3)`` or ``(N, 6)``); rows with a non-finite coordinate are dropped and nothing
    is unpickled. Normals in the file are not used (the detector estimates its own).

    Raises:
        ValueError: the file cannot be read as a cloud (the message names it).
    """
    import numpy as np

    try:
        from orbitgrasp_client.io import read_cloud as read_cloud_file
    except ImportError as exc:
        raise ImportError(
            "reading clouds needs the client package orbitgrasp-client "
            "(pip install -e client, or the sim extra)"
        ) from exc
    return np.ascontiguousarray(read_cloud_file(path).points, dtype=np.float32)


def _detect(args: argparse.Namespace, **kwargs):
    from orbitgrasp.model.default import load_detector
    from orbitgrasp.model.detection import DetectionConfig
    from orbitgrasp.model.table import TableFitConfig

    points = read_cloud(args.cloud)
    detector, card = load_detector(args.model)
    config = DetectionConfig(top_k=getattr(args, "top", None), table_fit=TableFitConfig())
    det = detector.detect(points, camera_position=args.camera, config=config, **kwargs)
    model = card["name"] + ("" if card["trained"] else " (untrained)")
    return points, det, model


def read_response(path: Path, cloud: Path | None = None) -> dict:
    """A saved answer of ``POST /v1/grasps`` (its JSON, e.g. ``orbitgrasp-client detect
    --json``) as what :func:`~orbitgrasp.model.render.render_grasps` draws.

    Returns ``points`` ``(M, 3)`` (the answer's ``cloud_points``, else the file ``cloud``),
    ``poses`` ``(G, 4, 4)``, ``qualities`` ``(G,)``, ``colors`` (the answer's
    ``point_quality`` when it has one per point, else ``None``), ``table_height`` (the
    answer's table, ``None`` without one) and ``model`` (its name and version).

    Raises:
        ValueError: the file is not such an answer, or it has no cloud and none is given.
    """
    from pydantic import ValidationError

    from orbitgrasp_client import DetectResponse

    try:
        answer = DetectResponse.model_validate_json(Path(path).read_bytes())
    except ValidationError as exc:
        raise ValueError(f"{path}: not an answer of POST /v1/grasps: {exc.error_count()} problems, first: "
                         f"{exc.errors()[0]['loc']}: {exc.errors()[0]['msg']}") from None
    points = answer.cloud_points_array()
    colors = answer.point_quality_array()
    if points is None:
        if cloud is None:
            raise ValueError(f"{path} has no cloud_points (ask with return_point_quality): give the cloud too")
        points = read_cloud(cloud)
    if colors is not None and len(colors) != len(points):
        colors = None
    table = answer.table or {}
    model = answer.model or {}
    return {
        "points": points,
        "poses": answer.pose_matrices(),
        "qualities": answer.qualities(),
        "colors": colors,
        "table_height": table.get("height"),
        "model": f"{model.get('name', 'unknown model')} {model.get('version', '')}".strip(),
    }


def _render_grasps(args: argparse.Namespace) -> int:
    from orbitgrasp.model.render import render_grasps

    cloud = args.cloud or args.cloud_file
    if args.response is not None:
        saved = read_response(args.response, cloud)
        top = slice(None) if args.top is None else slice(args.top)
        model = f"{saved['model']} (saved answer)"
        render_grasps(saved["points"], saved["poses"][top], qualities=saved["qualities"][top],
                      colors=saved["colors"], color_range=(0.0, 1.0), color_label="point quality (grey: none)",
                      camera=args.camera, focus=args.focus,
                      table_height=saved["table_height"], title=f"{args.response.name}: {model}", out=args.out)
        print(f"wrote {args.out}: {len(saved['poses'][top])} grasps on {len(saved['points'])} points, {model}")
        return 0
    if cloud is None:
        raise ValueError("give a cloud to detect on, or a saved answer with --response")
    args.cloud = cloud
    args.top = 20 if args.top is None else args.top
    _, det, model = _detect(args)
    render_grasps(det.points, det.grasps, camera=args.camera, focus=args.focus, table_height=det.table.height,
                  title=f"{cloud.name}: {model}", out=args.out)
    print(f"wrote {args.out}: {len(det.grasps)} grasps on {len(det.points)} points, model {model}")
    return 0


def _render_sphere(args: argparse.Namespace) -> int:
    import numpy as np

    from orbitgrasp.model.render import render_quality_sphere

    points = read_cloud(args.cloud)
    if args.point is not None and not 0 <= args.point < len(points):
        raise SystemExit(f"--point must index the cloud's {len(points)} points, got {args.point}")
    centers = None if args.point is None else points[args.point][None].astype(np.float64)
    _, det, model = _detect(args, return_coefficients=True, centers=centers)
    predicted = np.flatnonzero(np.isfinite(det.coefficients).all(axis=1))
    if not len(predicted):
        raise SystemExit("no point of the cloud got a prediction")
    if args.point is not None:
        row = int(predicted[np.argmin(np.linalg.norm(det.points[predicted] - points[args.point], axis=1))])
    else:
        row = int(det.grasps.scene_index[0]) if len(det.grasps) else int(predicted[0])
    chosen = np.flatnonzero(det.grasps.scene_index == row)
    approach = det.grasps.rotations[chosen[0]][:, 2] if len(chosen) else None
    where = "best grasp's contact" if args.point is None else f"input point {args.point}"
    title = (f"{args.cloud.name}: {where}, preprocessed point {row} "
             f"({'detected grasp' if len(chosen) else 'no grasp kept; best on the orbit'}); {model}")
    render_quality_sphere(det.coefficients[row], det.normals[row], approach=approach, title=title, out=args.out)
    print(f"wrote {args.out}: point {row} of {len(det.points)} preprocessed points")
    return 0


def _render_benchmark(args: argparse.Namespace) -> int:
    from orbitgrasp.simulator.figures import benchmark_figure

    benchmark_figure(args.run_dir, out=args.out)
    print(f"wrote {args.out}")
    return 0


def render_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="orbitgrasp render", description="Pictures of grasps as PNG.")
    sub = parser.add_subparsers(dest="what", required=True, metavar="WHAT")

    def cloud_command(name: str, help_text: str, *, optional: bool = False) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text)
        p.add_argument("cloud", type=Path, nargs="?" if optional else None,
                       help="point cloud, z-up, metres: .ply, .pcd, .npz (array points) or .npy (N x 3)")
        p.add_argument("--out", type=Path, required=True, help="PNG to write")
        p.add_argument("--model", type=Path, default=None, help="weights (.safetensors); default: the bundled model")
        p.add_argument("--camera", type=_vec3, default=None, metavar="X,Y,Z",
                       help="camera position: orients the normals and sets the view")
        return p

    grasps = cloud_command("grasps", "the cloud with its best grasps, coloured by quality", optional=True)
    grasps.add_argument("--top", type=int, default=None,
                        help="draw at most this many grasps (default: 20 detected; all of a saved answer)")
    grasps.add_argument("--response", type=Path, default=None, metavar="ANSWER.json",
                        help="draw a saved answer of POST /v1/grasps instead of detecting (no model): its "
                             "cloud_points, else the cloud given beside it")
    grasps.add_argument("--cloud", dest="cloud_file", type=Path, default=None, metavar="CLOUD",
                        help="the cloud of a --response without cloud_points (same as the positional cloud)")
    grasps.add_argument("--focus", choices=["objects", "all"], default="objects",
                        help="frame the objects above the table and the grasps (default), or every point")
    grasps.set_defaults(run=_render_grasps)
    sphere = cloud_command("sphere", "one point's quality on S^2 with its orbit and the chosen approach")
    sphere.add_argument("--point", type=int, default=None, metavar="INDEX",
                        help="row of the input cloud (default: the best grasp's contact)")
    sphere.set_defaults(run=_render_sphere)
    bench = sub.add_parser("benchmark", help="GSR/DR per run and outcomes of a benchmark folder")
    bench.add_argument("run_dir", type=Path, help="an 'orbitgrasp benchmark --out' folder")
    bench.add_argument("--out", type=Path, required=True, help="PNG to write")
    bench.set_defaults(run=_render_benchmark)
    return parser


def render_main(argv: Sequence[str] | None = None) -> int:
    parser = render_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (OSError, ValueError) as exc:
        parser.exit(2, f"orbitgrasp render: error: {exc}\n")
