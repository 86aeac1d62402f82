#!/usr/bin/env python
"""Depth image (or cloud) -> grasp a UR5 can reach -> URScript ``movel`` lines (no robot needed).

    python client/examples/ur5_pick.py --url http://127.0.0.1:8000                # a synthetic box
    python client/examples/ur5_pick.py --depth depth.npy --intrinsics 615,615,320,240 \\
        --t-base-camera T_base_camera.npy --camera -0.24,0.48,0.32 --table-height 0.0
    python client/examples/ur5_pick.py --cloud scan.ply --camera 0.6,0,0.5 --t-base-cloud T_base_cloud.npy
    python client/examples/ur5_pick.py --response saved.json                       # offline

Input, one of: ``--depth`` (an ``(H, W)`` ``.npy`` image, metres, or integer units with
``--depth-scale``) with ``--intrinsics fx,fy,cx,cy`` (pixels, OpenCV convention) and the
camera's extrinsic ``--t-base-camera`` (``T_base_camera``, 4x4 ``.npy`` or ``.json``: the
cloud is back-projected into the robot base frame, and the camera sits at its
translation); ``--cloud`` (PLY, PCD, NPZ or NPY; z-up, metres) with ``--t-base-cloud``
(default identity: already in the base frame); ``--response`` (a saved answer of
``orbitgrasp-client detect ... --json saved.json``, with ``--t-base-cloud``); or nothing: a
synthetic box on a table. Vectors may start with a minus sign (``--camera -0.24,0.48,0.32``).

The service's grasps (for ``--gripper``, default the Robotiq 2F-85) are taken in order,
each with the half-turn about the approach that keeps the UR wrist in range
(``orbitgrasp_client.robot.wrist_friendly``), and the first whose pre-grasp, grasp, lift
and retreat the ``--arm`` (``ur5``, ``ur5e``; ``none``: no check) reaches by inverse
kinematics is printed as four ``movel`` targets of the UR TCP. ``--tcp`` is the
controller's TCP in the flange frame (``x,y,z,rx,ry,rz``; default ``0,0,0.15,0,0,0``, the
2F-85's TCP) and ``--tool-offset`` the grasp frame in that TCP's frame (default identity:
z along the approach, y along the closing direction); see ``orbitgrasp_client.robot.ur_pose``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from orbitgrasp_client import APIError, DetectResponse, OrbitGraspClient
from orbitgrasp_client.cli import join_vector_values
from orbitgrasp_client.io import depth_to_cloud, read_cloud
from orbitgrasp_client.robot import (
    UR_ARMS,
    pick_poses,
    reachable_pick,
    to_base_frame,
    ur_pose_to_matrix,
    urscript_movel,
    wrist_friendly,
)

#: The four moves of a pick, in order, as the comments of the printed lines.
MOVES = ("pre-grasp", "grasp", "lift", "retreat")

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


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default=None, help="service URL (default $ORBITGRASP_URL)")
    ap.add_argument("--depth", default=None, help="depth image (.npy, (H, W)); needs --intrinsics, --t-base-camera")
    ap.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the depth image, pixels")
    ap.add_argument("--depth-scale", type=float, default=None, help="metres per depth unit of an integer image")
    ap.add_argument("--t-base-camera", default=None, help="the camera's extrinsic T_base_camera 4x4 (.npy or .json)")
    ap.add_argument("--cloud", default=None, help="cloud file (default: a synthetic box on a table)")
    ap.add_argument("--t-base-cloud", default=None, help="T_base_cloud 4x4 of --cloud (.npy or .json)")
    ap.add_argument("--response", default=None, help="a saved answer (JSON, base frame) instead of a service")
    ap.add_argument("--camera", default=None, help="camera position x,y,z in the base frame (default: from "
                    "--t-base-camera)")
    ap.add_argument("--table-height", type=float, default=None, help="table z in the base frame")
    ap.add_argument("--min-quality", type=float, default=0.0, help="lowest quality accepted (%(default)s)")
    ap.add_argument("--gripper", default="robotiq_2f85", help="the service's gripper preset (%(default)s)")
    ap.add_argument("--arm", choices=[*UR_ARMS, "none"], default="ur5", help="reachability check (%(default)s)")
    ap.add_argument("--tcp", default="0,0,0.15,0,0,0", help="the controller's TCP in the flange frame (%(default)s)")
    ap.add_argument("--tool-offset", default="0,0,0,0,0,0", help="the grasp frame in the TCP frame, x,y,z,rx,ry,rz")
    ap.add_argument("--pregrasp", type=float, default=0.05, help="pre-grasp distance, m (%(default)s)")
    ap.add_argument("--lift", type=float, default=0.10, help="lift after closing, m (%(default)s)")
    ap.add_argument("--retreat", type=float, default=0.05, help="back along the approach after the lift, m")
    ap.add_argument("--speed", type=float, default=0.1, help="movel speed, m/s (%(default)s)")
    ap.add_argument("--acceleration", type=float, default=0.5, help="movel acceleration, m/s^2 (%(default)s)")
    return ap


def _observe(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray | None, float | None]:
    """``(points (N, 3) in the base frame, camera position or None, table height or None)``."""
    camera = None if args.camera is None else _numbers(args.camera, 3)
    if args.depth is not None:
        if args.intrinsics is None or args.t_base_camera is None:
            raise ValueError("--depth needs --intrinsics and --t-base-camera")
        fx, fy, cx, cy = _numbers(args.intrinsics, 4)
        t_base_camera = _transform(args.t_base_camera)
        depth = np.load(args.depth, allow_pickle=False)
        points = depth_to_cloud(depth, fx, fy, cx, cy, depth_scale=args.depth_scale, t_base_camera=t_base_camera)
        return points, t_base_camera[:3, 3] if camera is None else camera, args.table_height
    if args.cloud is not None:
        cloud = read_cloud(args.cloud).points
        t_base_cloud = _transform(args.t_base_cloud)
        return cloud @ t_base_cloud[:3, :3].T + t_base_cloud[:3, 3], camera, args.table_height
    points, box_camera = synthetic_box()
    return points, box_camera, TABLE_Z


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(join_vector_values(sys.argv[1:] if argv is None else argv))
    try:
        tcp = ur_pose_to_matrix(_numbers(args.tcp, 6))
        tool = _numbers(args.tool_offset, 6)
        t_flange_grasp = tcp @ ur_pose_to_matrix(tool)
        if args.response is not None:
            response = DetectResponse.model_validate_json(Path(args.response).read_text())
        else:
            points, camera, table = _observe(args)
            with OrbitGraspClient(base_url=args.url, timeout=120) as client:
                response = client.detect(points, camera_position=camera, table_height=table,
                                         min_quality=args.min_quality, top_k=20, gripper={"preset": args.gripper})
        if not response.grasps:
            print(f"no grasp found: {response.why_empty()}", file=sys.stderr)
            return 1
        # --cloud was taken to the base frame before sending; a saved answer is taken now.
        grasps = to_base_frame(response.grasps, _transform(args.t_base_cloud) if args.response else np.eye(4))
        distances = {"pregrasp_distance": args.pregrasp, "lift_height": args.lift, "retreat_distance": args.retreat}
        if args.arm == "none":
            index, poses, joints = 0, pick_poses(wrist_friendly(grasps[0].pose_matrix()), **distances), None
        else:
            pick = reachable_pick(np.stack([g.pose_matrix() for g in grasps]), arm=UR_ARMS[args.arm],
                                  t_flange_grasp=t_flange_grasp, **distances)
            if pick is None:
                print(f"none of the {len(grasps)} grasps is within the {args.arm}'s reach", file=sys.stderr)
                return 1
            index, poses, joints = pick
    except (APIError, ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    grasp = grasps[index]
    print(f"# grasp {index} of {len(grasps)}: quality {grasp.quality:.3f}, width {grasp.width * 1e3:.1f} mm, "
          f"TCP {np.round(grasp.position, 4).tolist()} (base frame), gripper {args.gripper}")
    print("# open the gripper")
    for i, (name, pose) in enumerate(zip(MOVES, poses)):
        v = args.speed if name in ("pre-grasp", "retreat") else args.speed / 2
        note = "" if joints is None else "  q = [" + ", ".join(f"{q:.4f}" for q in joints[i]) + "]"
        print(urscript_movel(pose, tool_offset=tool, a=args.acceleration, v=v) + f"  # {name}{note}")
        if name == "grasp":
            print("# close the gripper")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
