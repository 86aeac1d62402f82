"""The benchmark's protocol: paired rounds, validation seeds apart from data generation's,
resume after a kill, results independent of the worker count, planner errors that do not
end the benchmark, and the paired comparison of folders. Real PyBullet rounds with the
geometric baseline; stand-in planners only where a test needs a planner to misbehave."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orbitgrasp.simulator import benchmark as bench_module
from orbitgrasp.simulator.benchmark import (
    BenchmarkConfig,
    RoundContext,
    round_rng,
    run_benchmark,
    run_round,
)
from orbitgrasp.simulator.bullet import World
from orbitgrasp.simulator.compare import compare_main, load, paired_difference
from orbitgrasp.simulator.plan_types import PlanResult, empty_grasps
from orbitgrasp.simulator.planners import make_planner

FILES = ("rounds.csv", "grasps.csv")


class Recording:
    """Wraps a planner: records the cloud and camera of every call."""

    def __init__(self, inner=None):
        self.inner = inner
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def plan(self, points, camera_position, *, table_height):
        self.calls.append((np.array(points), np.array(camera_position)))
        if self.inner is None:
            return PlanResult(empty_grasps(), {}, {})
        return self.inner.plan(points, camera_position, table_height=table_height)


def test_every_planner_gets_the_same_scene_and_first_camera_in_a_round():
    config = BenchmarkConfig(scene="packed", rounds=2, seed=5)
    firsts = []
    for planner in (Recording(make_planner("baseline")), Recording(None)):
        with World() as world:
            b = RoundContext(config, world)
            for rnd in range(2):  # round 1 follows rounds that went differently
                before = len(planner.calls)
                run_round(b, planner, 0, rnd)
                firsts.append(planner.calls[before])
    (a0, a1, b0, b1) = firsts
    for x, y in ((a0, b0), (a1, b1)):
        np.testing.assert_array_equal(x[1], y[1])  # the camera
        np.testing.assert_array_equal(x[0], y[0])  # and what it saw (same scene, same noise)
    assert not np.array_equal(a0[1], a1[1])  # rounds differ from each other


def test_validation_seeds_never_meet_data_generation_seeds():
    """Datagen scene i draws from default_rng([seed, i]); the benchmark's streams carry a
    split word and a stream word: their first draws never coincide."""
    datagen = {tuple(np.random.default_rng([s, i]).integers(0, 2**62, 2)) for s in range(3) for i in range(20000)}
    for split in ("train", "test"):
        for seed in range(3):
            config = BenchmarkConfig(seed=seed, split=split)
            draws = {tuple(round_rng(config, run, rnd, stream).integers(0, 2**62, 2))
                     for run in range(5) for rnd in range(200) for stream in ("scene", "camera", "noise")}
            assert len(draws) == 5 * 200 * 3 and not draws & datagen
    a = round_rng(BenchmarkConfig(split="train"), 0, 0, "scene").random(4)
    b = round_rng(BenchmarkConfig(split="test"), 0, 0, "scene").random(4)
    assert not np.allclose(a, b)


def test_validation_rounds_use_the_training_objects(shared_objects):
    config = BenchmarkConfig(scene="pile", split="train", objects=str(shared_objects))
    with World() as world:
        names = {m.name for m in RoundContext(config, world).object_set.models}
    train = {p.stem for p in (shared_objects / "pile" / "train").glob("*.urdf")}
    assert names and names <= train


def _benchmark_cmd(out: Path, rounds: int, workers: int = 1) -> list[str]:
    return [sys.executable, "-m", "orbitgrasp", "benchmark", "--scene", "packed", "--rounds", str(rounds),
            "--seed", "2", "--planner", "baseline", "--workers", str(workers), "--out", str(out), "--no-progress"]


def _rows(path: Path) -> int:
    if not path.exists():
        return 0
    return max(0, sum(1 for _ in path.open()) - 1)


def test_a_killed_benchmark_resumes_to_the_files_of_an_unbroken_one(tmp_path):
    unbroken, broken = tmp_path / "unbroken", tmp_path / "broken"
    subprocess.run(_benchmark_cmd(unbroken, 3), check=True, capture_output=True, timeout=600)
    proc = subprocess.Popen(_benchmark_cmd(broken, 3), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while _rows(broken / "rounds.csv") < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = _rows(broken / "rounds.csv")
    assert 1 <= killed_at < 3, "the kill came too late to test a resume"
    subprocess.run(_benchmark_cmd(broken, 3), check=True, capture_output=True, timeout=600)
    for name in FILES:
        assert (broken / name).read_bytes() == (unbroken / name).read_bytes(), name
    assert json.loads((broken / "summary.json").read_text())["gsr"] == json.loads(
        (unbroken / "summary.json").read_text())["gsr"]


def test_results_do_not_depend_on_the_number_of_workers(tmp_path):
    config = BenchmarkConfig(scene="packed", rounds=2, runs=2, seed=7)
    one = run_benchmark(config, "baseline", out=tmp_path / "one", workers=1, progress=False)
    two = run_benchmark(config, "baseline", out=tmp_path / "two", workers=2, progress=False)
    for name in FILES:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
    assert (one.gsr, one.dr) == (two.gsr, two.dr)


def test_a_planner_that_raises_ends_its_round_and_the_benchmark_goes_on(tmp_path, monkeypatch):
    class Flaky:
        calls = 0

        def plan(self, points, camera_position, *, table_height):
            Flaky.calls += 1
            if Flaky.calls == 1:
                raise ConnectionError("the service went away")
            return PlanResult(empty_grasps(), {}, {})

    monkeypatch.setattr(bench_module, "make_planner", lambda *a, **k: Flaky())
    summary = run_benchmark(BenchmarkConfig(scene="packed", rounds=2, seed=1), "flaky", out=tmp_path,
                            progress=False)
    rounds = list(csv.DictReader((tmp_path / "rounds.csv").open()))
    assert [r["end"] for r in rounds] == ["planner_error", "no_grasp"]
    assert "ConnectionError: the service went away" in (tmp_path / "errors.log").read_text()
    assert summary.failure_reasons == {"no_grasp": 1, "planner_error": 1} and summary.attempts == 0


def test_compare_reports_rates_cis_and_the_paired_difference(tmp_path, capsys):
    config = BenchmarkConfig(scene="packed", rounds=2, seed=4)
    run_benchmark(config, "baseline", out=tmp_path / "base", progress=False)
    run_benchmark(config, "baseline", out=tmp_path / "again", progress=False)
    a, b = load(tmp_path / "base"), load(tmp_path / "again")
    same = paired_difference(a, b)
    assert same["rounds"] == 2 and same["gsr"] == 0.0 and same["gsr_ci"] == [0.0, 0.0]
    assert compare_main([str(tmp_path / "base"), str(tmp_path / "again"), "--png", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    assert "GSR" in out and "paired differences" in out and "attempts per outcome" in out
    assert (tmp_path / "c.png").stat().st_size > 1000
    assert compare_main([str(tmp_path / "base"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    p = rep["planners"][0]
    assert p["rounds"] == 2 and p["gsr_ci"][0] <= p["gsr"][0] <= p["gsr_ci"][1]
    # calibration: every attempt in one quality bin, the rate of each bin a fraction of it
    bins = p["calibration"]
    assert sum(b["attempts"] for b in bins) == p["attempts"] > 0
    assert all(0.0 <= b["success"] <= 1.0 for b in bins if b["attempts"])
    hits = sum(round(b["success"] * b["attempts"]) for b in bins if b["attempts"])
    assert hits == p["outcomes"].get("success", 0)
    assert compare_main([str(tmp_path / "base"), str(tmp_path / "again"), "--markdown"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [ln for ln in lines if ln.startswith("| base") or ln.startswith("| again")]
    assert lines[0].startswith("| planner | runs x rounds |") and len(rows) == 4  # rates, calibration
    assert f"| 1 x 2 | {100 * p['gsr'][0]:.1f} ± – [" in rows[0]  # no std over one run
    assert any(ln.startswith("- base") and "GSR +0.0 [+0.0, +0.0]" in ln for ln in lines)
    assert any(ln.startswith("| planner | [0, 0.5) | [0.5, 0.8) |") for ln in lines) and "Success rate % by predicted quality" in " ".join(lines)
    assert compare_main([str(tmp_path / "base"), str(tmp_path / "again"), "--markdown", "--names", "one,two"]) == 0
    assert "- one − two (2 rounds)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        compare_main([str(tmp_path / "base"), "--names", "one,two"])
    # --card: the same figures, in percent, into benchmark.SECTION.SCENE; the rest stays
    card = tmp_path / "card.json"
    card.write_text(json.dumps({"name": "m", "benchmark": {"test": {"protocol": "text", "pile": {"x": 1}}}}))
    with pytest.raises(SystemExit):  # the card's keys come from --names
        compare_main([str(tmp_path / "base"), "--card", str(card), "--section", "test"])
    assert compare_main([str(tmp_path / "base"), str(tmp_path / "again"), "--names", "one,two",
                         "--card", str(card), "--section", "test"]) == 0
    written = json.loads(card.read_text())
    assert written["name"] == "m" and written["benchmark"]["test"]["protocol"] == "text"
    assert written["benchmark"]["test"]["pile"] == {"x": 1}
    packed = written["benchmark"]["test"]["packed"]
    assert set(packed) == {"one", "two", "one_minus_two"}
    assert packed["one"]["gsr"] == round(100 * p["gsr"][0], 1) and "gsr_std" not in packed["one"]  # one run
    assert packed["one"]["rounds"] == 2 and packed["one_minus_two"]["gsr_ci"] == [0.0, 0.0]


class PoseRecording(Recording):
    """Records, at the first call, the pose of every body in the world (the scene as planned on)."""

    def __init__(self, world):
        super().__init__(None)
        self.world, self.poses = world, None

    def plan(self, points, camera_position, *, table_height):
        if self.poses is None:
            self.poses = np.stack([self.world.link_pose(b) for b in self.world.bodies()])
        return super().plan(points, camera_position, table_height=table_height)


def test_other_perception_settings_share_the_scenes_and_compare_pairs_them(tmp_path, capsys):
    """Multi-view, the VGN protocol and another noise level see the same scene in a round
    as single view, so ``compare`` pairs them by scene and names what differs."""
    from dataclasses import replace

    base = BenchmarkConfig(scene="packed", rounds=1, seed=4)
    others = [replace(base, view="multi"), replace(base, protocol="vgn"), replace(base, noise_std=0.001)]
    scenes = []
    for config in [base, *others]:
        with World() as world:
            planner = PoseRecording(world)
            run_round(RoundContext(config, world), planner, 0, 0)
            scenes.append(planner.poses)
    for other in scenes[1:]:
        np.testing.assert_array_equal(other, scenes[0])
    run_benchmark(base, "baseline", out=tmp_path / "single", progress=False)
    run_benchmark(others[0], "baseline", out=tmp_path / "multi", progress=False)
    run_benchmark(replace(base, seed=5), "baseline", out=tmp_path / "seed5", progress=False)
    folders = [str(tmp_path / n) for n in ("multi", "single", "seed5")]
    assert compare_main([*folders, "--json"]) == 0
    pairs = {(e["a"].split()[0], e["b"].split()[0]): e for e in json.loads(capsys.readouterr().out)["pairs"]}
    assert pairs["multi", "single"]["paired"] and pairs["multi", "single"]["differs"] == {"view": ["multi", "single"]}
    assert pairs["multi", "single"]["rounds"] == 1
    assert not pairs["multi", "seed5"]["paired"] and not pairs["single", "seed5"]["paired"]  # other scenes
    assert compare_main([*folders[:2], "--markdown", "--names", "multi,single"]) == 0
    assert "- multi − single (1 rounds; same scenes, view: multi vs single): GSR" in capsys.readouterr().out


def test_an_out_folder_of_other_settings_is_refused(tmp_path):
    run_benchmark(BenchmarkConfig(scene="packed", rounds=1, seed=4), "baseline", out=tmp_path, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        run_benchmark(BenchmarkConfig(scene="packed", rounds=1, seed=5), "baseline", out=tmp_path, progress=False)


def test_results_of_another_render_revision_are_neither_resumed_nor_paired(tmp_path, capsys):
    """Folders from before every body was drawn at its own scale (no ``render_revision``
    in config.json: revision 1) show other scenes: no resume into them, no paired difference."""
    from orbitgrasp.simulator.bullet import RENDER_REVISION

    config = BenchmarkConfig(scene="packed", rounds=1, seed=4)
    for name in ("old", "new"):
        run_benchmark(config, "baseline", out=tmp_path / name, progress=False)
    record = json.loads((tmp_path / "new" / "config.json").read_text())
    assert record["render_revision"] == RENDER_REVISION
    del record["render_revision"]
    (tmp_path / "old" / "config.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match="render revision 1"):
        run_benchmark(config, "baseline", out=tmp_path / "old", progress=False)
    assert load(tmp_path / "old").benchmark["render_revision"] == 1
    assert compare_main([str(tmp_path / "old"), str(tmp_path / "new")]) == 0
    assert "not the same scenes" in capsys.readouterr().out
