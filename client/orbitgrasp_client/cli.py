"""``orbitgrasp-client``: talk to a running OrbitGrasp service from the shell.

    orbitgrasp-client health
    orbitgrasp-client detect cloud.ply --top 10 [--camera -0.24,0.48,0.32] [--json out.json]

Vectors may start with a minus sign (``--camera -0.24,0.48,0.32``, or
``--camera=-0.24,0.48,0.32``). Errors print one line on stderr and exit 1 (bad arguments: 2).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import warnings
from collections.abc import Sequence

import numpy as np

from ._client import OrbitGraspClient
from ._constants import DEFAULT_MAX_RETRIES, DEFAULT_TIMEOUT_S, GRIPPER_PRESETS
from ._errors import APIError
from ._types import DetectResponse
from ._wire import WIRE_FORMATS
from .io import read_cloud

#: Options whose value is a comma-separated vector, which may start with a minus sign.
VECTOR_OPTIONS = ("--camera", "--workspace")
_NUMBER_LIST = re.compile(r"^-[\d.][\d.eE+\-]*(,[\d.eE+\-]+)*$")


def _floats(text: str, count: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what} numbers, got {text!r}") from None
    if len(values) != count:
        raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers ({what}), got {text!r}")
    return values


def _vec3(text: str) -> tuple[float, float, float]:
    return _floats(text, 3, "x,y,z")  # type: ignore[return-value]


def _box(text: str) -> dict[str, tuple[float, ...]]:
    values = _floats(text, 6, "x0,y0,z0,x1,y1,z1")
    lower, upper = values[:3], values[3:]
    if any(lo > up for lo, up in zip(lower, upper)):
        raise argparse.ArgumentTypeError(f"the lower corner {lower} exceeds the upper corner {upper}")
    return {"lower": lower, "upper": upper}


def join_vector_values(argv: Sequence[str]) -> list[str]:
    """``--camera -0.24,0.48,0.32`` as ``--camera=-0.24,0.48,0.32``.

    argparse takes a value that starts with ``-`` and is not a plain number for an option,
    so a vector with a negative first coordinate would be refused; joined to its option
    with ``=`` it is read as the value.
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in VECTOR_OPTIONS and i + 1 < len(argv) and _NUMBER_LIST.match(argv[i + 1]):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orbitgrasp-client",
        description="Talk to a running OrbitGrasp service.",
        epilog="Errors print one line on stderr and exit 1.",
    )
    parser.add_argument("--url", default=None, help="service URL (default $ORBITGRASP_URL, else http://127.0.0.1:8000)")
    parser.add_argument("--token", default=None, help="bearer token (default $ORBITGRASP_TOKEN)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per request (%(default)s)")
    parser.add_argument("--retries", type=int, default=DEFAULT_MAX_RETRIES,
                        help="retries on connect errors and 503 (%(default)s)")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("health", help="liveness, readiness and the served model (JSON)")
    det = sub.add_parser("detect", help="grasps for a cloud file (PLY, PCD, NPZ, NPY), as a table")
    det.add_argument("cloud", help="the cloud: .ply, .pcd, .npz (points[, normals]) or .npy ((N, 3) or (N, 6)); "
                                   "z-up frame, metres")
    det.add_argument("--top", type=int, default=10, help="at most this many grasps (%(default)s)")
    det.add_argument("--camera", type=_vec3, default=None, metavar="X,Y,Z",
                     help="camera position in the cloud's frame (orients estimated normals); "
                          "negative values are fine: --camera -0.24,0.48,0.32")
    det.add_argument("--workspace", type=_box, default=None, metavar="X0,Y0,Z0,X1,Y1,Z1",
                     help="crop the cloud to this box first (lower and upper corners, metres)")
    det.add_argument("--ignore-normals", action="store_true",
                     help="do not send the file's normals (the service estimates them, oriented towards "
                          "--camera); for files with unoriented normals")
    det.add_argument("--num-centers", type=int, default=None, help="k neighbourhood centres (service: 10)")
    det.add_argument("--min-quality", type=float, default=None, help="drop grasps below this (service: 0.5)")
    det.add_argument("--table-height", type=float, default=None,
                     help="z of the table plane (service: fitted to the cloud)")
    det.add_argument("--approach-clearance", type=float, default=None, metavar="METRES",
                     help="approach swept by the collision check, pre-grasp to grasp (service: 0.05)")
    det.add_argument("--gripper", choices=GRIPPER_PRESETS, default=None,
                     help="the gripper the grasps are for (service: panda)")
    det.add_argument("--wire-format", choices=WIRE_FORMATS, default="auto",
                     help="request body: raw float32 (binary), JSON, or auto (binary from 1000 points)")
    det.add_argument("--json", dest="json_out", default=None, metavar="OUT",
                     help="also write the whole answer to this JSON file ('-': stdout, no table)")
    return parser


