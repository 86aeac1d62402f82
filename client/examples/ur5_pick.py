#!/usr/bin/env python
"""Cloud -> grasp -> UR5 waypoints, printed as URScript ``movel`` lines (no robot needed).

    python client/examples/ur5_pick.py --url http://127.0.0.1:8000                # a synthetic box
    python client/examples/ur5_pick.py --cloud scan.ply --camera 0.6,0,0.5 \\
        --t-base-cloud T_base_cloud.npy --tool-offset 0,0,0.15,0,0,-1.5708
    python client/examples/ur5_pick.py --response saved.json                       # offline

The cloud (``--cloud``: PLY, PCD, NPZ or NPY; z-up, metres) is sent to the service, the
best grasp is taken to the robot base frame with ``--t-base-cloud`` (``T_base_cloud``,
4x4, ``.npy`` or ``.json``; default identity: the cloud is already in the base frame),
and its pre-grasp, grasp and retreat poses are printed as ``movel`` targets for the UR
TCP. ``--tool-offset`` is ``T_tcp_grasp``, the grasp TCP in the controller's TCP frame,
as ``x,y,z,rx,ry,rz`` (default: the controller's TCP *is* the grasp TCP, z along the
approach, y along the closing direction); see ``orbitgrasp_client.robot.ur_pose``.
``--response`` reads a saved answer (``orbitgrasp-client detect ... --json saved.json``)
instead of asking a service.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from orbitgrasp_client import APIError, DetectResponse, OrbitGraspClient
from orbitgrasp_client.io import read_cloud
from orbitgrasp_client.robot import pregrasp_waypoints, to_base_frame, urscript_movel

TABLE_Z = 0.05


def synthetic_box(spacing: float = 0.003) -> tuple[np.ndarray, np.ndarray]:
    """A 0.3 m table at z = 0.05 with a 5 x 3 x 6 cm box on it, as a camera at
    ``(0.45, -0.1, 0.5)`` sees it: ``(points (N, 3), camera (3,))``."""
    camera = np.array([0.45, -0.10, 0.50])
    half = np.array([0.025, 0.015, 0.03])
    centre = np.array([0.15, 0.15, TABLE_Z + half[2]])
    g = np.arange(0.0, 0.3, spacing)
    tx, ty = np.meshgrid(g, g)
    table = np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, TABLE_Z)], 1)
    parts = [table[~(np.abs(table[:, :2] - centre[:2]) <= half[:2]).all(axis=1)]]
    for axis in range(3):
        for sign in (-1.0, 1.0):
            normal = np.eye(3)[axis] * sign
            face = centre + half * normal
            if (axis == 2 and sign < 0) or normal @ (camera - face) <= 0:
                continue  # the bottom, or a face the camera does not see
            a, b = [i for i in range(3) if i != axis]
            u, v = np.meshgrid(np.arange(-half[a], half[a] + 1e-9, spacing),
                               np.arange(-half[b], half[b] + 1e-9, spacing))
            pts = np.tile(face, (u.size, 1))
            pts[:, a] += u.ravel()
            pts[:, b] += v.ravel()
            parts.append(pts)
    return np.concatenate(parts).astype(np.float32), camera


def _numbers(text: str, n: int) -> np.ndarray:
    values = np.array([float(x) for x in text.split(",")])
    if values.shape != (n,):
        raise ValueError(f"expected {n} comma-separated numbers, got {text!r}")
    return values


def _transform(path: str | None) -> np.ndarray:
    if path is None:
        return np.eye(4)
    p = Path(path)
    t = np.load(p, allow_pickle=False) if p.suffix == ".npy" else np.asarray(json.loads(p.read_text()))
    return np.asarray(t, dtype=np.float64)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default=None, help="service URL (default $ORBITGRASP_URL)")
    ap.add_argument("--cloud", default=None, help="cloud file (default: a synthetic box on a table)")
    ap.add_argument("--response", default=None, help="a saved answer (JSON) instead of a service")
    ap.add_argument("--camera", default=None, help="camera position x,y,z in the cloud's frame")
    ap.add_argument("--table-height", type=float, default=None, help="table z in the cloud's frame")
    ap.add_argument("--min-quality", type=float, default=0.0, help="lowest quality accepted (%(default)s)")
    ap.add_argument("--t-base-cloud", default=None, help="T_base_cloud 4x4 (.npy or .json)")
    ap.add_argument("--tool-offset", default="0,0,0,0,0,0", help="T_tcp_grasp as x,y,z,rx,ry,rz")
    ap.add_argument("--approach", type=float, default=0.10, help="pre-grasp distance, m (%(default)s)")
    ap.add_argument("--retreat", type=float, default=0.10, help="lift after closing, m (%(default)s)")
    ap.add_argument("--speed", type=float, default=0.1, help="movel speed, m/s (%(default)s)")
    args = ap.parse_args(argv)
    try:
        tool = _numbers(args.tool_offset, 6)
        t_base_cloud = _transform(args.t_base_cloud)
        if args.response is not None:
            response = DetectResponse.model_validate_json(Path(args.response).read_text())
        else:
            if args.cloud is None:
                points, camera = synthetic_box()
                table = TABLE_Z
            else:
                points = read_cloud(args.cloud).points
                camera = None if args.camera is None else _numbers(args.camera, 3)
                table = args.table_height
            with OrbitGraspClient(base_url=args.url, timeout=120) as client:
                response = client.detect(points, camera_position=camera, table_height=table,
                                         min_quality=args.min_quality, top_k=5)
        if not response.grasps:
            print("no grasp found", file=sys.stderr)
            return 1
        grasp = to_base_frame(response.grasps[0], t_base_cloud)
        pick = pregrasp_waypoints(grasp.pose_matrix(), approach_distance=args.approach,
                                  retreat_height=args.retreat)
    except (APIError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    slow = args.speed / 2
    print(f"# grasp: quality {grasp.quality:.3f}, width {grasp.width * 1e3:.1f} mm, "
          f"TCP {np.round(grasp.position, 4).tolist()} (base frame)")
    print("# open the gripper")
    print(urscript_movel(pick.pregrasp, tool_offset=tool, v=args.speed) + "  # pre-grasp")
    print(urscript_movel(pick.grasp, tool_offset=tool, v=slow) + "  # grasp")
    print("# close the gripper")
    print(urscript_movel(pick.retreat, tool_offset=tool, v=slow) + "  # retreat")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
