"""Service benchmark (run by hand): latency, throughput and serving overhead over HTTP.

``python -m orbitgrasp.service.benchmarks`` starts ``orbitgrasp serve`` on a free loopback
port (or measures ``--url``), then for each body format (JSON, raw float32) and each
number of concurrent clients (1, 4, 16) sends ``--requests`` detections of one
``--points``-point synthetic depth cloud and prints a table:

- latency p50 / p99 (client side, seconds) and throughput (requests per second);
- ``queue`` p50: the wait for the network (batching, busy model);
- ``overhead`` p50 (milliseconds): client latency minus the model's stages (preprocess,
  inference, postprocess) minus the queue wait: what serving adds end to end (body
  transfer and parsing, validation, framework, response encoding, loopback, the client);
  ``in server``: the same within the server (its ``server_timing.total``);
- mean requests per network forward;
- the server's resident memory (RSS) now and at its peak.

``--full-frame`` measures whole 640 x 480 depth frames instead (264k points, float32 body,
the service's default options, one client), as sent and with a workspace: latency p50/p99
and the median server stages (parse, preprocess, queue, inference, postprocess). With
``--server-workspace`` the server started is given that box as its ``workspace`` setting
(the crop of requests that send none, as for a fixed camera), so the frame "as sent" is
cropped by the server.

``--preset l3m2`` serves random weights of that preset (the largest, for the memory
figure). Use ``OMP_WAIT_POLICY=PASSIVE`` on a shared machine.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from orbitgrasp.model.synthetic import synthetic_depth_scene

__all__ = ["main", "run_config"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(preset: str | None, env: dict[str, str]) -> tuple[subprocess.Popen, str, Path | None]:
    weights = None
    args = []
    if preset is not None:
        import torch

        from orbitgrasp.model.config import get_preset
        from orbitgrasp.model.network import GraspQualityNet
        from orbitgrasp.model.weights_io import save_weights

        torch.manual_seed(0)
        weights = Path(tempfile.mkdtemp()) / f"random-{preset}.safetensors"
        save_weights(GraspQualityNet(get_preset(preset)), weights, {"name": f"random-{preset}", "version": "0"})
        args = ["--model", str(weights)]
    port = _free_port()
    log = open(Path(tempfile.gettempdir()) / f"orbitgrasp-bench-{port}.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "orbitgrasp", "serve", "--host", "127.0.0.1", "--port", str(port), *args],
        env={**os.environ, "ORBITGRASP_LOG_LEVEL": "warning", **env},
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited; see {log.name}")
        try:
            if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                return proc, url, weights
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise RuntimeError("server not ready in 300 s")


def _rss_mib(pid: int) -> tuple[float, float]:
    """(current, peak) resident memory of a process, MiB (Linux /proc)."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    kib = lambda k: float(fields.get(k, "0 kB").split()[0])  # noqa: E731
    return kib("VmRSS") / 1024.0, kib("VmHWM") / 1024.0


def _requests(points: np.ndarray, camera: np.ndarray, fmt: str, options: dict[str, Any]) -> dict[str, Any]:
    if fmt == "json":
        body = {"points": points.astype(np.float64).tolist(), "camera_position": camera.tolist(), **options}
        import orjson

        return {"content": orjson.dumps(body), "headers": {"content-type": "application/json"}}
    params = {**options, "camera_position": ",".join(repr(float(v)) for v in camera)}
    return {
        "content": np.ascontiguousarray(points, "<f4").tobytes(),
        "params": params,
        "headers": {"content-type": "application/octet-stream"},
    }


