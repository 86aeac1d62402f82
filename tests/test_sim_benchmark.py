"""The clutter-removal benchmark: metric arithmetic, and short real rounds with the baseline."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from orbitgrasp.model.collision import CollisionConfig
from orbitgrasp.model.detection import DetectionConfig
from orbitgrasp.simulator.baseline import BaselineConfig
from orbitgrasp.simulator.benchmark import (
    AttemptRecord,
    BenchmarkConfig,
    RoundRecord,
    RunResult,
    TimingRecord,
    run_benchmark,
    summarize,
)
from orbitgrasp.simulator.cli import benchmark_main


def _attempt(run: int, rnd: int, i: int, outcome: str) -> AttemptRecord:
    return AttemptRecord(run, rnd, i, outcome, 0.9, 10.0, 0.1, 0.1, 0.1, 0.08, "", 5, 100)


def test_gsr_and_dr_are_pooled_per_run_then_averaged() -> None:
    # Run 0: 2 rounds; 5 placed + 4 placed; 4 + 2 removed; 6 + 4 attempts.
    run0 = RunResult(
        0,
        [RoundRecord(0, 0, 5, 4, 6, 4, "failures"), RoundRecord(0, 1, 4, 2, 4, 2, "failures")],
        [_attempt(0, 0, i, "success" if i < 4 else "dropped") for i in range(6)]
        + [_attempt(0, 1, i, "success" if i < 2 else "collision_pregrasp") for i in range(4)],
    )
    # Run 1: one round, all 5 cleared in 5 attempts, then a "no_grasp" row that is not an attempt.
    run1 = RunResult(
        1,
        [RoundRecord(1, 0, 5, 5, 5, 5, "cleared")],
        [_attempt(1, 0, i, "success") for i in range(5)],
    )
    timing = [TimingRecord(0, 0, -1, 1.0), TimingRecord(0, 1, -1, 1.0), TimingRecord(1, 0, -1, 2.0),
              TimingRecord(1, 0, 0, 0.5)]  # attempt rows do not add to the round seconds
    s = summarize([run0, run1], BenchmarkConfig(rounds=2, runs=2), "baseline", timing)
    assert run0.gsr == pytest.approx(6 / 10) and run0.dr == pytest.approx(6 / 9)
    assert s.gsr["runs"] == pytest.approx([0.6, 1.0])
    assert s.gsr["mean"] == pytest.approx(0.8) and s.gsr["std"] == pytest.approx(0.2 * 2**0.5)  # sample std
    assert s.dr["mean"] == pytest.approx((6 / 9 + 1.0) / 2)
    assert s.attempts == 15 and s.rounds == 3
    assert s.failure_reasons == {"collision_pregrasp": 2, "dropped": 2, "success": 11}
    assert s.seconds_per_round == pytest.approx(4.0 / 3)


def test_config_rejects_unknown_scene_and_view() -> None:
    with pytest.raises(ValueError, match="scene"):
        BenchmarkConfig(scene="shelf")
    with pytest.raises(ValueError, match="view"):
        BenchmarkConfig(view="stereo")
    with pytest.raises(ValueError, match="panda, robotiq_2f85"):
        BenchmarkConfig(gripper="robotiq_3f")


def test_cli_gripper_is_the_simulated_hand_and_the_planners(tmp_path: Path, capsys) -> None:
    code = benchmark_main(["--scene", "packed", "--rounds", "1", "--seed", "3", "--planner", "baseline",
                           "--gripper", "robotiq_2f85", "--out", str(tmp_path), "--no-progress"])
    assert code == 0 and "gripper=robotiq_2f85" in capsys.readouterr().out
    assert json.loads((tmp_path / "config.json").read_text())["benchmark"]["gripper"] == "robotiq_2f85"
    rows = [r for r in csv.DictReader((tmp_path / "grasps.csv").open()) if r["outcome"] != "no_grasp"]
    assert rows and all(float(r["width"]) == pytest.approx(0.085) for r in rows)  # the 2F-85's stroke


def test_one_round_with_the_baseline_end_to_end_is_reproducible(tmp_path: Path) -> None:
    config = BenchmarkConfig(scene="packed", rounds=1, runs=1, seed=3)
    a = run_benchmark(config, "baseline", out=tmp_path / "a", progress=False)
    b = run_benchmark(config, "baseline", out=tmp_path / "b", progress=False)
    assert a.rounds == 1 and a.attempts >= 1
    assert 0.0 <= a.gsr["mean"] <= 1.0 and 0.0 <= a.dr["mean"] <= 1.0
    # Same seed, same planner: the same grasps and outcomes (timings are in timing.csv).
    rows = [list(csv.DictReader((tmp_path / d / "grasps.csv").open())) for d in ("a", "b")]
    assert rows[0] == rows[1]
    assert (tmp_path / "a" / "grasps.csv").read_bytes() == (tmp_path / "b" / "grasps.csv").read_bytes()
    assert (a.gsr, a.dr) == (b.gsr, b.dr)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert set(summary["gsr"]) == {"mean", "std", "runs"} and set(summary["dr"]) == {"mean", "std", "runs"}
    rounds = list(csv.DictReader((tmp_path / "a" / "rounds.csv").open()))
    assert len(rounds) == 1 and int(rounds[0]["successes"]) <= int(rounds[0]["attempts"])
    for r in rows[0]:
        assert r["outcome"] in {"success", "collision_pregrasp", "nothing_grasped", "dropped", "table", "no_grasp"}
    timing = list(csv.DictReader((tmp_path / "a" / "timing.csv").open()))
    assert [t for t in timing if t["attempt"] == "-1"] and all(float(t["seconds"]) >= 0 for t in timing)


def test_cli_pile_round_with_shared_objects_and_multi_view(tmp_path: Path, shared_objects: Path, capsys) -> None:
    code = benchmark_main(
        ["--scene", "pile", "--view", "multi", "--rounds", "1", "--planner", "baseline",
         "--objects", str(shared_objects), "--out", str(tmp_path), "--no-progress"]
    )
    assert code == 0
    assert "GSR" in capsys.readouterr().out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["objects"] == str(shared_objects) and summary["rounds"] == 1


def test_cli_detection_options_reach_the_model_planner(tmp_path: Path, capsys) -> None:
    code = benchmark_main(
        ["--scene", "packed", "--rounds", "1", "--out", str(tmp_path), "--no-progress",
         "--num-centers", "3", "--rank-by", "height", "--min-quality", "0.6", "--approach-clearance", "0.08",
         "--precision", "fp32", "--table-normals", "--device", "cpu"]
    )
    assert code == 0 and "GSR" in capsys.readouterr().out
    options = json.loads((tmp_path / "config.json").read_text())["planner_options"]
    assert options["num_centers"] == 3 and options["precision"] == "fp32" and options["device"] == "cpu"
    assert options["config"]["rank_by"] == "height" and options["config"]["min_quality"] == 0.6
    assert options["config"]["collision"]["approach_clearance"] == 0.08
    assert options["config"]["table_normals"] == {"low": 0.001, "high": 0.015, "nudge": 0.1}
    rows = list(csv.DictReader((tmp_path / "grasps.csv").open()))
    assert rows and all(float(r["quality"]) >= 0.6 for r in rows if r["outcome"] != "no_grasp")


def test_cli_rim_normals_reach_the_model_planner_only(capsys) -> None:
    from orbitgrasp.model.table import RimNormals
    from orbitgrasp.simulator.cli import _planner_options, benchmark_parser
    from orbitgrasp.simulator.planners import make_planner

    parser = benchmark_parser()
    assert "config" not in _planner_options(parser.parse_args([]), parser)  # the detector's default
    assert DetectionConfig().rim_normals == RimNormals()  # where nothing else is left
    options = _planner_options(parser.parse_args(["--rim-normals", "off"]), parser)
    assert options["config"].rim_normals is None
    options = _planner_options(parser.parse_args(["--rim-normals", "always", "--rim-below", "0.3"]), parser)
    assert options["config"].rim_normals == RimNormals(below=0.3, fallback=False)
    options = _planner_options(parser.parse_args(["--rim-below", "0.3"]), parser)
    assert options["config"].rim_normals == RimNormals(below=0.3)
    for argv in (["--planner", "baseline", "--rim-normals", "always"], ["--rim-normals", "off", "--rim-below", "0.3"],
                 ["--planner", "http://127.0.0.1:9", "--rim-normals", "off"]):
        args = parser.parse_args(argv)
        with pytest.raises((SystemExit, ValueError)):  # a usage error, or the service planner's refusal
            make_planner(args.planner, **_planner_options(args, parser))
    with pytest.raises(SystemExit) as exit_info:
        benchmark_main(["--scene", "packed", "--rounds", "1", "--rim-normals", "always", "--rim-below", "1.5",
                        "--no-progress"])
    assert exit_info.value.code == 2 and "rim_normals.below" in capsys.readouterr().err


def test_cli_neighbourhood_options_reach_the_model_planner_only() -> None:
    from orbitgrasp.model.cloud import NeighbourhoodConfig
    from orbitgrasp.simulator.cli import _planner_options, benchmark_parser

    parser = benchmark_parser()
    assert "neighbourhood" not in _planner_options(parser.parse_args([]), parser)  # the detector's own
    args = parser.parse_args(["--min-center-height", "0.01", "--no-fewer-centers", "--context-points", "800,900"])
    options = _planner_options(args, parser)
    assert options["neighbourhood"] == NeighbourhoodConfig(
        min_center_height=0.01, fewer_centers=False, context_min=800, context_max=900
    )
    assert (NeighbourhoodConfig.multi_view().context_min, NeighbourhoodConfig.multi_view().context_max) == (800, 900)
    from orbitgrasp.simulator.planners import make_planner

    planner = make_planner("model", **options)
    assert planner.detector.neighbourhood_config == options["neighbourhood"]
    assert planner.detector.preprocess_config.workspace is not None  # the benchmark crop stays
    for spec in ("baseline", "http://127.0.0.1:9"):
        for extra in (["--fewer-centers"], ["--context-points", "800,900"]):
            with pytest.raises(SystemExit):
                _planner_options(parser.parse_args(["--planner", spec, *extra]), parser)
    for bad in ("900,800", "0,10", "800", "a,b"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--context-points", bad])


@pytest.mark.parametrize(
    "argv, clearance",
    [(["--no-collision-check"], None), (["--approach-clearance", "0"], 0.0), ([], "default")],
)
def test_cli_collision_options_reach_the_baseline(argv: list[str], clearance, tmp_path: Path) -> None:
    """The collision ablation filters the baseline with the same CollisionConfig as the model."""
    from orbitgrasp.simulator.cli import _planner_options, benchmark_parser

    parser = benchmark_parser()
    options = _planner_options(parser.parse_args(["--planner", "baseline", *argv]), parser)
    if clearance == "default":
        assert options == {}  # the default check: the record of older baseline runs is unchanged
        return
    config = options["config"]
    assert isinstance(config, BaselineConfig)
    if clearance is None:
        assert config.collision is None
    else:
        assert config.collision == CollisionConfig(approach_clearance=clearance)
    code = benchmark_main(["--scene", "packed", "--rounds", "1", "--planner", "baseline", "--out", str(tmp_path),
                           "--no-progress", *argv])
    assert code == 0
    recorded = json.loads((tmp_path / "config.json").read_text())["planner_options"]["config"]["collision"]
    assert recorded is None if clearance is None else recorded["approach_clearance"] == clearance


def test_cli_max_checks_total_reaches_both_planners_alike() -> None:
    from orbitgrasp.simulator.cli import _planner_options, benchmark_parser

    parser = benchmark_parser()
    want = CollisionConfig(max_checks_total=4096)
    for planner in ("model", "baseline"):
        options = _planner_options(parser.parse_args(["--planner", planner, "--max-checks-total", "4096"]), parser)
        assert options["config"].collision == want


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--planner", "baseline", "--rank-by", "height"], "apply to 'baseline'"),
        (["--planner", "baseline", "--num-centers", "3"], "apply to 'baseline'"),
        (["--planner", "baseline", "--precision", "auto"], "apply to 'baseline'"),
        (["--planner", "baseline", "--table-normals"], "apply to 'baseline'"),
        (["--planner", "http://127.0.0.1:9", "--precision", "fp32"], "ORBITGRASP_PRECISION"),
        (["--planner", "http://127.0.0.1:9", "--device", "cpu"], "ORBITGRASP_DEVICE"),
        (["--planner", "baseline", "--device", "cpu"], "apply to 'baseline'"),
        (["--no-collision-check", "--approach-clearance", "0.1"], "needs the collision check"),
        (["--approach-clearance", "-1"], "approach_clearance"),
        (["--no-collision-check", "--max-checks-total", "4096"], "--max-checks-total needs the collision check"),
        (["--max-checks-total", "100"], "max_checks_total must be >= max_checks (1024)"),
    ],
)
def test_cli_rejects_detection_options_that_cannot_apply(argv: list[str], message: str, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        benchmark_main(["--rounds", "1", "--no-progress", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
