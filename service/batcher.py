"""The dynamic batcher: concurrent requests' neighbourhoods merged into one network forward.

One thread owns the network. It takes the oldest waiting item, then adds waiting items
(oldest first) while the batch holds fewer than ``max_size`` items and
``max_neighbourhoods`` neighbourhoods; while the queue is empty but requests are still
being preprocessed (``pending()``, supplied by the predictor) it waits for them, at most
``max_delay_s`` after the oldest item arrived. With nothing else on its way it runs at
once, so a lone request pays no batching delay. While a forward runs, new items queue up
and form the next batch.

If a merged forward fails, each item is run alone, so one bad input cannot fail the
others; each caller then gets its own result or its own exception.

Cancellation: an item whose future was cancelled before the batcher took it is skipped
(it never reaches a forward); once taken (``Future.set_running_or_notify_cancel``) it can
no longer be cancelled, and its result is delivered or dropped. Nothing an item does can
stop the thread: a failure outside the forward fails that batch's futures and the loop
goes on. Should the loop itself end unexpectedly, :attr:`Batcher.alive` turns false,
every waiting future gets :class:`BatcherClosed`, and :meth:`submit` refuses work, so a
caller never waits on a dead thread.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field
from typing import Any

__all__ = ["BatchInfo", "Batcher", "BatcherClosed"]

log = logging.getLogger("orbitgrasp.service.batcher")


class BatcherClosed(RuntimeError):
    """The batcher no longer takes work (the service is shutting down, or its thread died)."""


@dataclass(frozen=True)
class BatchInfo:
    """What a caller learns about the forward its item was part of."""

    requests: int
    neighbourhoods: int
    seconds: float
    queued_seconds: float


@dataclass
class _Item:
    payload: Any
    size: int
    future: Future
    enqueued: float = field(default_factory=time.perf_counter)


_STOP = object()


def _deliver(future: Future, result: Any = None, exc: BaseException | None = None) -> None:
    """Set a future's outcome unless it already has one (a cancelled or failed caller)."""
    try:
        if exc is None:
            future.set_result(result)
        else:
            future.set_exception(exc)
    except InvalidStateError:
        pass


