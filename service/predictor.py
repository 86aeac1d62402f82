"""The service's one model instance, and the path of a request through it.

``detect(call)`` (or ``detect_request(parse)``, which also parses on a worker thread):
admission (a bounded number of requests at once, else
:class:`~orbitgrasp.service.errors.Overloaded`), then the pipeline's three steps of
:class:`~orbitgrasp.model.detection.Detector`: ``prepare`` on a worker thread, ``predict``
through the :class:`~orbitgrasp.service.batcher.Batcher` (one forward for the
neighbourhoods of every request waiting), ``finish`` on a worker thread. HTTP, gRPC and
the Ray Serve deployment all call it.

Every request runs under a deadline (``request_timeout_s``, or the caller's own when
shorter) and is answered by a 503 when it passes or when shutdown's drain deadline comes
first. A request abandoned at any stage (its caller cancelled, a deadline, shutdown)
stops at the next stage boundary: a stage not yet started never starts (a queued item
never reaches a forward), and its admission slot is freed only when the stage it was in
has finished, so the work in flight stays bounded by ``queue_size`` whatever callers do.
:meth:`Predictor.problems` says why the predictor cannot serve (its batcher thread has
died, a stage has run far past any request's deadline, it is closing); ``/readyz``
answers 503 with them.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from orbitgrasp.model.cloud import Workspace
from orbitgrasp.model.detection import DetectionConfig, Detector, Prepared
from orbitgrasp.model.errors import EmptyCloudError
from orbitgrasp.model.synthetic import synthetic_depth_scene

from .batcher import Batcher, BatcherClosed, BatchInfo
from .core import DetectCall, Outcome, model_arguments
from .errors import DeadlineExceeded, Overloaded, ServiceError
from .metrics import Metrics
from .settings import Settings

__all__ = ["Predictor", "Ticket"]

log = logging.getLogger("orbitgrasp.service.predictor")


class Ticket:
    """One admitted request's hold on the predictor's capacity.

    :meth:`track` records the stage future the request waits on; :meth:`close` frees the
    slot at once when no stage is running, else when the running one finishes.
    """

    def __init__(self, release: Callable[[], None]) -> None:
        self._release = release
        self._stage: Future | None = None
        self._lock = threading.Lock()
        self._released = False

    def track(self, future: Future) -> Future:
        self._stage = future
        return future

    def _release_once(self, _future: Future | None = None) -> None:
        with self._lock:
            if self._released:
                return
            self._released = True
        self._release()

    def close(self) -> None:
        stage = self._stage
        if stage is None:
            self._release_once()
        else:  # called at once when the stage is done (or cancelled before it ran)
            stage.add_done_callback(self._release_once)


def _shutting_down(retry_after_s: int) -> ServiceError:
    return ServiceError(503, "the service is shutting down; retry on another replica",
                        headers={"Retry-After": str(retry_after_s)})


class Predictor:
    """Owns the :class:`Detector`, the batcher and the worker threads.

    Args:
        detector: the pipeline and its network (loaded once, in the lifespan hook).
        card: the model card (``/v1/model``).
        metrics: where batch sizes, stage times and queue depth go.
        batch_max_size, batch_max_neighbourhoods, batch_max_delay_s: see :class:`Batcher`.
        queue_size: requests admitted at once; the next one gets :class:`Overloaded`.
        retry_after_s: the ``Retry-After`` of that 503.
        workers: threads for parsing, ``prepare`` and ``finish``.
        request_timeout_s: the longest a request may take from admission to its answer
            (a caller may ask for less); later it gets :class:`DeadlineExceeded` (503).
        stall_after_s: a forward or worker stage running longer than this makes
            :meth:`problems` report a stall (``None``: four times ``request_timeout_s``).
        default_workspace: the crop of the requests that send no workspace (the
            ``workspace`` setting); the card (``/v1/model``) gains it as
            ``default_workspace``.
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
        request_timeout_s: float = 60.0,
        stall_after_s: float | None = None,
        default_workspace: Workspace | None = None,
    ) -> None:
        if request_timeout_s <= 0:
            raise ValueError(f"request_timeout_s must be > 0, got {request_timeout_s}")
        self.detector = detector
        self.default_workspace = default_workspace
        self.card = {
            **card,
            "default_workspace": None if default_workspace is None
            else {"lower": list(default_workspace.lower), "upper": list(default_workspace.upper)},
        }
        self.metrics = metrics or Metrics()
        self.queue_size = queue_size
        self.retry_after_s = retry_after_s
        self.request_timeout_s = float(request_timeout_s)
        self.stall_after_s = 4.0 * self.request_timeout_s if stall_after_s is None else float(stall_after_s)
        self._lock = threading.Lock()
        self._admitted = 0
        self._preparing = 0
        self._closed = False
        self._idle = threading.Condition(self._lock)
        self._running: dict[int, tuple[str, float]] = {}  # worker stages: id -> (name, start)
        self._stop_event: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="orbitgrasp-worker")
        self.batcher = Batcher(
            self._forward,
            max_size=batch_max_size,
            max_neighbourhoods=batch_max_neighbourhoods,
            max_delay_s=batch_max_delay_s,
            pending=lambda: self._preparing,
            on_batch=self._record_batch,
        )

    @classmethod
    def from_settings(cls, detector: Detector, card: dict[str, Any], settings: Settings,
                      *, metrics: Metrics | None = None) -> Predictor:
        """The predictor that ``settings`` describe (the HTTP app and the Ray replicas build it so).

        It also applies the settings' compute threads (:meth:`Settings.compute_threads`): the
        detector's ``forward_workers`` and, where set, torch's intra-op threads (process-wide);
        its card (``/v1/model``) gains both.
        """
        import torch

        workers, threads = settings.compute_threads()
        if threads is not None:
            torch.set_num_threads(threads)
        detector.forward_workers = workers
        return cls(
            detector,
            {**card, "forward_workers": workers, "torch_threads": torch.get_num_threads()},
            metrics=metrics,
            batch_max_size=settings.batch_max_size,
            batch_max_neighbourhoods=settings.batch_max_neighbourhoods,
            batch_max_delay_s=settings.batch_max_delay_ms / 1000.0,
            queue_size=settings.queue_size,
            retry_after_s=settings.retry_after_s,
            workers=settings.prepare_workers,
            request_timeout_s=settings.request_timeout_s,
            default_workspace=settings.default_workspace(),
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

    # ------------------------------------------------------------------ health
    def problems(self) -> list[str]:
        """Why the predictor cannot serve now; empty when it can."""
        out = []
        if self._closed:
            out.append("the service is shutting down")
        if not self.batcher.alive:
            failure = self.batcher.failure
            out.append("the batcher's thread has stopped" + (f" ({failure!r})" if failure is not None else ""))
        forward = self.batcher.forward_seconds()
        if forward > self.stall_after_s:
            out.append(f"a network forward has run {forward:.0f} s (stall_after_s = {self.stall_after_s:g})")
        now = time.perf_counter()
        with self._lock:
            running = list(self._running.values())
        for name, started in running:
            if now - started > self.stall_after_s:
                out.append(f"a {name} stage has run {now - started:.0f} s (stall_after_s = {self.stall_after_s:g})")
        return out

    # ------------------------------------------------------------------ admission
    def admit(self) -> Ticket:
        """A slot for one request, or ``Overloaded`` / 503 (closing, batcher dead)."""
        with self._lock:
            if self._closed:
                raise _shutting_down(self.retry_after_s)
            if not self.batcher.alive:
                raise ServiceError(503, "the predictor is not running (its batcher thread has stopped)",
                                   headers={"Retry-After": str(self.retry_after_s)})
            if self._admitted >= self.queue_size:
                self.metrics.rejected.labels("overload").inc()
                raise Overloaded(self.queue_size, self.retry_after_s)
            self._admitted += 1
            self.metrics.queue_depth.set(self._admitted)
        return Ticket(self._release)

    def _release(self) -> None:
        with self._lock:
            self._admitted -= 1
            self.metrics.queue_depth.set(self._admitted)
            if self._admitted == 0:
                self._idle.notify_all()

    @property
    def depth(self) -> int:
        """Requests admitted and not finished (abandoned ones until their running stage ends)."""
        return self._admitted

    # ------------------------------------------------------------------ stages
    def _staged(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def run(*args: Any) -> Any:
            key = id(run)
            with self._lock:
                self._running[key] = (name, time.perf_counter())
            try:
                return fn(*args)
            finally:
                with self._lock:
                    self._running.pop(key, None)

        return run

    def _submit(self, ticket: Ticket, name: str, fn: Callable[..., Any], *args: Any) -> asyncio.Future:
        try:
            future = self._pool.submit(self._staged(name, fn), *args)
        except RuntimeError:  # the pool has been shut down
            raise _shutting_down(self.retry_after_s) from None
        return asyncio.wrap_future(ticket.track(future))

    def _prepare(self, call: DetectCall) -> tuple[Prepared, DetectionConfig, float]:
        started = time.perf_counter()
        kwargs, config = model_arguments(call, self.card.get("gripper", "panda"), self.default_workspace)
        try:
            return self.detector.prepare(call.points, **kwargs), config, started
        except EmptyCloudError:
            ws = self.default_workspace
            if ws is None or call.options.workspace is not None or ws.contains(call.points).any():
                raise
            raise EmptyCloudError(
                f"no point of the {call.points.shape[0]} sent lies inside the server's workspace "
                f"(lower {ws.lower}, upper {ws.upper}: the workspace setting); send a workspace to use another crop",
                field="workspace",
            ) from None

    def _end_preparing(self, _future: Future) -> None:
        with self._lock:
            self._preparing -= 1

    async def _pipeline(self, parse: Callable[[], DetectCall], ticket: Ticket) -> Outcome:
        call = await self._submit(ticket, "parse", parse)
        parsed = time.perf_counter()
        with self._lock:
            self._preparing += 1
        try:
            future = self._pool.submit(self._staged("prepare", self._prepare), call)
        except RuntimeError:
            self._end_preparing(None)  # type: ignore[arg-type]
            raise _shutting_down(self.retry_after_s) from None
        future.add_done_callback(self._end_preparing)  # also when cancelled before it ran
        prepared, config, started = await asyncio.wrap_future(ticket.track(future))
        try:
            batched = self.batcher.submit(prepared.hoods, prepared.num_neighbourhoods)
        except BatcherClosed as exc:
            raise ServiceError(503, f"the predictor is not running: {exc}",
                               headers={"Retry-After": str(self.retry_after_s)}) from None
        coefficients, info = await asyncio.wrap_future(ticket.track(batched))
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

        detection, finish_wait = await self._submit(ticket, "finish", finish)
        # Waiting for a worker thread (before prepare and finish) and for the network.
        queued = (started - parsed) + info.queued_seconds + finish_wait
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
            call=call,
        )

    # ------------------------------------------------------------------ the path
    async def detect(self, call: DetectCall, *, timeout_s: float | None = None) -> Outcome:
        """Run ``call`` through the pipeline (see :meth:`detect_request`)."""
        return await self.detect_request(lambda: call, timeout_s=timeout_s)

    async def detect_request(
        self, parse: Callable[[], DetectCall], *, timeout_s: float | None = None, timeout_source: str = "timeout"
    ) -> Outcome:
        """Admit, parse (``parse()`` on a worker thread), prepare, predict, finish.

        Args:
            parse: builds the :class:`DetectCall` (decoding and validating the body); its
                4xx errors come back as they are.
            timeout_s: the caller's deadline in seconds from now; the predictor's
                ``request_timeout_s`` applies when it is ``None`` or longer.
            timeout_source: what set ``timeout_s`` (named in the 503).

        Raises:
            Overloaded: the queue is full. ServiceError: 503 when closing, at the drain
            deadline, or :class:`DeadlineExceeded`; the parser's and the model's errors.
        """
        if timeout_s is None or timeout_s >= self.request_timeout_s:
            budget, source = self.request_timeout_s, "request_timeout_s"
        else:
            budget, source = max(float(timeout_s), 0.0), timeout_source
        ticket = self.admit()
        stop = self._stop_waiter()
        task = asyncio.ensure_future(self._pipeline(parse, ticket))
        try:
            done, _ = await asyncio.wait({task, stop}, timeout=budget, return_when=asyncio.FIRST_COMPLETED)
        except BaseException:  # the caller was cancelled: abandon the pipeline
            task.cancel()
            raise
        finally:
            stop.cancel()
            if not task.done():
                task.cancel()
                task.add_done_callback(_retrieve)
            ticket.close()
        if task in done:
            return task.result()
        if stop in done:
            self.metrics.rejected.labels("shutdown").inc()
            raise _shutting_down(self.retry_after_s)
        self.metrics.rejected.labels("deadline").inc()
        raise DeadlineExceeded(budget, source, self.retry_after_s)

    def _stop_waiter(self) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        if self._stop_event is None:
            self._loop, self._stop_event = loop, asyncio.Event()
        if self._loop is not loop:  # another loop (Ray Serve's): no drain deadline there
            return loop.create_future()
        return asyncio.ensure_future(self._stop_event.wait())

    # ------------------------------------------------------------------ shutdown
    def begin_shutdown(self, drain_s: float) -> None:
        """Refuse new requests; answer those still running after ``drain_s`` with a 503.

        Call on the event loop that serves the requests (or from any thread: the drain
        deadline is then set on that loop).
        """
        with self._lock:
            self._closed = True
        loop, event = self._loop, self._stop_event
        if loop is None or event is None or loop.is_closed():
            return
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if running is loop:
            loop.call_later(max(drain_s, 0.0), event.set)
        else:
            loop.call_soon_threadsafe(loop.call_later, max(drain_s, 0.0), event.set)

    def close(self, timeout: float = 30.0) -> None:
        """Refuse new requests, let admitted ones finish (up to ``timeout``), stop the threads."""
        deadline = time.monotonic() + timeout
        with self._lock:
            self._closed = True
            while self._admitted and time.monotonic() < deadline:
                self._idle.wait(max(deadline - time.monotonic(), 0.0))
            left = self._admitted
        if left:
            log.warning("closing with %d requests' stages still running", left)
        self.batcher.close(timeout=max(deadline - time.monotonic(), 0.0))
        self._pool.shutdown(wait=False, cancel_futures=True)


def _retrieve(task: asyncio.Future) -> None:
    """Read an abandoned pipeline's outcome so that asyncio does not log it as lost."""
    if not task.cancelled():
        task.exception()
