"""The dynamic batcher on its own: merging, the held-back item, the per-item retry,
cancellation, a failing loop, and close. ``run`` is a plain function here (the network
is not needed to test the scheduling)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future

import pytest

from orbitgrasp.service.batcher import Batcher, BatcherClosed


class Recorder:
    """``run``: records each batch's payloads; blocks while ``gate`` is clear."""

    def __init__(self, fail_on=None):
        self.batches: list[list] = []
        self.gate = threading.Event()
        self.gate.set()
        self.started = threading.Event()
        self.fail_on = fail_on

    def __call__(self, payloads):
        self.batches.append(list(payloads))
        self.started.set()
        assert self.gate.wait(10)
        if self.fail_on is not None and self.fail_on in payloads:
            raise ValueError(f"bad payload {self.fail_on}")
        return [p * 10 for p in payloads]


def result(future: Future):
    return future.result(timeout=10)[0]


def test_items_that_queue_during_a_forward_share_the_next_one():
    run = Recorder()
    b = Batcher(run, max_size=8, max_neighbourhoods=100, max_delay_s=0.0)
    try:
        run.gate.clear()
        first = b.submit(1, 1)
        assert run.started.wait(5)
        rest = [b.submit(i, 1) for i in (2, 3, 4)]
        run.gate.set()
        assert [result(f) for f in (first, *rest)] == [10, 20, 30, 40]
        assert run.batches == [[1], [2, 3, 4]]
        info = rest[0].result()[1]
        assert info.requests == 3 and info.neighbourhoods == 3
    finally:
        b.close(5)


def test_limits_split_batches_and_the_held_back_item_runs_next():
    run = Recorder()
    b = Batcher(run, max_size=2, max_neighbourhoods=5, max_delay_s=0.0)
    try:
        run.gate.clear()
        blocker = b.submit(0, 1)
        assert run.started.wait(5)
        futures = [b.submit(1, 2), b.submit(2, 2), b.submit(3, 4), b.submit(4, 1), b.submit(5, 9)]
        run.gate.set()
        assert [result(f) for f in (blocker, *futures)] == [0, 10, 20, 30, 40, 50]
        # 1+2 fill max_size; 3 (4 hoods) and 4 (1 hood) fit 5; 5 (9 hoods) exceeds it and runs alone.
        assert run.batches == [[0], [1, 2], [3, 4], [5]]
    finally:
        b.close(5)


def test_a_failed_merged_forward_is_retried_item_by_item():
    run = Recorder(fail_on=2)
    b = Batcher(run, max_size=8, max_neighbourhoods=100, max_delay_s=0.0)
    try:
        run.gate.clear()
        blocker = b.submit(0, 1)
        assert run.started.wait(5)
        good, bad, other = b.submit(1, 1), b.submit(2, 1), b.submit(3, 1)
        run.gate.set()
        assert result(blocker) == 0 and result(good) == 10 and result(other) == 30
        with pytest.raises(ValueError, match="bad payload 2"):
            bad.result(timeout=10)
        assert run.batches[1] == [1, 2, 3] and run.batches[2:] == [[1], [2], [3]]
        assert b.alive
    finally:
        b.close(5)


def test_a_cancelled_item_never_reaches_a_forward_and_the_loop_goes_on():
    run = Recorder()
    b = Batcher(run, max_size=8, max_neighbourhoods=100, max_delay_s=0.0)
    try:
        run.gate.clear()
        blocker = b.submit(0, 1)
        assert run.started.wait(5)
        doomed, kept = b.submit(1, 1), b.submit(2, 1)
        assert doomed.cancel()  # still queued: cancellable
        run.gate.set()
        assert result(blocker) == 0 and result(kept) == 20
        assert all(1 not in batch for batch in run.batches)
        assert result(b.submit(3, 1)) == 30
        assert b.alive
    finally:
        b.close(5)


def test_an_item_taken_by_the_batcher_can_no_longer_be_cancelled():
    run = Recorder()
    b = Batcher(run, max_size=8, max_neighbourhoods=100, max_delay_s=0.0)
    try:
        run.gate.clear()
        running = b.submit(1, 1)
        assert run.started.wait(5)
        assert not running.cancel()  # in the forward: its result will be delivered
        run.gate.set()
        assert result(running) == 10 and b.alive
    finally:
        b.close(5)


def test_a_future_settled_by_someone_else_does_not_stop_the_thread():
    run = Recorder()
    b = Batcher(run, max_size=8, max_neighbourhoods=100, max_delay_s=0.0)
    try:
        run.gate.clear()
        first = b.submit(1, 1)
        assert run.started.wait(5)
        first.set_exception(RuntimeError("settled elsewhere"))  # set_result would raise InvalidStateError
        run.gate.set()
        assert result(b.submit(2, 1)) == 20 and b.alive
    finally:
        b.close(5)


def test_failing_callbacks_do_not_fail_requests():
    def on_batch(_info):
        raise RuntimeError("metrics down")

    def pending():
        raise RuntimeError("counter down")

    b = Batcher(lambda p: [x + 1 for x in p], max_size=4, max_neighbourhoods=10, max_delay_s=0.05,
                pending=pending, on_batch=on_batch)
    try:
        assert result(b.submit(1, 1)) == 2 and result(b.submit(5, 1)) == 6
        assert b.alive
    finally:
        b.close(5)


class Fatal(BaseException):
    """Something no ``except Exception`` catches (as an interpreter-level failure would)."""


def test_a_dead_thread_fails_waiting_items_and_refuses_new_ones():
    gate = threading.Event()

    def run(payloads):
        assert gate.wait(10)
        if 1 in payloads:
            raise Fatal("the loop dies")
        return payloads

    b = Batcher(run, max_size=1, max_neighbourhoods=10, max_delay_s=0.0)
    dying, waiting = b.submit(1, 1), b.submit(2, 1)
    gate.set()
    for future in (dying, waiting):  # the one in the forward and the one queued: both answered
        with pytest.raises(BatcherClosed):
            future.result(timeout=10)
    deadline = time.monotonic() + 5
    while b.alive and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not b.alive and isinstance(b.failure, Fatal)
    with pytest.raises(BatcherClosed, match="stopped"):
        b.submit(3, 1)


def test_close_finishes_queued_items_then_refuses_work():
    run = Recorder()
    b = Batcher(run, max_size=1, max_neighbourhoods=10, max_delay_s=0.0)
    run.gate.clear()
    futures = [b.submit(i, 1) for i in range(3)]
    assert run.started.wait(5)
    closer = threading.Thread(target=b.close, args=(10,))
    closer.start()
    run.gate.set()
    closer.join(10)
    assert [result(f) for f in futures] == [0, 10, 20]
    assert not b.alive
    with pytest.raises(BatcherClosed, match="closed"):
        b.submit(9, 1)


def test_forward_seconds_reports_the_running_forward():
    run = Recorder()
    b = Batcher(run, max_size=1, max_neighbourhoods=10, max_delay_s=0.0)
    try:
        assert b.forward_seconds() == 0.0
        run.gate.clear()
        f = b.submit(1, 1)
        assert run.started.wait(5)
        time.sleep(0.05)
        assert b.forward_seconds() >= 0.05
        run.gate.set()
        result(f)
        assert b.forward_seconds() == 0.0
    finally:
        b.close(5)