def format_table(response: DetectResponse) -> str:
    """The grasps as a text table: rank, quality, TCP position (m), opening and object
    width (mm; ``-``: not measured), approach angle from straight down (degrees),
    quaternion xyzw. Without grasps, the reason (:meth:`DetectResponse.why_empty`)."""
    header = (f"{'#':>3} {'quality':>7} {'x':>8} {'y':>8} {'z':>8} {'open mm':>7} {'object mm':>9} "
              f"{'from down':>9}  quaternion xyzw")
    lines = [header]
    for i, g in enumerate(response.grasps):
        angle = float(np.degrees(np.arccos(np.clip(-g.approach()[2], -1.0, 1.0))))
        q = " ".join(f"{v:+.4f}" for v in g.quaternion_xyzw)
        x, y, z = g.position
        obj = "-" if g.object_width is None else f"{g.object_width * 1e3:.1f}"
        lines.append(f"{i:>3} {g.quality:>7.3f} {x:>8.4f} {y:>8.4f} {z:>8.4f} {g.width * 1e3:>7.1f} {obj:>9} "
                     f"{angle:>8.1f}°  {q}")
    if not response.grasps:
        lines.append(f"({response.why_empty()})")
    return "\n".join(lines)


def _detect(client: OrbitGraspClient, args: argparse.Namespace) -> None:
    cloud = read_cloud(args.cloud)
    if len(cloud.points) == 0:
        raise ValueError(f"{args.cloud}: no valid points")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the answer's warnings are printed below
        response = client.detect(
            cloud.points,
            normals=None if args.ignore_normals else cloud.normals,
            wire_format=args.wire_format,
            camera_position=args.camera,
            workspace=args.workspace,
            num_centers=args.num_centers,
            min_quality=args.min_quality,
            top_k=args.top,
            table_height=args.table_height,
            approach_clearance=args.approach_clearance,
            gripper=None if args.gripper is None else {"preset": args.gripper},
        )
    for note in response.warnings:
        print(f"orbitgrasp-client: warning: {note}", file=sys.stderr)
    text = response.model_dump_json(indent=2)
    if args.json_out == "-":
        print(text)
        return
    if args.json_out is not None:
        try:
            with open(args.json_out, "w") as f:
                f.write(text + "\n")
        except OSError as e:
            raise ValueError(f"{args.json_out}: cannot write: {e.strerror or e}") from e
    model = response.model
    print(f"{len(cloud.points)} points, model {model.get('name')} {model.get('version')}"
          f"{'' if model.get('trained', True) else ' (untrained)'}, "
          f"{sum(response.timing.values()):.3f} s on the service")
    print(format_table(response))


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(join_vector_values(sys.argv[1:] if argv is None else argv))
    try:
        with OrbitGraspClient(base_url=args.url, token=args.token, timeout=args.timeout,
                              max_retries=args.retries) as client:
            if args.command == "health":
                status = {"health": client.health(), "ready": client.ready(), "model": client.model_info()}
                print(json.dumps(status, indent=2))
            else:
                _detect(client, args)
    except (APIError, ValueError) as e:
        message = " ".join(str(e).split())  # one line
        print(f"orbitgrasp-client: error: {message}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
