"""Timings of the geometry primitives (SO(3) and point clouds).

Run: ``python -m orbitgrasp.model.benchmarks.geometry [--json] [--repeats N] [--device cpu|cuda]``.

On a shared machine run it with ``OMP_WAIT_POLICY=PASSIVE``: torch's OpenMP threads
spin-wait by default, and when another process holds a core the small torch ops
(FPS, build_neighbourhoods, radius_neighbors) were measured 10-60x slower. The
header prints the policy in force.

Prints one row per operation: its size, the median and the minimum wall time over
``--repeats`` runs (after one warm-up run) and a throughput where one applies. The
scene-scale rows use :func:`~orbitgrasp.model.synthetic.synthetic_depth_scene`
(a ray-cast 640 x 480 single-view cloud of about 65k points); those are numpy/scipy and
always run on the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..cloud import (
    PreprocessConfig,
    build_neighbourhoods,
    estimate_normals,
    farthest_point_sampling,
    knn,
    preprocess,
    radius_neighbors,
    radius_outlier_mask,
    statistical_outlier_mask,
    voxel_downsample,
)
from ..so3 import edge_frames, random_rotations, spherical_harmonics, wigner_D
from ..synthetic import synthetic_depth_scene

__all__ = ["Row", "main", "run"]


@dataclass(frozen=True)
class Row:
    """One benchmark result."""

    op: str
    size: str
    median_ms: float
    min_ms: float
    throughput: float | None  # items per second at the median
    unit: str  # what the items are


def _timeit(fn: Callable[[], object], repeats: int, sync: Callable[[], None]) -> list[float]:
    fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return times


def run(repeats: int = 7, device: str = "cpu") -> list[Row]:
    """Run every case; returns the rows (also used by tests and CI smoke runs)."""
    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    gen = torch.Generator().manual_seed(0)
    rows: list[Row] = []

    def case(
        op: str,
        size: str,
        fn: Callable[[], object],
        items: int | None,
        unit: str,
        reps: int = repeats,
        on_device: bool = True,
    ) -> None:
        t = _timeit(fn, reps, sync if on_device else (lambda: None))
        med = statistics.median(t)
        rows.append(Row(op, size, med * 1e3, min(t) * 1e3, items / med if items else None, unit))

    vec = torch.randn(100_000, 3, generator=gen).to(dev)
    for lmax in (3, 4):
        case(
            "spherical_harmonics",
            f"L={lmax}, 100k vectors",
            lambda deg=lmax: spherical_harmonics(vec, deg),
            100_000,
            "vectors/s",
        )
    rot = random_rotations(10_000, generator=gen, dtype=torch.float32).to(dev)
    case("wigner_D", "L=3, 10k rotations, f32", lambda: wigner_D(rot, 3), 10_000, "rotations/s")
    case("edge_frames", "100k vectors", lambda: edge_frames(vec), 100_000, "vectors/s")

    p2k = (torch.rand(2000, 3, generator=gen) * 0.3).to(dev)
    p20k = (torch.rand(20_000, 3, generator=gen) * 0.3).to(dev)
    case(
        "farthest_point_sampling",
        "2,000 -> 500",
        lambda: farthest_point_sampling(p2k, 500),
        500,
        "samples/s",
    )
    case(
        "farthest_point_sampling",
        "20,000 -> 2,000",
        lambda: farthest_point_sampling(p20k, 2000),
        2000,
        "samples/s",
        reps=max(3, repeats // 2),
    )
    case("knn", "2,000 points, k=16", lambda: knn(p2k, p2k, 16), 2000, "queries/s")
    scene = synthetic_depth_scene(seed=0)
    pts, cam = scene.points, scene.camera_position
    n = len(pts)
    cfg = PreprocessConfig.benchmark()
    case(
        "preprocess (benchmark crop)",
        f"{n / 1000:.0f}k points",
        lambda: preprocess(pts, camera_position=cam, config=cfg),
        n,
        "points/s",
        on_device=False,
    )
    case(
        "preprocess (no crop)",
        f"{n / 1000:.0f}k points",
        lambda: preprocess(pts, camera_position=cam),
        n,
        "points/s",
        on_device=False,
    )
    case(
        "  statistical_outlier_mask",
        f"{n / 1000:.0f}k, 30 nn, 4.0",
        lambda: statistical_outlier_mask(pts, 30, 4.0),
        n,
        "points/s",
        on_device=False,
    )
    case(
        "  radius_outlier_mask",
        f"{n / 1000:.0f}k, >=30 in 0.03",
        lambda: radius_outlier_mask(pts, 0.03, 30),
        n,
        "points/s",
        on_device=False,
    )
    case(
        "  estimate_normals",
        f"{n / 1000:.0f}k, 0.04, 30",
        lambda: estimate_normals(pts, 0.04, 30, cam),
        n,
        "points/s",
        on_device=False,
    )
    nrm = estimate_normals(pts, 0.04, 30, cam).normals
    case(
        "  voxel_downsample",
        f"{n / 1000:.0f}k, 5.5 mm, +normals",
        lambda: voxel_downsample(pts, 0.0055, nrm),
        n,
        "points/s",
        on_device=False,
    )

    cloud = preprocess(pts, camera_position=cam, config=cfg)
    cp = torch.from_numpy(cloud.points).to(dev)
    cn = torch.from_numpy(cloud.normals).to(dev)
    case(
        "build_neighbourhoods",
        f"k=10, {len(cloud)}-point scene",
        lambda: build_neighbourhoods(cp, cn, table_height=scene.table_height),
        10,
        "neighbourhoods/s",
    )
    # radius_neighbors on a real context: the largest neighbourhood of the scene (~800 points).
    nb = build_neighbourhoods(cp, cn, table_height=scene.table_height)
    big = int(nb.offsets.diff().argmax())
    ctx = nb.points[nb.offsets[big] : nb.offsets[big + 1]].contiguous()
    n_ctx = ctx.shape[0]
    n_edges = radius_neighbors(ctx, ctx, 0.03, 1000)[0].numel()
    case(
        "radius_neighbors",
        f"{n_ctx}-point context, r=0.03, max 1000 ({n_edges / n_ctx:.0f} edges/pt)",
        lambda: radius_neighbors(ctx, ctx, 0.03, 1000),
        n_edges,
        "edges/s",
    )
    return rows


def _format(rows: list[Row], header: str) -> str:
    wo = max(len("op"), *(len(r.op) for r in rows))
    ws = max(len("size"), *(len(r.size) for r in rows))
    lines = [header, f"{'op':<{wo}} {'size':<{ws}} {'median ms':>10} {'min ms':>9}  throughput"]
    for r in rows:
        tp = "" if r.throughput is None else f"{r.throughput:,.0f} {r.unit}"
        lines.append(f"{r.op:<{wo}} {r.size:<{ws}} {r.median_ms:>10.2f} {r.min_ms:>9.2f}  {tp}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per case (default 7)")
    parser.add_argument(
        "--device", default="cpu", help="torch device for the torch ops (default cpu)"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = run(args.repeats, args.device)
    meta = {
        "torch": torch.__version__,
        "numpy": np.__version__,
        "device": args.device,
        "threads": args.threads,
        "repeats": args.repeats,
        "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "unset"),
    }
    if args.json:
        json.dump({"meta": meta, "rows": [asdict(r) for r in rows]}, sys.stdout, indent=2)
        print()
    else:
        print(_format(rows, " ".join(f"{k}={v}" for k, v in meta.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
