"""The service's one model instance, and the path of a request through it.

``detect(call)``: admission (a bounded number of requests at once, else
:class:`~orbitgrasp.service.errors.Overloaded`), then the pipeline's three steps of
:class:`~orbitgrasp.model.detection.Detector`: ``prepare`` on a worker thread, ``predict``
through the :class:`~orbitgrasp.service.batcher.Batcher` (one forward for the
neighbourhoods of every request waiting), ``finish`` on a worker thread. HTTP, gRPC and
the Ray Serve deployment all call :meth:`Predictor.detect`.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

from orbitgrasp.model.detection import DetectionConfig, Detector, Prepared
from orbitgrasp.model.synthetic import synthetic_depth_scene

from .batcher import Batcher, BatcherClosed, BatchInfo
from .core import DetectCall, Outcome, model_arguments
from .errors import Overloaded, ServiceError
from .metrics import Metrics

__all__ = ["Predictor"]

log = logging.getLogger("orbitgrasp.service.predictor")


class Predictor:
    """Owns the :class:`Detector`, the batcher and the worker threads.

    Args:
        detector: the pipeline and its network (loaded once, in the lifespan hook).
        card: the model card (``/v1/model``).
        metrics: where batch sizes, stage times and queue depth go.
        batch_max_size, batch_max_neighbourhoods, batch_max_delay_s: see :class:`Batcher`.
        queue_size: requests admitted at once; the next one gets :class:`Overloaded`.
        retry_after_s: the ``Retry-After`` of that 503.
        workers: threads for ``prepare`` and ``finish``.
    """

    def __init__(
        self,
        detector: Detector,
        card: dict[str, Any],
        *,
        metrics: Metrics | None = None,
        batch_max_size: int = 8,
        batch_max_neighbourhoods: int = 32,
        batch_max_delay_s: float = 0.01,
        queue_size: int = 32,
        retry_after_s: int = 1,
        workers: int = 2,
    ) -> None:
        self.detector = detector
        self.card = card
        self.metrics = metrics or Metrics()
        self.queue_size = queue_size
        self.retry_after_s = retry_after_s
        self._lock = threading.Lock()
        self._admitted = 0
        self._preparing = 0
        self._closed = False
        self._idle = threading.Condition(self._lock)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="orbitgrasp-worker")
        self.batcher = Batcher(
            self._forward,
            max_size=batch_max_size,
            max_neighbourhoods=batch_max_neighbourhoods,
            max_delay_s=batch_max_delay_s,
            pending=lambda: self._preparing,
            on_batch=self._record_batch,
        )

    # ------------------------------------------------------------------ model
    def _forward(self, hoods: Sequence[Any]) -> list[Any]:
        return self.detector.predict(hoods)

    def _record_batch(self, info: BatchInfo) -> None:
        self.metrics.batch_size.observe(info.requests)
        self.metrics.batch_neighbourhoods.observe(info.neighbourhoods)
        self.metrics.batcher_depth.set(self.batcher.depth())

    def warm_up(self) -> None:
        """One detection on a synthetic tabletop through the same three steps (no admission)."""
        scene = synthetic_depth_scene(seed=0)
        config = DetectionConfig(table_height=scene.table_height)
        prepared = self.detector.prepare(
            scene.points, camera_position=scene.camera_position, config=config, num_centers=2
        )
        (coefficients, _info) = self.batcher.submit(prepared.hoods, prepared.num_neighbourhoods).result()
        self.detector.finish(prepared, coefficients, config)

    # ------------------------------------------------------------------ admission
    @contextmanager
    def _admit(self) -> Iterator[None]:
        with self._lock:
            if self._closed:
                raise ServiceError(503, "the service is shutting down", headers={"Retry-After": str(self.retry_after_s)})
            if self._admitted >= self.queue_size:
                self.metrics.rejected.labels("overload").inc()
                raise Overloaded(self.queue_size, self.retry_after_s)
            self._admitted += 1
            self.metrics.queue_depth.set(self._admitted)
        try:
            yield
        finally:
            with self._lock:
                self._admitted -= 1
                self.metrics.queue_depth.set(self._admitted)
                if self._admitted == 0:
                    self._idle.notify_all()

    def _prepare(self, call: DetectCall) -> tuple[Prepared, DetectionConfig, float]:
        started = time.perf_counter()
        try:
            kwargs, config = model_arguments(call)
            return self.detector.prepare(call.points, **kwargs), config, started
        finally:
            with self._lock:
                self._preparing -= 1

    @property
    def depth(self) -> int:
        """Requests admitted and not finished."""
        return self._admitted

    # ------------------------------------------------------------------ the path
    async def detect(self, call: DetectCall) -> Outcome:
        """Run ``call`` through the pipeline; raises ``Overloaded``, ``ServiceError`` or the model's errors."""
        loop = asyncio.get_running_loop()
        with self._admit():
            with self._lock:
                self._preparing += 1
            admitted = time.perf_counter()
            prepared, config, started = await loop.run_in_executor(self._pool, self._prepare, call)
            try:
                future = self.batcher.submit(prepared.hoods, prepared.num_neighbourhoods)
            except BatcherClosed:
                raise ServiceError(503, "the service is shutting down") from None
            coefficients, info = await asyncio.wrap_future(future)
            handed = time.perf_counter()

            def finish() -> tuple[Any, float]:
                waited = time.perf_counter() - handed
                return self.detector.finish(
                    prepared,
                    coefficients,
                    config,
                    return_coefficients=call.options.return_coefficients,
                    inference_seconds=info.seconds,
                ), waited

            detection, finish_wait = await loop.run_in_executor(self._pool, finish)
        # Waiting for a worker thread (before prepare and finish) and for the network.
        queued = (started - admitted) + info.queued_seconds + finish_wait
        m = self.metrics.stage
        m.labels("parse").observe(call.parse_seconds)
        m.labels("preprocess").observe(detection.timing["preprocess"])
        m.labels("queue").observe(queued)
        m.labels("inference").observe(info.seconds)
        m.labels("postprocess").observe(detection.timing["postprocess"])
        return Outcome(
            detection=detection,
            queue_seconds=queued,
            batch_requests=info.requests,
            batch_neighbourhoods=info.neighbourhoods,
        )

    # ------------------------------------------------------------------ shutdown
    def close(self, timeout: float = 30.0) -> None:
        """Refuse new requests, let admitted ones finish (up to ``timeout``), stop the threads."""
        deadline = time.monotonic() + timeout
        with self._lock:
            self._closed = True
            while self._admitted and time.monotonic() < deadline:
                self._idle.wait(max(deadline - time.monotonic(), 0.0))
            left = self._admitted
        if left:
            log.warning("closing with %d requests still running", left)
        self.batcher.close(timeout=max(deadline - time.monotonic(), 1.0))
        self._pool.shutdown(wait=True, cancel_futures=False)
