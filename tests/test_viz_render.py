"""Pictures: grasp and quality-sphere PNGs, the benchmark figure, per-attempt images, the CLI."""

from __future__ import annotations

import csv
import io
import json
import struct
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.image import imread

from orbitgrasp.cli import read_cloud, render_main
from orbitgrasp.model.grasp import PANDA
from orbitgrasp.model.render import gripper_segments, render_grasps, render_quality_sphere
from orbitgrasp.model.so3 import sh_dim, sh_index
from orbitgrasp.simulator.figures import benchmark_figure

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` from a PNG's IHDR chunk (checks the signature)."""
    assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def pixels(data: bytes) -> np.ndarray:
    return imread(io.BytesIO(data), format="png")[..., :3]


def tabletop() -> np.ndarray:
    """A 30 cm table with a box, and two corner points so the plot's limits span [0, 0.3]^3."""
    g = np.linspace(0.0, 0.3, 40)
    table = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3)
    b = np.linspace(0.12, 0.18, 12)
    box = np.stack(np.meshgrid(b, b, [0.06]), -1).reshape(-1, 3)
    return np.concatenate([table, box, [[0.0, 0.0, 0.3], [0.3, 0.3, 0.3]]])


def top_down(x: float, y: float, z: float) -> np.ndarray:
    """``T_world_grasp`` approaching straight down (hand z = -e_z), closing along world x."""
    t = np.eye(4)
    t[:3, :3] = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    t[:3, 3] = (x, y, z)
    return t


def changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a - b).sum(-1) > 0.05


def test_gripper_segments_follow_the_hand_frame_and_move_with_the_pose() -> None:
    seg = gripper_segments(np.eye(4)[None], 0.06)[0]
    tip, root = PANDA.tip_ahead_of_tcp, PANDA.tip_ahead_of_tcp - PANDA.finger_depth
    np.testing.assert_allclose(seg[0], [[0, -0.03, tip], [0, -0.03, root]])  # finger at -y
    np.testing.assert_allclose(seg[1], [[0, 0.03, tip], [0, 0.03, root]])  # finger at +y
    np.testing.assert_allclose(seg[2], [[0, -0.03, root], [0, 0.03, root]])  # palm
    np.testing.assert_allclose(seg[3], [[0, 0, root], [0, 0, -PANDA.tcp_to_hand_origin]])  # stem
    # Moving the grasp moves its outline: segments(T @ pose) = T applied to segments(pose).
    poses = np.stack([top_down(0.1, 0.2, 0.1), top_down(0.0, 0.0, 0.05)])
    t = np.eye(4)
    t[:3, :3] = _rotation()
    t[:3, 3] = (0.3, -0.1, 0.2)
    moved = gripper_segments(t @ poses, 0.08)
    np.testing.assert_allclose(moved, gripper_segments(poses, 0.08) @ t[:3, :3].T + t[:3, 3], atol=1e-12)


def _rotation() -> np.ndarray:
    a = np.deg2rad(40.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return rz @ rx


def test_render_grasps_is_a_png_whose_pixels_change_where_grasps_are_drawn(tmp_path: Path) -> None:
    cloud = tabletop()
    size = (640, 480)
    plain = render_grasps(cloud, size=size)
    assert png_size(plain) == size and len(plain) > 5_000
    here = np.stack([top_down(0.15, 0.15, 0.12)])
    there = np.stack([top_down(0.04, 0.26, 0.12)])
    a, b, c = pixels(plain), pixels(render_grasps(cloud, here, size=size)), pixels(render_grasps(cloud, there, size=size))
    ab, ac = changed(a, b), changed(a, c)
    # A grasp changes a small patch of the picture, and another grasp a patch elsewhere.
    for mask in (ab, ac):
        assert 50 < mask.sum() < 0.05 * mask.size
    centre_b, centre_c = np.argwhere(ab).mean(0), np.argwhere(ac).mean(0)
    assert np.linalg.norm(centre_b - centre_c) > 40
    assert (ab & ac).sum() < 0.2 * min(ab.sum(), ac.sum())
    # Coloured by quality: a quality-1 grasp puts the colour map's dark green there.
    out = tmp_path / "q.png"
    q = pixels(render_grasps(cloud, here, qualities=np.array([1.0]), size=size, out=out))
    assert out.read_bytes()[:8] == PNG_MAGIC
    green = np.array([0.0, 0.41, 0.22])  # RdYlGn at 1
    near_green = np.abs(q - green).sum(-1) < 0.12
    assert near_green[ab].sum() > 10
    # Deterministic: the same input gives the same bytes.
    assert render_grasps(cloud, here, size=size) == render_grasps(cloud, here, size=size)


def test_render_grasps_highlight_and_point_values_change_the_picture() -> None:
    cloud = tabletop()
    poses = np.stack([top_down(0.15, 0.15, 0.12), top_down(0.05, 0.25, 0.12)])
    base = pixels(render_grasps(cloud, poses, size=(480, 360)))
    lit = pixels(render_grasps(cloud, poses, highlight=1, size=(480, 360)))
    assert changed(base, lit).sum() > 20
    values = np.where(cloud[:, 2] > 0.05, 0.9, np.nan)  # the box's points have a value, the rest none
    heat = pixels(render_grasps(cloud, colors=values, size=(480, 360)))
    assert changed(pixels(render_grasps(cloud, size=(480, 360))), heat).sum() > 100
    with pytest.raises(ValueError, match="highlight"):
        render_grasps(cloud, poses, highlight=2)
    with pytest.raises(ValueError, match="colors"):
        render_grasps(cloud, colors=np.zeros(3))


def test_quality_sphere_changes_with_the_coefficients_and_is_deterministic(tmp_path: Path) -> None:
    k = sh_dim(2)
    up, side = np.zeros(k), np.zeros(k)
    up[sh_index(1, 0)] = 3.0  # quality highest towards +z
    side[sh_index(1, 1)] = 3.0  # towards +x
    normal = np.array([0.0, 1.0, 0.0])
    first = render_quality_sphere(up, normal, size=(880, 400), out=tmp_path / "s.png")
    assert png_size(first) == (880, 400) and (tmp_path / "s.png").read_bytes() == first
    assert first == render_quality_sphere(up, normal, size=(880, 400))
    a, b = pixels(first), pixels(render_quality_sphere(side, normal, size=(880, 400)))
    assert changed(a, b).sum() > 0.05 * a.shape[0] * a.shape[1]
    # The chosen approach is drawn: another approach on the orbit changes the picture.
    moved = pixels(render_quality_sphere(up, normal, approach=[0.0, 0.0, -1.0], size=(880, 400)))
    assert changed(a, moved).sum() > 50
    with pytest.raises(ValueError, match="not finite"):
        render_quality_sphere(np.full(k, np.nan), normal)


def write_run_dir(root: Path, outcomes: list[list[str]]) -> Path:
    """A benchmark folder by hand: one list of attempt outcomes per run."""
    root.mkdir(parents=True, exist_ok=True)
    gsr = [sum(o == "success" for o in run) / len(run) for run in outcomes]
    dr = [min(1.0, sum(o == "success" for o in run) / 5) for run in outcomes]
    reasons: dict[str, int] = {}
    for o in (o for run in outcomes for o in run):
        reasons[o] = reasons.get(o, 0) + 1
    summary = {
        "gsr": {"mean": float(np.mean(gsr)), "std": float(np.std(gsr)), "runs": gsr},
        "dr": {"mean": float(np.mean(dr)), "std": float(np.std(dr)), "runs": dr},
        "attempts": sum(map(len, outcomes)), "rounds": len(outcomes), "seconds_per_attempt": 0.5,
        "seconds_per_round": 2.0, "failure_reasons": reasons, "config": {"scene": "pile", "view": "single"},
        "planner": "baseline",
    }
    (root / "summary.json").write_text(json.dumps(summary))
    with (root / "grasps.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "round", "attempt", "outcome", "quality"])
        for run, items in enumerate(outcomes):
            for i, o in enumerate(items):
                w.writerow([run, 0, i, o, 0.8])
    return root


def test_benchmark_figure_from_a_hand_written_run_dir(tmp_path: Path) -> None:
    run = write_run_dir(tmp_path / "a", [["success"] * 4 + ["dropped"], ["success", "collision_pregrasp", "no_grasp"]])
    png = benchmark_figure(run, out=tmp_path / "fig.png", size=(900, 360))
    assert png_size(png) == (900, 360) and (tmp_path / "fig.png").read_bytes() == png
    assert png == benchmark_figure(run, size=(900, 360))
    other = write_run_dir(tmp_path / "b", [["success"] * 5, ["success", "success", "table"]])
    assert changed(pixels(png), pixels(benchmark_figure(other, size=(900, 360)))).sum() > 200
    (run / "grasps.csv").unlink()  # falls back to the summary's outcome counts
    assert png_size(benchmark_figure(run, size=(900, 360))) == (900, 360)
    with pytest.raises(FileNotFoundError):
        benchmark_figure(tmp_path / "missing")


def _strip_timings(summary: dict) -> dict:
    s = {k: v for k, v in summary.items() if not k.startswith("seconds_")}
    s["config"] = {k: v for k, v in s["config"].items() if k != "save_images"}
    return s


def test_attempt_images_are_written_and_leave_the_results_identical(tmp_path: Path) -> None:
    pytest.importorskip("pybullet")
    from orbitgrasp.simulator.benchmark import BenchmarkConfig, run_benchmark

    config = BenchmarkConfig(scene="packed", rounds=1, runs=1, seed=3)
    run_benchmark(config, "baseline", out=tmp_path / "plain", progress=False)
    run_benchmark(BenchmarkConfig(scene="packed", rounds=1, runs=1, seed=3, save_images=True), "baseline",
                  out=tmp_path / "images", progress=False)
    assert not (tmp_path / "plain" / "images").exists()
    plain, drawn = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("plain", "images"))
    assert _strip_timings(plain) == _strip_timings(drawn)
    assert drawn["config"]["save_images"] is True and plain["config"]["save_images"] is False
    rows = [list(csv.DictReader((tmp_path / d / "grasps.csv").open())) for d in ("plain", "images")]
    untimed = [[{k: v for k, v in r.items() if not k.endswith("_s")} for r in rs] for rs in rows]
    assert untimed[0] == untimed[1]
    images = sorted((tmp_path / "images" / "images").glob("*.png"))
    expected = [f"round{int(r['round']):04d}_attempt{int(r['attempt']):02d}.png" for r in rows[1]]
    assert [p.name for p in images] == sorted(expected) and images
    for p in images:
        assert png_size(p.read_bytes()) == (800, 620)
    with pytest.raises(ValueError, match="out"):
        run_benchmark(BenchmarkConfig(rounds=1, save_images=True), "baseline", progress=False)


def test_read_cloud_reads_npy_npz_and_ply(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).uniform(-1, 1, size=(50, 3)).astype(np.float32)
    np.save(tmp_path / "c.npy", pts.astype(np.float64))
    np.savez(tmp_path / "c.npz", points=pts, other=np.zeros(3))
    rec = np.zeros(50, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
    rec["x"], rec["y"], rec["z"] = pts.T
    header = "ply\nformat binary_little_endian 1.0\nelement vertex 50\nproperty float x\nproperty float y\n" \
             "property float z\nproperty uchar red\nend_header\n"
    (tmp_path / "b.ply").write_bytes(header.encode() + rec.tobytes())
    text = "ply\nformat ascii 1.0\nelement vertex 50\nproperty float x\nproperty float y\nproperty float z\n" \
           "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    (tmp_path / "a.ply").write_text(text + "\n".join(" ".join(f"{v:.9g}" for v in p) for p in pts) + "\n")
    for name in ("c.npy", "c.npz", "b.ply", "a.ply"):
        got = read_cloud(tmp_path / name)
        assert got.dtype == np.float32 and got.shape == (50, 3)
        np.testing.assert_allclose(got, pts, atol=1e-6)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement face 1\nend_header\n")
    with pytest.raises(ValueError, match="vertex"):
        read_cloud(tmp_path / "bad.ply")
    with pytest.raises(ValueError, match=r"unknown cloud format '\.txt'"):
        read_cloud(tmp_path / "c.txt")


def test_read_cloud_is_the_clients_reader(tmp_path: Path) -> None:
    # The command reads what orbitgrasp_client.io reads, as float32: vertices after
    # another element, NaN rows dropped, PCD files.
    from orbitgrasp_client.io import read_cloud as client_read_cloud

    pts = np.random.default_rng(1).uniform(-1, 1, size=(20, 3)).astype(np.float32)
    pts[3] = np.nan
    text = "ply\nformat ascii 1.0\nelement camera 1\nproperty float f\nelement vertex 20\n" \
           "property float x\nproperty float y\nproperty float z\nend_header\n1.5\n"
    (tmp_path / "v.ply").write_text(text + "\n".join(" ".join(f"{v:.9g}" for v in p) for p in pts) + "\n")
    pcd = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 20\nHEIGHT 1\n" \
          "POINTS 20\nDATA binary\n"
    (tmp_path / "v.pcd").write_bytes(pcd.encode() + pts.astype("<f4").tobytes())
    for name in ("v.ply", "v.pcd"):
        got = read_cloud(tmp_path / name)
        assert got.dtype == np.float32 and got.shape == (19, 3)
        np.testing.assert_array_equal(got, client_read_cloud(tmp_path / name).points.astype(np.float32))
        np.testing.assert_allclose(got, np.delete(pts, 3, axis=0), atol=1e-6)


def test_render_cli_grasps_sphere_and_benchmark(tmp_path: Path, capsys) -> None:
    from orbitgrasp.model.synthetic import synthetic_depth_scene

    scene = synthetic_depth_scene(seed=0)
    np.save(tmp_path / "cloud.npy", scene.points.astype(np.float32))
    camera = ",".join(f"{v:.4f}" for v in scene.camera_position)
    assert render_main(["grasps", str(tmp_path / "cloud.npy"), "--out", str(tmp_path / "g.png"),
                        "--top", "5", "--camera", camera]) == 0
    assert "grasps on" in capsys.readouterr().out
    assert png_size((tmp_path / "g.png").read_bytes()) == (900, 700)
    assert render_main(["sphere", str(tmp_path / "cloud.npy"), "--point", "1000", "--out", str(tmp_path / "s.png"),
                        "--camera", camera]) == 0
    assert png_size((tmp_path / "s.png").read_bytes()) == (1100, 480)
    run = write_run_dir(tmp_path / "run", [["success", "dropped"]])
    assert render_main(["benchmark", str(run), "--out", str(tmp_path / "b.png")]) == 0
    assert png_size((tmp_path / "b.png").read_bytes()) == (1100, 440)
    with pytest.raises(SystemExit):
        render_main(["grasps", str(tmp_path / "missing.npy"), "--out", str(tmp_path / "x.png")])


def wide_tabletop() -> np.ndarray:
    """A 2 m table (z = 0) with a 6 cm box on it at (0.15, 0.15)."""
    g = np.linspace(-1.0, 1.0, 121)
    table = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3)
    b = np.linspace(0.12, 0.18, 13)
    top = np.stack(np.meshgrid(b, b, [0.06]), -1).reshape(-1, 3)
    side = np.stack(np.meshgrid(b, [0.12], np.linspace(0.0, 0.06, 13)), -1).reshape(-1, 3)
    return np.concatenate([table, top, side])


def test_focus_on_objects_frames_the_box_and_the_grasps_not_the_table() -> None:
    from orbitgrasp.model.render import objects_extent

    cloud = wide_tabletop()
    poses = np.stack([top_down(0.15, 0.15, 0.08)])
    segments = gripper_segments(poses)
    lo, hi = objects_extent(cloud, segments, table_height=0.0)
    assert np.all(lo[:2] > 0.05) and np.all(hi[:2] < 0.25)  # around the box, not the 2 m table
    assert hi[2] >= 0.08 + PANDA.tcp_to_hand_origin  # the whole hand outline
    lo_g, hi_g = objects_extent(cloud, segments, table_height=None)  # no table: the grasps alone
    assert np.all(hi_g - lo_g < 0.25)
    lo_a, hi_a = objects_extent(cloud, np.zeros((0, 4, 2, 3)), table_height=None)  # nothing: every point
    np.testing.assert_allclose([lo_a, hi_a], [cloud.min(0), cloud.max(0)])
    # In the picture the grasp (drawn red without qualities) grows from a speck on the table.
    size = (480, 360)
    all_view = pixels(render_grasps(cloud, poses, size=size, view=(35, -60)))
    focused = pixels(render_grasps(cloud, poses, size=size, view=(35, -60), focus="objects", table_height=0.0))
    red_all, red_focused = (((img[..., 0] > 0.6) & (img[..., 1:] < 0.35).all(-1)).sum() for img in (all_view, focused))
    assert red_focused > 5 * red_all
    with pytest.raises(ValueError, match="focus"):
        render_grasps(cloud, poses, focus="table")


def saved_answer(cloud: np.ndarray | None, qualities=(0.9, 0.6)) -> dict:
    """An answer of POST /v1/grasps as the client saves it (orbitgrasp-client detect --json)."""
    poses = [top_down(0.15, 0.15, 0.08), top_down(0.14, 0.16, 0.08)]
    grasps = [{"pose": p.tolist(), "position": p[:3, 3].tolist(), "quaternion_xyzw": [0, 0, 0, 1], "width": 0.08,
               "object_width": 0.06, "quality": q, "contact": p[:3, 3].tolist(), "normal": [1.0, 0.0, 0.0]}
              for p, q in zip(poses, qualities)]
    answer = {"grasps": grasps, "table": {"height": 0.0, "source": "given"},
              "model": {"name": "orbitgrasp-cpu-l2m2", "version": "1", "trained": True}, "request_id": "r"}
    if cloud is not None:
        answer["cloud_points"] = cloud.tolist()
        answer["point_quality"] = [None if p[2] < 0.01 else 0.8 for p in cloud]
    return answer


def test_render_cli_draws_a_saved_answer_without_a_model(tmp_path: Path, monkeypatch, capsys) -> None:
    import orbitgrasp.model.default

    def no_model(*args, **kwargs):
        raise AssertionError("a saved answer is drawn without loading a model")

    monkeypatch.setattr(orbitgrasp.model.default, "load_detector", no_model)
    cloud = wide_tabletop()
    (tmp_path / "with.json").write_text(json.dumps(saved_answer(cloud)))
    assert render_main(["grasps", "--response", str(tmp_path / "with.json"), "--out", str(tmp_path / "a.png")]) == 0
    assert "2 grasps on" in capsys.readouterr().out and png_size((tmp_path / "a.png").read_bytes()) == (900, 700)
    # Without cloud_points the cloud comes beside it; --top draws the best ones.
    (tmp_path / "bare.json").write_text(json.dumps(saved_answer(None)))
    np.save(tmp_path / "cloud.npy", cloud.astype(np.float32))
    assert render_main(["grasps", "--response", str(tmp_path / "bare.json"), "--cloud", str(tmp_path / "cloud.npy"),
                        "--top", "1", "--out", str(tmp_path / "b.png")]) == 0
    assert "1 grasps on" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # no cloud anywhere
        render_main(["grasps", "--response", str(tmp_path / "bare.json"), "--out", str(tmp_path / "c.png")])
    assert "cloud_points" in capsys.readouterr().err
    (tmp_path / "other.json").write_text(json.dumps({"points": [[0, 0, 0]]}))
    with pytest.raises(SystemExit):
        render_main(["grasps", "--response", str(tmp_path / "other.json"), "--out", str(tmp_path / "d.png")])
    assert "not an answer" in capsys.readouterr().err


def test_render_takes_a_camera_with_a_negative_first_coordinate(tmp_path: Path) -> None:
    from orbitgrasp.cli import main
    from orbitgrasp.model.synthetic import synthetic_depth_scene

    scene = synthetic_depth_scene(seed=0)
    cloud = tmp_path / "c.npy"
    np.save(cloud, scene.points[::8].astype(np.float32))
    out = tmp_path / "r.png"
    assert main(["render", "grasps", str(cloud), "--camera", "-0.24,0.48,0.32", "--out", str(out), "--top", "2"]) == 0
    assert out.stat().st_size > 1000
