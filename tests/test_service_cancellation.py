"""A request abandoned at any stage of the predictor (queued, being parsed or prepared, in
the forward, being finished) stops there: no later stage of it runs, its admission slot
is held until the stage it was in ends, and the predictor goes on serving. Deadlines,
the shutdown drain and the stall report ride on the same mechanism.

The real default model runs the pipeline; each stage is gated by an event so that a test
can cancel while that stage runs.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter

import numpy as np
import pytest

from orbitgrasp.model.default import load_detector
from orbitgrasp.model.synthetic import synthetic_depth_scene
from orbitgrasp.service.core import DetectCall
from orbitgrasp.service.errors import DeadlineExceeded, ServiceError
from orbitgrasp.service.predictor import Predictor
from orbitgrasp.service.schemas import GraspOptions

STAGES = ("parse", "prepare", "predict", "finish")


class Gated:
    """The detector, with each stage waiting for its gate (all open by default)."""

    def __init__(self, detector):
        self.detector = detector
        self.gates = {s: threading.Event() for s in STAGES}
        self.entered = {s: threading.Event() for s in STAGES}
        self.calls: Counter = Counter()
        for gate in self.gates.values():
            gate.set()

    def enter(self, stage: str) -> None:
        self.calls[stage] += 1
        self.entered[stage].set()
        assert self.gates[stage].wait(60), f"{stage} gate never opened"

    def prepare(self, *args, **kwargs):
        self.enter("prepare")
        return self.detector.prepare(*args, **kwargs)

    def predict(self, hoods):
        self.enter("predict")
        return self.detector.predict(hoods)

    def finish(self, *args, **kwargs):
        self.enter("finish")
        return self.detector.finish(*args, **kwargs)


@pytest.fixture(scope="module")
def detector():
    return load_detector(None)[0]


@pytest.fixture(scope="module")
def call():
    scene = synthetic_depth_scene(seed=3)
    points = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:4000]].astype(np.float32)
    options = GraspOptions(num_centers=2, min_quality=0.0, top_k=5, table_height=float(scene.table_height),
                           camera_position=tuple(float(v) for v in scene.camera_position))
    return DetectCall(points, None, options)


def predictor_for(detector, **kwargs):
    gated = Gated(detector)
    return gated, Predictor(gated, {"name": "test"}, batch_max_delay_s=0.0, **kwargs)


def parser(gated: Gated, call: DetectCall):
    def parse() -> DetectCall:
        gated.enter("parse")
        return call

    return parse


async def wait_until(condition, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        await asyncio.sleep(0.005)


@pytest.mark.parametrize("stage", STAGES)
def test_a_request_cancelled_in_a_stage_runs_no_later_stage(detector, call, stage):
    gated, predictor = predictor_for(detector)

    async def scenario():
        gated.gates[stage].clear()
        task = asyncio.ensure_future(predictor.detect_request(parser(gated, call)))
        await wait_until(gated.entered[stage].is_set)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert predictor.depth == 1  # the stage still runs: its slot is still held
        gated.gates[stage].set()
        await wait_until(lambda: predictor.depth == 0)
        later = STAGES[STAGES.index(stage) + 1:]
        assert all(gated.calls[s] == 0 for s in later), gated.calls
        outcome = await predictor.detect(call)  # and the predictor goes on
        assert len(outcome.detection.grasps) > 0
        assert predictor.problems() == []

    try:
        asyncio.run(scenario())
    finally:
        predictor.close(5)


def test_a_request_cancelled_while_queued_for_the_network_never_reaches_a_forward(detector, call):
    gated, predictor = predictor_for(detector)

    async def scenario():
        gated.gates["predict"].clear()
        first = asyncio.ensure_future(predictor.detect(call))
        await wait_until(gated.entered["predict"].is_set)
        second = asyncio.ensure_future(predictor.detect(call))
        await wait_until(lambda: predictor.batcher.depth() == 1)  # prepared, waiting for the network
        second.cancel()
        with pytest.raises(asyncio.CancelledError):
            await second
        gated.gates["predict"].set()
        outcome = await first
        assert outcome.batch_requests == 1
        await wait_until(lambda: predictor.depth == 0)
        assert gated.calls["predict"] == 1 and gated.calls["finish"] == 1

    try:
        asyncio.run(scenario())
    finally:
        predictor.close(5)


def test_a_deadline_answers_503_and_keeps_the_slot_until_the_forward_ends(detector, call):
    gated, predictor = predictor_for(detector, request_timeout_s=30.0)

    async def scenario():
        gated.gates["predict"].clear()
        with pytest.raises(DeadlineExceeded) as info:
            await predictor.detect(call, timeout_s=0.2)
        err = info.value
        assert err.status == 503 and "0.2 s" in err.detail and err.headers["Retry-After"] == "1"
        assert predictor.depth == 1
        gated.gates["predict"].set()
        await wait_until(lambda: predictor.depth == 0)
        assert gated.calls["finish"] == 0

    try:
        asyncio.run(scenario())
    finally:
        predictor.close(5)


def test_the_service_deadline_applies_when_the_caller_asks_for_more(detector, call):
    gated, predictor = predictor_for(detector, request_timeout_s=0.2)

    async def scenario():
        gated.gates["prepare"].clear()
        with pytest.raises(DeadlineExceeded, match="request_timeout_s"):
            await predictor.detect(call, timeout_s=100.0)
        gated.gates["prepare"].set()
        await wait_until(lambda: predictor.depth == 0)

    try:
        asyncio.run(scenario())
    finally:
        predictor.close(5)


def test_the_shutdown_drain_answers_running_requests_with_503_and_refuses_new_ones(detector, call):
    gated, predictor = predictor_for(detector)

    async def scenario():
        gated.gates["predict"].clear()
        task = asyncio.ensure_future(predictor.detect(call))
        await wait_until(gated.entered["predict"].is_set)
        predictor.begin_shutdown(0.1)
        with pytest.raises(ServiceError) as info:
            await task
        assert info.value.status == 503 and "shutting down" in info.value.detail
        assert "Retry-After" in info.value.headers
        with pytest.raises(ServiceError, match="shutting down"):
            await predictor.detect(call)
        assert "the service is shutting down" in predictor.problems()
        gated.gates["predict"].set()
        await wait_until(lambda: predictor.depth == 0)

    try:
        asyncio.run(scenario())
    finally:
        predictor.close(5)


def test_a_stalled_forward_and_a_dead_batcher_are_reported(detector, call):
    gated, predictor = predictor_for(detector, stall_after_s=0.1)

    async def scenario():
        gated.gates["predict"].clear()
        task = asyncio.ensure_future(predictor.detect(call))
        await wait_until(gated.entered["predict"].is_set)
        await asyncio.sleep(0.2)
        assert any("forward has run" in p for p in predictor.problems())
        gated.gates["predict"].set()
        await task
        assert predictor.problems() == []

    try:
        asyncio.run(scenario())
        predictor.batcher.close(5)  # as if its thread had gone: the predictor says so and refuses work
        assert any("batcher" in p for p in predictor.problems())
        with pytest.raises(ServiceError) as info:
            asyncio.run(predictor.detect(call))
        assert info.value.status == 503
    finally:
        predictor.close(5)
