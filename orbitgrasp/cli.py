"""The ``orbitgrasp`` command: one entry point, a subcommand per job.

Each subcommand imports its package only when it runs, so ``orbitgrasp serve`` does not
load the simulator and ``--help`` is instant.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path


def _serve(args: argparse.Namespace) -> int:
    from orbitgrasp.service.server import serve
    from orbitgrasp.service.settings import Settings

    overrides = {k: v for k, v in vars(args).items() if k in Settings.model_fields and v is not None}
    serve(Settings(**overrides))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="orbitgrasp", description="OrbitGrasp grasp detection")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the inference service (default 127.0.0.1:8000)")
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.add_argument("--model", dest="model_path", type=Path, default=None,
                       help="weights (.safetensors); default: the bundled model")
    serve.add_argument("--device", choices=["cpu", "cuda"], default=None)
    serve.set_defaults(run=_serve)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)
