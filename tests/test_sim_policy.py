"""Grasp policies: which grasp is executed, and the new views a policy asks for, which are
``review`` rows and not attempts. A real PyBullet round with the geometric baseline."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest

from orbitgrasp.model.detection import Grasps
from orbitgrasp.simulator.benchmark import BenchmarkConfig, run_benchmark
from orbitgrasp.simulator.planners import make_planner
from orbitgrasp.simulator.policy import GraspPolicy


def _grasps(qualities, heights) -> Grasps:
    g = len(qualities)
    pos = np.zeros((g, 3))
    pos[:, 2] = heights
    return Grasps(positions=pos, rotations=np.tile(np.eye(3), (g, 1, 1)), widths=np.full(g, 0.08),
                  qualities=np.asarray(qualities, float), contacts=pos.copy(), normals=np.tile([1.0, 0, 0], (g, 1)),
                  scene_index=np.arange(g))


def test_best_executes_the_planners_first_grasp_and_never_looks_again():
    g = _grasps([0.6, 0.99], [0.05, 0.2])
    best = GraspPolicy()
    assert best.choose(g, "packed") == 0 and best.choose(g, "pile") == 0
    assert not best.wants_another_view(g, "pile", 0)


def test_reference_pile_takes_the_argmax_and_looks_again_below_095_at_most_twice():
    ref = GraspPolicy("reference")
    g = _grasps([0.6, 0.9, 0.7], [0.3, 0.05, 0.1])
    assert ref.choose(g, "pile") == 1
    assert [ref.wants_another_view(g, "pile", r) for r in range(3)] == [True, True, False]
    assert not ref.wants_another_view(_grasps([0.96], [0.1]), "pile", 0)
    assert not ref.wants_another_view(g, "packed", 0)  # packed never looks again


def test_reference_packed_prefers_confident_grasps_near_the_top():
    ref = GraspPolicy("reference")
    # above 0.98: indices 1 (z 0.10), 2 (z 0.155) and 3 (z 0.16): within 1 cm of the top, 2 is better than 3
    g = _grasps([0.97, 0.999, 0.995, 0.985, 0.5], [0.3, 0.10, 0.155, 0.16, 0.4])
    assert ref.choose(g, "packed") == 2
    # none above 0.98: the 0.95 tier decides (index 0 is highest among 0 and 1)
    assert ref.choose(_grasps([0.96, 0.97, 0.5], [0.2, 0.1, 0.3]), "packed") == 0
    # none above 0.95: all grasps, the highest TCP
    assert ref.choose(_grasps([0.6, 0.9, 0.7], [0.3, 0.05, 0.1]), "packed") == 0
    with pytest.raises(ValueError, match="policy"):
        GraspPolicy("greedy")


def plan_calls(rows: list[dict]) -> list[int | None]:
    """The plan call behind each ``grasps.csv`` row, in order: one per view, except the row
    right after an empty new view (quality 0), which acts on the earlier views and plans
    nothing (``None``)."""
    calls, c, after_empty = [], 0, False
    for r in rows:
        review = r["outcome"] == "review"
        if not review and after_empty:
            calls.append(None)
        else:
            calls.append(c)
            c += 1
        after_empty = review and float(r["quality"]) == 0.0
    return calls


class Unsure:
    """The baseline's grasps with every quality set to 0.9 (below the pile policy's 0.95).
    ``found``: per call, whether the baseline found any grasp (a view can see none)."""

    def __init__(self):
        self.inner, self.calls, self.found = make_planner("baseline"), 0, []
        self.name = "unsure"

    def plan(self, points, camera_position, *, table_height):
        self.calls += 1
        result = self.inner.plan(points, camera_position, table_height=table_height)
        self.found.append(len(result.grasps) > 0)
        result.grasps = replace(result.grasps, qualities=np.full(len(result.grasps), 0.9))
        return result


def test_a_new_view_is_a_review_row_not_an_attempt(tmp_path, monkeypatch):
    from orbitgrasp.simulator import benchmark as bench_module

    planner = Unsure()
    monkeypatch.setattr(bench_module, "make_planner", lambda *a, **k: planner)
    config = BenchmarkConfig(scene="pile", rounds=1, seed=3, policy="reference")
    summary = run_benchmark(config, "unsure", out=tmp_path, workers=1, progress=False)
    rows = list(csv.DictReader((tmp_path / "grasps.csv").open()))
    kinds = [r["outcome"] for r in rows]
    executed = [k for k in kinds if k not in ("review", "no_grasp")]
    assert executed and summary.attempts == len(executed)
    # before every executed grasp, exactly two new views (0.9 < 0.95 each time)
    i = 0
    for k in kinds:
        if k == "review":
            i += 1
        elif k != "no_grasp":
            assert i == 2, kinds
            i = 0
    calls = plan_calls(rows)
    assert planner.calls == sum(c is not None for c in calls)  # one plan per view
    # a review row carries its view's best quality: 0.9, or 0 where the view found nothing
    reviews = [(float(r["quality"]), planner.found[c]) for r, c in zip(rows, calls) if r["outcome"] == "review"]
    assert [q for q, _ in reviews] == pytest.approx([0.9 if found else 0.0 for _, found in reviews])
    assert any(found for _, found in reviews)


class Fading:
    """The baseline's grasps with qualities 0.9, 0.8, 0.7 on an attempt's successive views
    (or nothing on the second view, with ``empty_second``)."""

    def __init__(self, empty_second: bool = False):
        self.inner, self.calls, self.empty_second = make_planner("baseline"), 0, empty_second
        self.found: list[bool] = []  # per call: whether the baseline found any grasp
        self.name = "fading"

    def plan(self, points, camera_position, *, table_height):
        from orbitgrasp.simulator.plan_types import empty_grasps

        view = self.calls % 3
        self.calls += 1
        result = self.inner.plan(points, camera_position, table_height=table_height)
        self.found.append(len(result.grasps) > 0)
        if self.empty_second and view == 1:
            result.grasps = empty_grasps()
        else:
            result.grasps = replace(result.grasps, qualities=np.full(len(result.grasps), 0.9 - 0.1 * view))
        if self.empty_second and view == 1:
            self.calls += 1  # the next attempt starts afresh
        return result


@pytest.mark.parametrize("empty_second", [False, True])
def test_the_most_confident_view_is_acted_on_and_an_empty_view_falls_back(tmp_path, monkeypatch, empty_second):
    from orbitgrasp.simulator import benchmark as bench_module

    planner = Fading(empty_second)
    monkeypatch.setattr(bench_module, "make_planner", lambda *a, **k: planner)
    config = BenchmarkConfig(scene="pile", rounds=1, seed=3, policy="reference")
    summary = run_benchmark(config, "fading", out=tmp_path, workers=1, progress=False)
    rows = list(csv.DictReader((tmp_path / "grasps.csv").open()))
    executed = [r for r in rows if r["outcome"] not in ("review", "no_grasp")]
    assert executed and summary.attempts == len(executed)
    # every executed grasp is the first view's (0.9), not a later, less confident one
    assert all(float(r["quality"]) == pytest.approx(0.9) for r in executed)
    kinds = [r["outcome"] for r in rows]
    # per executed grasp: two review rows (the 0.9 view, then the 0.8 or the empty one) and the grasp
    assert len(rows) == 3 * len(executed) + kinds.count("no_grasp")
    calls = plan_calls(rows)
    assert len(planner.found) == sum(c is not None for c in calls)  # one plan per view
    # the second view: 0.8, or 0 where it is emptied or the baseline saw no grasp there
    second = [i for i, r in enumerate(rows) if r["outcome"] == "review"][1::2]
    assert len(second) == len(executed)
    assert [float(rows[i]["quality"]) for i in second] == pytest.approx(
        [0.8 if planner.found[calls[i]] and not empty_second else 0.0 for i in second]
    )
    assert empty_second or any(planner.found[calls[i]] for i in second)
    assert "no_grasp" not in kinds[:-1]  # an empty new view does not end the round
