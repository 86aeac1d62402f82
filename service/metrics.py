"""Prometheus metrics of one application (its own registry: no global state, no clashes in tests)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

__all__ = ["CONTENT_TYPE_LATEST", "STAGES", "Metrics"]

#: Stages of ``orbitgrasp_stage_duration_seconds``.
STAGES = ("parse", "preprocess", "queue", "inference", "postprocess")

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
_BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)
_HOOD_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512)


class Metrics:
    """Every metric the service exports, on ``self.registry``.

    - ``orbitgrasp_requests_total{protocol, route, status}``: answered requests (HTTP
      status codes; gRPC status names).
    - ``orbitgrasp_request_duration_seconds{protocol, route}``: their latencies.
    - ``orbitgrasp_requests_in_flight{protocol}``: requests being answered.
    - ``orbitgrasp_stage_duration_seconds{stage}``: ``parse``, ``preprocess``, ``queue``,
      ``inference``, ``postprocess`` per detection.
    - ``orbitgrasp_batch_size``: requests per network forward;
      ``orbitgrasp_batch_neighbourhoods``: neighbourhoods per forward.
    - ``orbitgrasp_queue_depth``: requests admitted to the predictor and not finished;
      ``orbitgrasp_batcher_queue_depth``: of those, the ones waiting for the network.
    - ``orbitgrasp_rejected_total{reason}``: requests refused before any work (``overload``).
    - ``orbitgrasp_model_info``: name, version, trained, device.
    """

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "orbitgrasp_requests", "Answered requests", ["protocol", "route", "status"], registry=r
        )
        self.latency = Histogram(
            "orbitgrasp_request_duration_seconds",
            "Request latency",
            ["protocol", "route"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.in_flight = Gauge("orbitgrasp_requests_in_flight", "Requests being answered", ["protocol"], registry=r)
        self.stage = Histogram(
            "orbitgrasp_stage_duration_seconds", "Seconds per detection stage", ["stage"], buckets=_LATENCY_BUCKETS, registry=r
        )
        self.batch_size = Histogram(
            "orbitgrasp_batch_size", "Requests merged into one network forward", buckets=_BATCH_BUCKETS, registry=r
        )
        self.batch_neighbourhoods = Histogram(
            "orbitgrasp_batch_neighbourhoods", "Neighbourhoods in one network forward", buckets=_HOOD_BUCKETS, registry=r
        )
        self.queue_depth = Gauge("orbitgrasp_queue_depth", "Requests admitted and not finished", registry=r)
        self.batcher_depth = Gauge(
            "orbitgrasp_batcher_queue_depth", "Requests waiting for the network", registry=r
        )
        self.rejected = Counter("orbitgrasp_rejected", "Requests refused before any work", ["reason"], registry=r)
        self.model = Info("orbitgrasp_model", "The served model", registry=r)
        for stage in STAGES:  # exported from the start, at zero
            self.stage.labels(stage)
        self.rejected.labels("overload")
        for protocol in ("http", "grpc"):
            self.in_flight.labels(protocol)

    def render(self) -> bytes:
        return generate_latest(self.registry)
