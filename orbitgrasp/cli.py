"""The ``orbitgrasp`` command: one entry point, a subcommand per job.

Each subcommand imports its package only when it runs, so ``orbitgrasp serve`` does not
load the simulator and ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _serve(args: argparse.Namespace) -> int:
    from orbitgrasp.service.server import serve
    from orbitgrasp.service.settings import Settings

    overrides = {k: v for k, v in vars(args).items() if k in Settings.model_fields and v is not None}
    serve(Settings(**overrides))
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


#: Subcommands that own their whole argument list (their parsers live with their code).
_DELEGATED = {
    "bench": _bench,
    "benchmark": _benchmark,
    "datagen": _datagen,
    "prepare": _prepare,
    "train": _train,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="orbitgrasp", description="OrbitGrasp grasp detection")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the inference service (default 127.0.0.1:8000)")
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.add_argument("--model", dest="model_path", type=Path, default=None,
                       help="weights (.safetensors); default: the bundled model")
    serve.add_argument("--device", choices=["cpu", "cuda"], default=None)
    serve.add_argument("--grpc-port", dest="grpc_port", type=int, default=None,
                       help="also serve gRPC on this port (default: off)")
    serve.set_defaults(run=_serve)

    sub.add_parser("bench", help="time the network's presets (orbitgrasp bench --help for options)")
    sub.add_parser("benchmark", help="clutter-removal benchmark in PyBullet (orbitgrasp benchmark --help)")
    sub.add_parser("datagen", help="label training grasps in simulation (orbitgrasp datagen --help)")
    sub.add_parser("prepare", help="rebuild the clouds of datagen shards into a training bundle")
    sub.add_parser("train", help="train the network on a bundle (orbitgrasp train --help)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in _DELEGATED:
        return int(_DELEGATED[argv[0]](argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)