class Batcher:
    """Runs ``run(payloads) -> results`` (one result per payload, same order) on merged batches.

    Args:
        run: the batched computation (the network forward over several clouds).
        max_size: most items per batch.
        max_neighbourhoods: most summed ``size`` per batch (an item larger than this
            runs alone).
        max_delay_s: longest wait for items still on their way.
        pending: number of items on their way (being preprocessed); ``None``: never wait.
        on_batch: called after each forward with its :class:`BatchInfo` (metrics).
    """

    def __init__(
        self,
        run: Callable[[Sequence[Any]], Sequence[Any]],
        *,
        max_size: int,
        max_neighbourhoods: int,
        max_delay_s: float,
        pending: Callable[[], int] | None = None,
        on_batch: Callable[[BatchInfo], None] | None = None,
        name: str = "orbitgrasp-batcher",
    ) -> None:
        if max_size < 1 or max_neighbourhoods < 1 or max_delay_s < 0:
            raise ValueError("max_size and max_neighbourhoods must be >= 1, max_delay_s >= 0")
        self._run = run
        self.max_size = max_size
        self.max_neighbourhoods = max_neighbourhoods
        self.max_delay_s = max_delay_s
        self._pending = pending or (lambda: 0)
        self._on_batch = on_batch
        self._queue: queue.Queue = queue.Queue()
        self._carry: _Item | None = None
        self._closed = False
        self._failure: BaseException | None = None
        self._forward_started: float | None = None
        self._current: list[_Item] = []  # the batch being collected or run
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ public
    def submit(self, payload: Any, size: int) -> Future:
        """Queue ``payload`` (``size`` neighbourhoods); the future gets ``(result, BatchInfo)``.

        Cancelling the future before the batcher takes it keeps it out of every forward.

        Raises:
            BatcherClosed: after :meth:`close`, or when the batcher's thread has died.
        """
        with self._lock:
            if self._failure is not None:
                raise BatcherClosed(f"the batcher's thread has stopped ({self._failure!r})")
            if self._closed:
                raise BatcherClosed("the batcher is closed")
            if not self._thread.is_alive():
                raise BatcherClosed("the batcher's thread has stopped")
            item = _Item(payload, max(int(size), 1), Future())
            self._queue.put(item)
        return item.future

    def depth(self) -> int:
        """Items waiting for a forward (not counting the one running)."""
        return self._queue.qsize() + (self._carry is not None)

    @property
    def alive(self) -> bool:
        """Whether the thread runs and takes work (false once it has died or been closed and finished)."""
        return self._thread.is_alive() and self._failure is None

    @property
    def failure(self) -> BaseException | None:
        """The exception that ended the loop, if it ended unexpectedly."""
        return self._failure

    def forward_seconds(self) -> float:
        """How long the forward now running has run (0 when none is)."""
        started = self._forward_started
        return 0.0 if started is None else time.perf_counter() - started

    def close(self, timeout: float | None = None) -> None:
        """Finish every queued item, then stop the thread (waits at most ``timeout``)."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._queue.put(_STOP)
        self._thread.join(timeout)

    # ------------------------------------------------------------------ loop
    def _next(self, timeout: float | None) -> Any:
        """The next live item (or ``_STOP``); cancelled items are dropped here, never run."""
        while True:
            if self._carry is not None:
                item, self._carry = self._carry, None
                return item
            if timeout is None:
                item = self._queue.get()
            elif timeout <= 0:
                item = self._queue.get_nowait()
            else:
                item = self._queue.get(timeout=timeout)
            if item is _STOP or item.future.set_running_or_notify_cancel():
                return item

    def _collect(self, first: _Item) -> tuple[list[_Item], bool]:
        batch, total, stop = [first], first.size, False
        deadline = first.enqueued + self.max_delay_s
        while len(batch) < self.max_size:
            try:
                item = self._next(0)
            except queue.Empty:
                wait = deadline - time.perf_counter()
                if wait <= 0 or self._pending_count() == 0:
                    break
                try:
                    item = self._next(min(wait, 0.002))
                except queue.Empty:
                    continue
            if item is _STOP:
                stop = True
                break
            if total + item.size > self.max_neighbourhoods:
                self._carry = item
                break
            batch.append(item)
            total += item.size
        return batch, stop

    def _pending_count(self) -> int:
        try:
            return int(self._pending())
        except Exception:  # a broken callback must not lose the batch being collected
            log.exception("the pending() callback failed")
            return 0

    def _main(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # the loop must not end silently: fail what waits
            self._failure = exc
            log.exception("the batcher's thread stopped")
            self._fail_waiting(BatcherClosed(f"the batcher's thread stopped: {exc!r}"))

    def _fail_waiting(self, exc: BaseException) -> None:
        with self._lock:
            self._closed = True
        for item in self._current:  # taken already: cannot be cancelled, must be answered
            _deliver(item.future, exc=exc)
        items = [self._carry] if self._carry is not None else []
        self._carry = None
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                items.append(item)
        for item in items:
            if item.future.set_running_or_notify_cancel():
                _deliver(item.future, exc=exc)

    def _loop(self) -> None:
        stop = False
        while not stop:
            first = self._next(None)
            if first is _STOP:
                break
            self._current = [first]
            try:
                batch, stop = self._collect(first)
                self._current = batch
                self._execute(batch)
            except Exception as exc:  # a bug outside the forward: this batch fails, the loop goes on
                log.exception("a batch of %d requests failed outside the forward", len(self._current))
                for item in self._current:
                    _deliver(item.future, exc=exc)
            self._current = []
        while self._carry is not None:  # an item held back when the stop arrived
            item, self._carry = self._carry, None
            self._current = [item]
            self._execute([item])
            self._current = []

    def _execute(self, batch: list[_Item]) -> None:
        start = time.perf_counter()
        self._forward_started = start
        try:
            results = self._run([item.payload for item in batch])
            if len(results) != len(batch):
                raise RuntimeError(f"batched run returned {len(results)} results for {len(batch)} items")
        except Exception as exc:
            if len(batch) == 1:
                _deliver(batch[0].future, exc=exc)
                return
            log.warning("a merged forward of %d requests failed (%s); running them one by one", len(batch), exc)
            for item in batch:
                self._execute([item])
            return
        finally:
            self._forward_started = None
        seconds = time.perf_counter() - start
        info = BatchInfo(
            requests=len(batch),
            neighbourhoods=sum(item.size for item in batch),
            seconds=seconds,
            queued_seconds=start - batch[0].enqueued,
        )
        if self._on_batch is not None:
            try:
                self._on_batch(info)
            except Exception:  # metrics must never fail a request
                log.exception("batch callback failed")
        for item, result in zip(batch, results):
            item_info = BatchInfo(info.requests, info.neighbourhoods, seconds, start - item.enqueued)
            _deliver(item.future, (result, item_info))
