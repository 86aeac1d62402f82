"""Soak test of the service (run by hand): clients that cancel, time out and send bad bodies.

``python -m orbitgrasp.service.soak`` starts ``orbitgrasp serve`` (HTTP and gRPC) on free
loopback ports, then runs ``--clients`` threads for ``--seconds``. Each client picks, at
random (seeded), one of:

- ``good``: a detection (raw float32 body) that must answer 200, or 503 with ``Retry-After``
  when the queue is full;
- ``cancel``: the same with a client timeout of 0.05-1 s (the client goes away);
- ``deadline``: the same with ``X-Request-Timeout: 0.2`` (200 or the 503 that names it);
- ``grpc``: a gRPC ``Detect`` with a 0.1-1 s deadline;
- ``bad``: one of a list of malformed requests, which must answer 4xx;
- ``huge``: a 32 MB JSON body of 4M points (at most one at a time), which must answer 422.

A sampler reads the server's resident memory (RSS) every 0.5 s and times ``/healthz``
every 0.1 s. Afterwards it checks that the service still serves (``/readyz`` and one
detection). It prints the counts per kind and status, the hangs (a request not answered
within ``request_timeout_s`` + 30 s), the 5xx answers to bad input, RSS (idle, peak, end)
and the ``/healthz`` latencies; exit status 1 when any hang, 5xx on bad input or wedge is seen.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import threading
import time
from typing import Any

import httpx
import numpy as np

from orbitgrasp.model.synthetic import synthetic_depth_scene

from .benchmarks import _free_port, _rss_mib, _start

__all__ = ["main"]

HANG_S = 90.0  # request_timeout_s (60) + 30

_BAD: list[tuple[str, dict[str, str], bytes | str, dict[str, Any]]] = [
    ("nan", {"content-type": "application/octet-stream"}, np.full((10, 3), np.nan, "<f4").tobytes(), {}),
    ("ragged", {"content-type": "application/octet-stream"}, b"\0" * 13, {}),
    ("json-invalid", {"content-type": "application/json"}, b'{"points": [[0.1, 0.2', {}),
    ("json-strings", {"content-type": "application/json"}, b'{"points": [["0.1", "0.2", "0.3"]]}', {}),
    ("json-unknown", {"content-type": "application/json"}, b'{"points": [[0, 0, 0]], "colour": 1}', {}),
    ("json-empty", {"content-type": "application/json"}, b'{"points": []}', {}),
    ("npy-pickle", {"content-type": "application/x-npy"}, b"\x93NUMPY\x01\x00v\x00{'descr': '|O', "
     b"'fortran_order': False, 'shape': (3,), }" + b" " * 60 + b"\n" + b"\0" * 24, {}),
    ("type", {"content-type": "text/plain"}, b"0 0 0", {}),
    ("query", {"content-type": "application/octet-stream"}, b"\0" * 12, {"num_centers": "999"}),
    ("timeout-header", {"content-type": "application/octet-stream", "x-request-timeout": "soon"}, b"\0" * 12, {}),
]


class Tally:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts: collections.Counter = collections.Counter()
        self.failures: list[str] = []

    def add(self, kind: str, outcome: str, failure: str | None = None) -> None:
        with self.lock:
            self.counts[(kind, outcome)] += 1
            if failure is not None and len(self.failures) < 50:
                self.failures.append(failure)


def _client(i: int, url: str, grpc_target: str, body: bytes, params: dict[str, Any], huge: bytes,
            huge_lock: threading.Lock, stop: float, tally: Tally, seed: int) -> None:
    rng = random.Random(seed * 1000 + i)
    octet = {"content-type": "application/octet-stream"}
    with httpx.Client(base_url=url, timeout=HANG_S) as http:
        while time.monotonic() < stop:
            kind = rng.choices(["good", "cancel", "deadline", "grpc", "bad", "huge"], [4, 3, 2, 2, 4, 1])[0]
            if kind == "huge" and not huge_lock.acquire(blocking=False):
                kind = "bad"
            try:
                if kind in ("good", "cancel", "deadline"):
                    timeout = rng.uniform(0.05, 1.0) if kind == "cancel" else HANG_S
                    headers = {**octet, **({"x-request-timeout": "0.2"} if kind == "deadline" else {})}
                    r = http.post("/v1/grasps", content=body, params=params, headers=headers, timeout=timeout)
                    ok = r.status_code == 200 or (r.status_code == 503 and "retry-after" in r.headers)
                    tally.add(kind, str(r.status_code), None if ok else f"{kind}: {r.status_code} {r.text[:120]}")
                elif kind == "grpc":
                    _grpc_call(grpc_target, body, rng.uniform(0.1, 1.0), tally)
                elif kind == "huge":
                    try:
                        r = http.post("/v1/grasps", content=huge, headers={"content-type": "application/json"})
                    finally:
                        huge_lock.release()
                    tally.add(kind, str(r.status_code), None if r.status_code == 422 else f"huge: {r.status_code}")
                else:
                    name, headers, content, query = rng.choice(_BAD)
                    r = http.post("/v1/grasps", content=content, headers=headers, params=query)
                    bad = not 400 <= r.status_code < 500
                    tally.add(f"bad:{name}", str(r.status_code), f"bad input {name}: {r.status_code}" if bad else None)
            except httpx.TimeoutException:
                if kind == "cancel":
                    tally.add(kind, "client-timeout")
                else:
                    tally.add(kind, "HANG", f"{kind}: no answer within {HANG_S:g} s")
            except httpx.TransportError as exc:
                tally.add(kind, "transport-error", f"{kind}: {exc!r}")


def _grpc_call(target: str, body: bytes, deadline: float, tally: Tally) -> None:
    import grpc

    from ._proto import grasps_pb2, grasps_pb2_grpc

    points = np.frombuffer(body, "<f4").reshape(-1, 3)
    request = grasps_pb2.DetectRequest(
        cloud=grasps_pb2.Float32Array(shape=list(points.shape), data=body), num_centers=4, table_height=0.05
    )
    with grpc.insecure_channel(target) as channel:
        try:
            grasps_pb2_grpc.GraspServiceStub(channel).Detect(request, timeout=deadline)
            tally.add("grpc", "OK")
        except grpc.RpcError as exc:
            code = exc.code().name
            ok = code in ("DEADLINE_EXCEEDED", "UNAVAILABLE", "CANCELLED")
            tally.add("grpc", code, None if ok else f"grpc: {code} {exc.details()}")


def _sampler(url: str, pid: int, stop: threading.Event, rss: list, healthz: list) -> None:
    last_rss = 0.0
    with httpx.Client(base_url=url, timeout=30) as http:
        while not stop.is_set():
            t = time.perf_counter()
            try:
                http.get("/healthz")
                healthz.append(time.perf_counter() - t)
            except httpx.HTTPError:
                healthz.append(float("inf"))
            if time.perf_counter() - last_rss >= 0.5:
                rss.append(_rss_mib(pid)[0])
                last_rss = time.perf_counter()
            stop.wait(0.1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m orbitgrasp.service.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--points", type=int, default=10_000, help="points in the detection clouds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)

    scene = synthetic_depth_scene(seed=args.seed)
    keep = np.random.default_rng(args.seed).permutation(len(scene.points))[: args.points]
    body = np.ascontiguousarray(scene.points[keep], "<f4").tobytes()
    params = {"num_centers": 4, "table_height": float(scene.table_height),
              "camera_position": ",".join(repr(float(v)) for v in scene.camera_position)}
    n_huge = 4_000_000
    huge = b'{"points": [' + b"[0,0,0]," * (n_huge - 1) + b"[0,0,0]]}"
    grpc_port = _free_port()
    proc, url, _weights = _start(None, {"ORBITGRASP_GRPC_PORT": str(grpc_port), "ORBITGRASP_LOG_LEVEL": "warning"})
    try:
        time.sleep(2.0)
        idle = _rss_mib(proc.pid)[0]
        tally, rss, healthz = Tally(), [], []
        stop_sampler = threading.Event()
        sampler = threading.Thread(target=_sampler, args=(url, proc.pid, stop_sampler, rss, healthz), daemon=True)
        sampler.start()
        stop = time.monotonic() + args.seconds
        huge_lock = threading.Lock()
        threads = [
            threading.Thread(target=_client, args=(i, url, f"127.0.0.1:{grpc_port}", body, params, huge, huge_lock,
                                                   stop, tally, args.seed))
            for i in range(args.clients)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(args.seconds + HANG_S + 60)
        stop_sampler.set()
        sampler.join(10)
        ready = httpx.get(f"{url}/readyz", timeout=30).status_code
        after = httpx.post(f"{url}/v1/grasps", content=body, params=params,
                           headers={"content-type": "application/octet-stream"}, timeout=HANG_S).status_code
        end = _rss_mib(proc.pid)[0]
    finally:
        proc.terminate()
        proc.wait(60)
    h = np.asarray(healthz)
    hangs = sum(n for (kind, outcome), n in tally.counts.items() if outcome == "HANG")
    bad_5xx = sum(n for (kind, outcome), n in tally.counts.items()
                  if kind.startswith("bad") and outcome.isdigit() and int(outcome) >= 500)
    summary = {
        "clients": args.clients,
        "seconds": args.seconds,
        "requests": sum(tally.counts.values()),
        "counts": {f"{k} {o}": n for (k, o), n in sorted(tally.counts.items())},
        "hangs": hangs,
        "bad_input_5xx": bad_5xx,
        "failures": tally.failures,
        "rss_mib": {"idle": idle, "peak": max(rss, default=idle), "end": end,
                    "over_time": [round(v) for v in rss[:: max(1, len(rss) // 30)]]},
        "healthz_s": {"p50": float(np.median(h)) if h.size else None,
                      "p99": float(np.quantile(h, 0.99)) if h.size else None,
                      "max": float(h.max()) if h.size else None, "samples": int(h.size)},
        "after": {"readyz": ready, "detection": after},
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['requests']} requests from {args.clients} clients in {args.seconds:g} s")
        for key, n in summary["counts"].items():
            print(f"  {key:32s} {n:6d}")
        r, hz = summary["rss_mib"], summary["healthz_s"]
        print(f"hangs {hangs}, 5xx on bad input {bad_5xx}, failures {len(tally.failures)}")
        for f in tally.failures[:10]:
            print(f"  {f}")
        print(f"RSS MiB: idle {r['idle']:.0f}, peak {r['peak']:.0f} ({r['peak'] / r['idle']:.2f}x idle), "
              f"end {r['end']:.0f}; over time {r['over_time']}")
        print(f"/healthz: p50 {hz['p50'] * 1e3:.1f} ms, p99 {hz['p99'] * 1e3:.1f} ms, max {hz['max'] * 1e3:.1f} ms "
              f"({hz['samples']} samples)")
        print(f"afterwards: /readyz {ready}, a detection {after}")
    return 0 if hangs == 0 and bad_5xx == 0 and ready == 200 and after == 200 and not tally.failures else 1


if __name__ == "__main__":
    raise SystemExit(main())