def run_config(url: str, request: dict[str, Any], clients: int, total: int, token: str | None = None) -> dict[str, float]:
    """``total`` requests from ``clients`` threads; latency, throughput, overhead, batch size."""
    lat, queue, overhead, inside, batch, errors = [], [], [], [], [], []
    lock = threading.Lock()
    counter = iter(range(total))
    headers = dict(request.get("headers", {}))
    if token:
        headers["authorization"] = f"Bearer {token}"

    def client() -> None:
        with httpx.Client(timeout=600) as http:
            while True:
                with lock:
                    if next(counter, None) is None:
                        return
                t0 = time.perf_counter()
                r = http.post(f"{url}/v1/grasps", content=request["content"], params=request.get("params"),
                              headers=headers)
                seconds = time.perf_counter() - t0
                if r.status_code != 200:
                    with lock:
                        errors.append(r.status_code)
                    continue
                out = r.json()
                model = sum(out["timing"].values())
                q = out["server_timing"]["queue"]
                with lock:
                    lat.append(seconds)
                    queue.append(q)
                    overhead.append(seconds - model - q)
                    inside.append(out["server_timing"]["total"] - model - q)
                    batch.append(out["server_timing"]["batch_requests"])

    start = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    if not lat:
        raise RuntimeError(f"every request failed: {errors[:5]}")
    return {
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "throughput": len(lat) / wall,
        "queue_p50": float(np.percentile(queue, 50)),
        "overhead_ms_p50": 1000.0 * float(np.percentile(overhead, 50)),
        "server_ms_p50": 1000.0 * float(np.percentile(inside, 50)),
        "batch_mean": float(np.mean(batch)),
        "errors": float(len(errors)),
        "n": float(len(lat)),
    }


#: A table wide enough to fill the synthetic camera's whole 640 x 480 frame (264k points).
FULL_FRAME_TABLE = (-1.5, 1.8)
#: The workspace a robot controller would send with it: the objects' tabletop square.
FULL_FRAME_WORKSPACE = "-0.05,-0.05,0.02,0.35,0.35,0.40"


