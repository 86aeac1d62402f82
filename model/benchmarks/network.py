"""``orbitgrasp bench``: parameters, FLOPs, time and memory of the grasp-quality network.

Usage (also ``python -m orbitgrasp.model.benchmarks.network``)::

    orbitgrasp bench [--preset P ...] [--k K] [--points N] [--device cpu|cuda]
                     [--dtype fp32|bf16] [--json] [--list] [--component so2] [--scene]
                     [--equivariance] [--recompute none|sampling|all]

Per preset (default: :data:`orbitgrasp.model.config.DEFAULT_PRESET`) and per ``k`` (default
1 and 10): parameters, forward FLOPs (matmuls, counted analytically by
``GraspQualityNet.flops``), inference time (graph building + forward, ``torch.no_grad``,
best of ``--repeat``), achieved GFLOP/s, training-step time (forward + backward, train mode,
best of ``--repeat`` steps after one warm-up step: single steps varied by 10-20% on the
shared 2-core host) and peak memory (CPU: peak RSS of the process during the call, reset through
``/proc/self/clear_refs``; CUDA: ``max_memory_allocated``). Inputs are synthetic tabletop
neighbourhoods (:func:`synthetic_neighbourhoods`: the ray-cast depth cloud of
:mod:`orbitgrasp.model.synthetic` after the service's preprocessing, ``--points`` nearest points
around FPS centres). ``--component so2`` times one SO(2) convolution (gather, rotation into the edge
frames, radial weights, the SO(2) linear map) against a straightforward implementation.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable

import torch

from ..cloud import NeighbourhoodConfig, PreprocessConfig, farthest_point_sampling, knn, preprocess
from ..config import DEFAULT_PRESET, PRESETS, get_preset
from ..cpu import PRECISIONS, cpu_info, fast_bf16, matmul_roofline, resolve_precision
from ..network import GraspQualityNet, configure_cpu_allocator, needed_plan
from ..parallel import forward_in_groups
from ..synthetic import TABLE_HEIGHT, synthetic_depth_scene

__all__ = ["main", "rooflines", "synthetic_neighbourhoods", "synthetic_scene"]

_ROOFLINES: dict[str, dict[str, float | None]] = {}


def rooflines(device: str = "cpu") -> dict[str, float | None]:
    """Matmul rooflines of this machine, measured now (GFLOP/s, 2048-square products):
    ``{"fp32": ..., "bf16": ...}``, bf16 only where it runs in hardware (else ``None``).
    Measured once per process and device."""
    if device not in _ROOFLINES:
        bf16 = matmul_roofline(torch.bfloat16, device=device) if fast_bf16(device) else None
        _ROOFLINES[device] = {"fp32": matmul_roofline(torch.float32, device=device), "bf16": bf16}
    return _ROOFLINES[device]


def _roofline_fields(gflops: float, dtype: str, device: str) -> dict[str, object]:
    roof = rooflines(device)
    ceiling = roof.get(dtype) or roof["fp32"]
    return {"roofline_gflops_per_s": roof, "roofline_frac": gflops / ceiling if ceiling else None}

#: Attention blocks recomputed in the training-step measurement's backward pass (as
#: ``orbitgrasp train --recompute``; see ``GraspQualityNet.set_checkpointing``): none, as the
#: trainer runs by default (peak 2.7 GB for ``l3m2``; ``sampling`` 2.05 GB, ``all`` 1.23 GB).
DEFAULT_RECOMPUTE = "none"


# --------------------------------------------------------------------------- inputs
def synthetic_scene(seed: int = 0, *, dtype: torch.dtype = torch.float32):
    """The preprocessed tabletop of :mod:`orbitgrasp.model.synthetic` (table at z = 0.05 m).

    The ray-cast depth cloud goes through the same :func:`~orbitgrasp.model.cloud.preprocess`
    as the service's requests (benchmark workspace, outlier removal, normals, 5.5 mm
    voxels). Returns ``(points (N, 3), normals (N, 3))``, metres, z up; deterministic.
    """
    scene = synthetic_depth_scene(seed)
    cloud = preprocess(scene.points, camera_position=scene.camera_position, config=PreprocessConfig.benchmark())
    return torch.from_numpy(cloud.points).to(dtype), torch.from_numpy(cloud.normals).to(dtype)


def synthetic_neighbourhoods(
    k: int, points: int = 800, *, seed: int = 0, dtype: torch.dtype = torch.float32, with_inner: bool = False
):
    """``k`` neighbourhoods of ``points`` points each as a ragged batch.

    Centres: FPS over the object points (above the table) of :func:`synthetic_scene`;
    each neighbourhood: the ``points`` nearest scene points, mean-centred. Returns
    ``(points (k * points, 3), normals, batch (k * points,))``, and with ``with_inner``
    also ``inner (k * points,)`` bool: the points within the detector's inner radius of
    their centre (:class:`~orbitgrasp.model.cloud.NeighbourhoodConfig`), the rows the
    detector decodes grasps from.
    """
    p, n = synthetic_scene(seed, dtype=dtype)
    obj = p[:, 2] > TABLE_HEIGHT + 0.005
    centres = p[obj][farthest_point_sampling(p[obj], k)]
    idx, dist = knn(centres, p, points)
    pp = p[idx]  # (k, points, 3)
    pp = pp - pp.mean(dim=1, keepdim=True)
    batch = torch.arange(k).repeat_interleave(points)
    out = (pp.reshape(-1, 3), n[idx].reshape(-1, 3), batch)
    if with_inner:
        out = (*out, (dist <= NeighbourhoodConfig().inner_radius).reshape(-1))
    return out


# --------------------------------------------------------------------------- measuring
def _peak_reset(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        return
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timed(fn: Callable[[], object], device: torch.device, repeat: int) -> tuple[float, float]:
    """Best wall time of ``repeat`` calls after one warm-up, and the peak memory (MiB) over them."""
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    _peak_reset(device)
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        best = min(best, time.perf_counter() - t0)
    return best, _peak_mb(device)


def measure(
    preset: str,
    k: int,
    points: int,
    *,
    device: str,
    dtype: str,
    repeat: int,
    backward: bool,
    recompute: bool | str = True,
    forward_workers: int = 1,
    rows: str = "inner",
) -> dict:
    """One benchmark record (the keys of ``--json``). ``forward_workers > 1`` times the
    forward as that many groups of neighbourhoods in parallel threads
    (:func:`~orbitgrasp.model.parallel.forward_in_groups`, as the service runs it).
    ``rows``: ``"inner"`` computes the output rows the detector uses (the points within
    the inner radius of each centre, the network's ``needed``), ``"all"`` every row; the
    FLOPs and edges are those of the pass that runs."""
    if rows not in ("inner", "all"):
        raise ValueError(f"rows must be 'inner' or 'all', got {rows!r}")
    dev = torch.device(device)
    torch.manual_seed(0)
    model = GraspQualityNet(get_preset(preset)).to(dev)
    edge_dtype = torch.bfloat16 if dtype == "bf16" else None
    model.set_edge_dtype(edge_dtype)
    p, n, b, inner = (t.to(dev) for t in synthetic_neighbourhoods(k, points, with_inner=True))
    needed = inner if rows == "inner" else None
    model.eval()
    with torch.no_grad():
        graph = model.build_graph(p, b, k)  # the neighbourhoods are centred already
        plan = None if needed is None else needed_plan(graph, needed, model.config)
        flops = model.flops(graph, plan)
        edges = graph.edge_counts(model.config, plan)["total"]

        def infer():
            return forward_in_groups(model, p, n, b, forward_workers, needed=needed)

        fwd, peak_fwd = _timed(infer, dev, repeat)
    rec = {
        "preset": preset,
        "params": model.num_parameters(),
        "flops_forward": flops,
        "forward_s": fwd,
        "forward_backward_s": None,
        "peak_mem_mb": peak_fwd,
        "k": k,
        "points": points,
        "device": dev.type,
        "dtype": dtype,
        "edges": edges,
        "gflops_per_s": flops / fwd / 1e9,
        **_roofline_fields(flops / fwd / 1e9, dtype, device),
        "threads": torch.get_num_threads(),
        "forward_workers": forward_workers,
        "rows": rows,
        "needed_fraction": float(inner.float().mean()) if needed is not None else 1.0,
        "cpu": cpu_info().describe(),
    }
    if backward and forward_workers == 1:
        model.train()
        model.set_checkpointing(recompute)
        rec["recompute"] = recompute

        def step():
            model.zero_grad(set_to_none=True)
            out = model(p, n, b) if needed is None else model(p, n, b, needed=needed)[needed]
            out.square().mean().backward()

        rec["forward_backward_s"], rec["peak_mem_train_mb"] = _timed(step, dev, repeat)
    return rec


def so2_component(preset: str, points: int, *, device: str, dtype: str, repeat: int) -> dict:
    """Time the first SO(2) convolution of an attention block (ours and a straightforward one)."""
    from ..nn import EdgeLayout
    from ..nn._edge_ops import edge_messages
    from ..so3 import edge_frames, wigner_D

    dev = torch.device(device)
    cfg = get_preset(preset)
    torch.manual_seed(0)
    model = GraspQualityNet(cfg).to(dev).eval()
    att = model.down[0][0].attention
    cd = torch.bfloat16 if dtype == "bf16" else torch.float32
    p, _, b = (t.to(dev) for t in synthetic_neighbourhoods(1, points))
    with torch.no_grad():
        graph = model.build_graph(p, b, 1)
        edges = graph.within[0]
        x = torch.randn(points, cfg.num_coefficients, cfg.sphere_channels, device=dev, dtype=cd)
        prep = att._prepare(cd)
        wig = edges.wigner_for(cd)
        pad = edges.padded
        rbf = att.rbf(pad.length).to(cd)
        lay: EdgeLayout = att.layout

        def ours():
            for e0, e1, d0, d1 in pad.chunks:
                src, dst = pad.src[e0:e1], pad.dst_local[e0:e1].clamp_max(d1 - d0 - 1) + d0
                msg = edge_messages(x, x, src, dst, wig[e0:e1])
                att.conv1(msg, att._radial_weights(rbf[e0:e1], prep), prep["w1"])

        full = wigner_D(edge_frames(edges.vectors), cfg.lmax).to(cd)
        conv = att.conv1
        kept = torch.tensor(lay.kept_index, device=dev)
        rows = torch.tensor(lay.radial_rows, device=dev)
        rad_full = att._radial_weights(att.rbf(edges.length).to(cd), prep).values().view(
            -1, lay.radial_size, 2 * cfg.sphere_channels
        )[:, rows]
        w0 = conv.weight_m0.to(cd)
        wr = [w.to(cd) for w in conv.weight_real]
        wi = [w.to(cd) for w in conv.weight_imag]

        def naive():  # full Wigner product, gathered m-slices, four real products per m
            msg = torch.cat([x[edges.src], x[edges.dst]], -1)
            msg = torch.einsum("eij,ejc->eic", full, msg)[:, kept] * rad_full
            e = msg.shape[0]
            out = [msg[:, : cfg.lmax + 1].reshape(e, -1) @ w0]
            offs = lay.block_offsets
            for i in range(cfg.mmax):
                half = (offs[i + 2] - offs[i + 1]) // 2
                xp = msg[:, offs[i + 1] : offs[i + 1] + half].reshape(e, -1)
                xm = msg[:, offs[i + 1] + half : offs[i + 2]].reshape(e, -1)
                out += [xp @ wr[i] - xm @ wi[i], xp @ wi[i] + xm @ wr[i]]
            return out

        n_e = edges.num_edges
        flops = (
            conv.flops(n_e)
            + n_e * lay.rotation_flops(2 * cfg.sphere_channels)
            + att.radial.flops(n_e)
        )
        t_ours, _ = _timed(ours, dev, repeat)
        t_naive, _ = _timed(naive, dev, max(1, repeat // 2))
    roof = rooflines(device).get(dtype) or rooflines(device)["fp32"]
    return {
        "component": "so2",
        "preset": preset,
        "points": points,
        "edges": n_e,
        "dtype": dtype,
        "flops": flops,
        "ours_s": t_ours,
        "ours_gflops_per_s": flops / t_ours / 1e9,
        "ours_roofline_frac": flops / t_ours / 1e9 / roof,
        "naive_s": t_naive,
        "naive_gflops_per_s": flops / t_naive / 1e9,
        "roofline_gflops_per_s": roof,
        "cpu": cpu_info().describe(),
    }


def equivariance_error(preset: str, points: int, *, device: str, dtype: str) -> dict:
    """Equivariance error of one forward pass with the per-edge computation in ``dtype``.

    The untrained preset (seed 0) on one synthetic neighbourhood, float32 node features:
    ``max|f(g x) - D(g) f(x)| / max|D(g) f(x)|`` over 3 random rotations
    (:func:`~orbitgrasp.model.testing.assert_equivariant`), and the deviation of the output
    from the same network with float32 edges, ``max|f - f_fp32| / max|f_fp32|``.
    """
    from ..testing import POINTS, VECTORS, assert_equivariant, sh_rep

    dev = torch.device(device)
    torch.manual_seed(0)
    cfg = get_preset(preset)
    model = GraspQualityNet(cfg).to(dev).eval()
    p, n, b = (t.to(dev) for t in synthetic_neighbourhoods(1, points))
    with torch.no_grad():
        model.set_edge_dtype(None)
        ref = model(p, n, b)
        model.set_edge_dtype(torch.bfloat16 if dtype == "bf16" else None)
        out = model(p, n, b)
        err = assert_equivariant(
            lambda pp, nn_: model(pp, nn_, b),
            [(p, POINTS), (n, VECTORS)],
            sh_rep(cfg.lmax),
            dtype=torch.float32,
            translate=False,
            tolerance=math.inf,
        )
    return {
        "component": "equivariance",
        "preset": preset,
        "points": points,
        "dtype": dtype,
        "equivariance_error": err,
        "deviation_from_fp32": ((out - ref).abs().max() / ref.abs().max()).item(),
    }


def scene_pass(preset: str, *, device: str, dtype: str, repeat: int) -> dict:
    """The whole synthetic scene in one forward pass (no overlapping neighbourhoods)."""
    dev = torch.device(device)
    torch.manual_seed(0)
    model = GraspQualityNet(get_preset(preset)).to(dev).eval()
    model.set_edge_dtype(torch.bfloat16 if dtype == "bf16" else None)
    p, n = (t.to(dev) for t in synthetic_scene(0))
    with torch.no_grad():
        b = torch.zeros(p.shape[0], dtype=torch.long, device=dev)
        graph = model.build_graph(p - p.mean(0), b, 1)
        flops = model.flops(graph)
        t, peak = _timed(lambda: model(p, n, b), dev, repeat)
    return {
        "component": "scene",
        "preset": preset,
        "points": int(p.shape[0]),
        "dtype": dtype,
        "flops_forward": flops,
        "forward_s": t,
        "gflops_per_s": flops / t / 1e9,
        "peak_mem_mb": peak,
    }


# --------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="orbitgrasp bench", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--preset",
        action="append",
        help=f"preset name (repeatable, or 'all'); default {DEFAULT_PRESET}",
    )
    ap.add_argument("--k", type=int, help="neighbourhoods per pass (default: 1 and 10)")
    ap.add_argument(
        "--points", type=int, default=800, help="points per neighbourhood (default 800)"
    )
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument(
        "--dtype",
        default="auto",
        choices=list(PRECISIONS),
        help="dtype of the per-edge computation (auto: bf16 where the CPU has AMX or AVX512-BF16, "
        "or the GPU supports it; else fp32)",
    )
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument(
        "--forward-workers",
        type=int,
        default=1,
        help="time the forward as this many groups of neighbourhoods on as many threads, one "
        "torch thread each, as the service does on CPU (replaces --threads; the roofline is "
        "then measured on this many threads; no training step)",
    )
    ap.add_argument(
        "--rows",
        choices=["inner", "all"],
        default="inner",
        help="output rows computed: 'inner' (default), the points within the inner radius of "
        "each centre, as the detector runs it; 'all', every point",
    )
    ap.add_argument(
        "--repeat", type=int, default=3, help="timed calls per measurement (best is reported)"
    )
    ap.add_argument(
        "--no-backward", action="store_true", help="skip the forward+backward measurement"
    )
    ap.add_argument(
        "--recompute",
        choices=["none", "sampling", "all"],
        default=DEFAULT_RECOMPUTE,
        help="attention blocks recomputed in the training step's backward pass, as in "
        f"orbitgrasp train (less memory, more time; default {DEFAULT_RECOMPUTE})",
    )
    ap.add_argument(
        "--component", choices=["so2"], help="time one component instead of the network"
    )
    ap.add_argument(
        "--scene", action="store_true", help="also time the whole synthetic scene in one pass"
    )
    ap.add_argument(
        "--equivariance",
        action="store_true",
        help="also measure the equivariance error of one forward pass in --dtype",
    )
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument(
        "--no-tune-malloc",
        action="store_true",
        help="skip configure_cpu_allocator() (glibc defaults: lower peak RSS, slower on CPU)",
    )
    ap.add_argument(
        "--in-process",
        action="store_true",
        help="measure every preset and k in this process (default on CPU: one child process each, "
        "so that each peak-memory figure is its own)",
    )
    ap.add_argument(
        "--list", action="store_true", help="list the presets with their parameter counts"
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.forward_workers < 1:
        print("error: --forward-workers must be >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads if args.forward_workers == 1 else args.forward_workers)
    if args.device == "cpu" and not args.no_tune_malloc:
        configure_cpu_allocator()
    elif args.device == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda but CUDA is not available", file=sys.stderr)
        return 2
    if args.list:
        for name, cfg in PRESETS.items():
            params = GraspQualityNet(cfg).num_parameters()
            if args.json:
                print(
                    json.dumps(
                        {
                            "preset": name,
                            "params": params,
                            "default": name == DEFAULT_PRESET,
                            "lmax": cfg.lmax,
                            "mmax": cfg.mmax,
                            "channels": cfg.sphere_channels,
                        }
                    )
                )
            else:
                mark = "  (default)" if name == DEFAULT_PRESET else ""
                print(
                    f"{name:12s} {params / 1e6:7.2f} M params  lmax={cfg.lmax} mmax={cfg.mmax} "
                    f"C={cfg.sphere_channels} blocks={cfg.num_attention_blocks}{mark}"
                )
        return 0
    presets = args.preset or [DEFAULT_PRESET]
    if "all" in presets:
        presets = list(PRESETS)
    for name in presets:
        if name not in PRESETS:
            print(f"error: unknown preset {name!r}; known: {', '.join(PRESETS)}", file=sys.stderr)
            return 2
    asked = args.dtype
    args.dtype = resolve_precision(asked, args.device)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    roof = rooflines(args.device)  # on the threads the forward will use
    if args.forward_workers > 1:
        torch.set_num_threads(1)  # each group on one thread
    if not args.json:
        bf16 = f"{roof['bf16']:.0f}" if roof["bf16"] is not None else "n/a (no bf16 instructions)"
        print(f"# cpu: {cpu_info().describe()}")
        print(
            f"# device={args.device} dtype={args.dtype} ({asked}) threads={torch.get_num_threads()} "
            f"forward_workers={args.forward_workers} "
            f"load(1 min)={load:.2f}; matmul roofline measured now: fp32 {roof['fp32']:.0f} GFLOP/s, bf16 {bf16}"
        )
    ks = [args.k] if args.k else [1, 10]
    if (
        args.device == "cpu"
        and not args.in_process
        and args.component is None
        and len(presets) * len(ks) > 1
    ):
        return _run_isolated(argv if argv is not None else sys.argv[1:], presets, ks)
    for name in presets:
        if args.component == "so2":
            rec = so2_component(
                name, args.points, device=args.device, dtype=args.dtype, repeat=args.repeat
            )
            if args.json:
                print(json.dumps(rec))
            else:
                print(
                    f"{name}: SO(2) conv, {rec['edges']} edges, {rec['flops'] / 1e9:.2f} GFLOP: ours {rec['ours_s'] * 1e3:.1f} ms "
                    f"({rec['ours_gflops_per_s']:.0f} GFLOP/s, {100 * rec['ours_roofline_frac']:.0f}% of the {args.dtype} "
                    f"roofline {rec['roofline_gflops_per_s']:.0f}); straightforward {rec['naive_s'] * 1e3:.1f} ms "
                    f"({rec['naive_gflops_per_s']:.0f} GFLOP/s)"
                )
            continue
        for k in ks:
            rec = measure(
                name,
                k,
                args.points,
                device=args.device,
                dtype=args.dtype,
                repeat=args.repeat,
                backward=not args.no_backward and (k == 1 or args.k is not None),
                recompute=args.recompute,
                forward_workers=args.forward_workers,
                rows=args.rows,
            )
            if args.json:
                print(json.dumps(rec))
            else:
                fb = rec["forward_backward_s"]
                fbs = (
                    f"{fb:.3f} s (peak {rec['peak_mem_train_mb']:.0f} MB)"
                    if fb is not None
                    else "-"
                )
                print(
                    f"{name:10s} k={k:<3d} params={rec['params'] / 1e6:.2f}M rows={rec['rows']} edges={rec['edges']} "
                    f"fwd={rec['forward_s']:.3f} s {rec['flops_forward'] / 1e9:.1f} GFLOP "
                    f"({rec['gflops_per_s']:.0f} GFLOP/s, {100 * rec['roofline_frac']:.0f}% of the {args.dtype} "
                    f"roofline) peak={rec['peak_mem_mb']:.0f} MB  fwd+bwd={fbs}"
                )
            sys.stdout.flush()
        if args.scene:
            rec = scene_pass(name, device=args.device, dtype=args.dtype, repeat=args.repeat)
            print(
                json.dumps(rec)
                if args.json
                else f"{name:10s} scene {rec['points']} points in one pass: {rec['forward_s']:.3f} s "
                f"({rec['gflops_per_s']:.0f} GFLOP/s) peak={rec['peak_mem_mb']:.0f} MB"
            )
        if args.equivariance:
            rec = equivariance_error(name, args.points, device=args.device, dtype=args.dtype)
            print(
                json.dumps(rec)
                if args.json
                else f"{name:10s} equivariance, {args.dtype} edges, 3 rotations: normalised error "
                f"{rec['equivariance_error']:.2e}; output vs fp32 edges: {rec['deviation_from_fp32']:.2e}"
            )
    return 0


def _run_isolated(argv: list[str], presets: list[str], ks: list[int]) -> int:
    """Re-run this command once per (preset, k) in a child process (clean peak RSS each)."""
    import subprocess

    base, skip = [], False
    for _i, a in enumerate(argv):  # drop --preset/--k (and their values); children get one of each
        if skip:
            skip = False
            continue
        if a in ("--preset", "--k"):
            skip = True
            continue
        if a.startswith(("--preset=", "--k=")):
            continue
        base.append(a)
    once = [a for a in base if a in ("--scene", "--equivariance")]  # with the last k only
    base = [a for a in base if a not in once]
    for name in presets:
        for j, k in enumerate(ks):
            extra = once if j == len(ks) - 1 else []
            cmd = [
                sys.executable,
                "-m",
                "orbitgrasp.model.benchmarks.network",
                *base,
                "--in-process",
                "--preset",
                name,
                "--k",
                str(k),
                *extra,
            ]
            if k != 1 and "--no-backward" not in base:
                cmd.append("--no-backward")
            rc = subprocess.call(cmd)
            if rc:
                return rc
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