def full_frame(
    url: str, requests: int, token: str | None = None, server_workspace: bool = False
) -> list[dict[str, Any]]:
    """Latency of whole 640 x 480 depth frames through ``POST /v1/grasps`` (float32 body, the
    service's default options: k = 10, fitted table, collision check on), one client; once
    as the camera gives it (``server_workspace``: the server crops it to its own setting)
    and once with a workspace in the request. Rows: p50/p99 latency and the median server
    stage times, seconds."""
    scene = synthetic_depth_scene(seed=1, table_extent=FULL_FRAME_TABLE)
    headers = {"content-type": "application/octet-stream"}
    if token:
        headers["authorization"] = f"Bearer {token}"
    body = np.ascontiguousarray(scene.points, "<f4").tobytes()
    camera = ",".join(repr(float(v)) for v in scene.camera_position)
    rows = []
    whole = "server workspace" if server_workspace else "whole frame"
    for name, extra in ((whole, {}), ("with workspace", {"workspace": FULL_FRAME_WORKSPACE})):
        params = {"camera_position": camera, **extra}
        lat, stages = [], []
        with httpx.Client(base_url=url, timeout=600) as http:
            for i in range(requests + 1):  # the first warms this path
                t0 = time.perf_counter()
                r = http.post("/v1/grasps", content=body, params=params, headers=headers)
                seconds = time.perf_counter() - t0
                r.raise_for_status()
                out = r.json()
                if i:
                    lat.append(seconds)
                    stages.append({**out["timing"], "parse": out["server_timing"]["parse"],
                                   "queue": out["server_timing"]["queue"], "grasps": len(out["grasps"]),
                                   "kept": out["funnel"]["points"]})
        med = {k: float(np.median([st[k] for st in stages])) for k in stages[0]}
        rows.append({"case": name, "points": len(scene.points), "n": len(lat),
                     "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), **med})
    return rows


def _compute(card: dict[str, Any]) -> str:
    """The server's compute threads, as its ``/v1/model`` card gives them."""
    return (f"forward workers {card.get('forward_workers', '?')}, torch threads {card.get('torch_threads', '?')}, "
            f"{card.get('edge_precision', '?')} edges")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="measure this running service instead of starting one")
    parser.add_argument("--token", default=os.environ.get("ORBITGRASP_TOKEN"))
    parser.add_argument("--clients", default="1,4,16", help="comma-separated concurrent client counts")
    parser.add_argument("--formats", default="json,binary")
    parser.add_argument("--requests", type=int, default=16, help="requests per configuration (at least 2 per client)")
    parser.add_argument("--points", type=int, default=20000)
    parser.add_argument("--num-centers", type=int, default=2)
    parser.add_argument("--preset", default=None, help="serve random weights of this preset (e.g. l3m2)")
    parser.add_argument("--queue-size", type=int, default=64)
    parser.add_argument("--full-frame", action="store_true",
                        help="instead: whole 640 x 480 depth frames (264k points), default options, one client")
    parser.add_argument("--server-workspace", action="store_true",
                        help=f"with --full-frame: start the server with workspace {FULL_FRAME_WORKSPACE} "
                        "(ORBITGRASP_WORKSPACE), so that it crops the frames sent without one")
    args = parser.parse_args(argv)
    from orbitgrasp.model.cpu import cpu_info, matmul_roofline

    print(f"cpu: {cpu_info().describe()}; fp32 matmul roofline now {matmul_roofline():.0f} GFLOP/s")

    scene = synthetic_depth_scene(seed=1)
    keep = np.random.default_rng(0).permutation(len(scene.points))[: args.points]
    points = scene.points[keep]
    options = {"num_centers": args.num_centers, "min_quality": 0.0, "top_k": 20, "table_height": 0.05}
    proc = weights = None
    url = args.url
    if url is None:
        env = {"ORBITGRASP_QUEUE_SIZE": str(args.queue_size)}
        if args.server_workspace:
            env["ORBITGRASP_WORKSPACE"] = FULL_FRAME_WORKSPACE
        proc, url, weights = _start(args.preset, env)
    elif args.server_workspace:
        parser.error("--server-workspace starts its own server: leave out --url (set the workspace on that server)")
    try:
        card = httpx.get(f"{url}/v1/model", headers={"authorization": f"Bearer {args.token}"} if args.token else None).json()
        if args.full_frame:
            ws = card.get("default_workspace")
            print(f"model {card.get('name')}, whole 640 x 480 frames, float32 bodies, {os.cpu_count()} CPUs, "
                  f"{_compute(card)}, server workspace {ws and (ws['lower'], ws['upper'])}")
            print(f"{'case':16} {'points':>7} {'cloud':>7} {'n':>3} {'p50 s':>7} {'p99 s':>7} {'parse':>6} {'prep':>6} "
                  f"{'queue':>6} {'infer':>6} {'post':>6} {'grasps':>6}")
            for r in full_frame(url, args.requests, args.token, server_workspace=ws is not None):
                print(f"{r['case']:16} {r['points']:7d} {r['kept']:7.0f} {r['n']:3d} {r['p50']:7.3f} {r['p99']:7.3f} {r['parse']:6.3f} "
                      f"{r['preprocess']:6.3f} {r['queue']:6.3f} {r['inference']:6.3f} {r['postprocess']:6.3f} "
                      f"{r['grasps']:6.0f}")
            return 0
        print(f"model {card.get('name')} ({card.get('preset') or card.get('config', {}).get('lmax')}), "
              f"{args.points} points, k = {args.num_centers}, {os.cpu_count()} CPUs, {_compute(card)}")
        print(f"{'format':7} {'clients':>7} {'n':>4} {'p50 s':>7} {'p99 s':>7} {'req/s':>6} {'queue s':>8} "
              f"{'overhead ms':>11} {'in server':>9} {'batch':>5}")
        for fmt in args.formats.split(","):
            request = _requests(points, scene.camera_position, fmt, options)
            run_config(url, request, 1, 1, args.token)  # warm this path
            for clients in (int(c) for c in args.clients.split(",")):
                r = run_config(url, request, clients, max(args.requests, 2 * clients), args.token)
                print(f"{fmt:7} {clients:7d} {int(r['n']):4d} {r['p50']:7.3f} {r['p99']:7.3f} {r['throughput']:6.2f} "
                      f"{r['queue_p50']:8.3f} {r['overhead_ms_p50']:11.1f} {r['server_ms_p50']:9.1f} {r['batch_mean']:5.2f}"
                      + (f"  ({int(r['errors'])} errors)" if r["errors"] else ""))
        if proc is not None:
            rss, peak = _rss_mib(proc.pid)
            print(f"server RSS {rss:.0f} MiB, peak {peak:.0f} MiB")
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=60)
        if weights is not None:
            weights.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
