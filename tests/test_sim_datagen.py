"""Training-data generation: shards, resume after a kill, failed and skipped scenes,
reproducibility, labels, Ray."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from orbitgrasp.model.cloud import farthest_point_sampling
from orbitgrasp.model.data import REASONS, GraspRecords, Shard, read_shard, shard_name, write_shard
from orbitgrasp.model.errors import InvalidInputError, NotEnoughPointsError
from orbitgrasp.simulator import datagen
from orbitgrasp.simulator.bullet import World, pose
from orbitgrasp.simulator.cli import datagen_main
from orbitgrasp.simulator.datagen import DatagenConfig, failure_name, label_grasps, run_datagen
from orbitgrasp.simulator.hand import Hand

REPO = Path(__file__).resolve().parents[1]

# Small but real: built-in objects, few contacts and orientations per object.
SMALL = DatagenConfig(scene="packed", scenes=3, scenes_per_shard=1, points_per_object=3, orientations=6, seed=7)


def _arrays(folder: Path) -> dict[str, np.ndarray]:
    shards = [read_shard(folder / shard_name(i)) for i in range(SMALL.num_shards)]
    recs = GraspRecords.concatenate([s.records for s in shards])
    ids = [e["id"] for s in shards for e in s.scenes]
    return {"ids": np.array(ids), **{k: getattr(recs, k) for k in ("point", "normal", "approach", "label", "reason")}}


def test_shard_round_trip_is_atomic_and_pickle_free(tmp_path: Path) -> None:
    recs = GraspRecords(
        scene=[0, 0], object=[1, 2], point=np.ones((2, 3)), normal=np.eye(3)[:2], approach=np.eye(3)[1:],
        label=[1, 0], reason=[0, 2],
    )
    path = tmp_path / shard_name(3)
    write_shard(path, Shard(scenes=[{"id": 12}], records=recs))
    back = read_shard(path)
    assert back.scenes == [{"id": 12}] and back.records.label.tolist() == [1, 0]
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind
    with pytest.raises(ValueError, match="scene"):
        write_shard(path, Shard(scenes=[], records=recs))
    assert read_shard(path).scenes == [{"id": 12}]  # a failed write left the old file intact
    with pytest.raises(ValueError, match="reason"):
        GraspRecords(scene=[0], object=[0], point=np.zeros((1, 3)), normal=np.zeros((1, 3)),
                     approach=np.zeros((1, 3)), label=[0], reason=[len(REASONS)])


def test_one_scene_job_gives_a_valid_shard_and_manifest(tmp_path: Path) -> None:
    config = replace(SMALL, scenes=1)
    m = run_datagen(config, tmp_path, workers=1, progress=False)
    shard = read_shard(tmp_path / shard_name(0))
    r = shard.records
    assert len(shard.scenes) == 1 and shard.scenes[0]["id"] == 0 and len(r) > 0
    np.testing.assert_allclose(np.linalg.norm(r.normal, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.abs((r.normal * r.approach).sum(1)), 0.0, atol=1e-5)
    assert ((r.label == 1) == (r.reason == REASONS.index("success"))).all()
    assert (r.point[:, 2] > 0.05).all()
    entry = shard.scenes[0]
    assert entry["spec"]["kind"] == "packed" and len(entry["cameras"]) == 1
    assert len(entry["cameras"][0]["t_world_camera"]) == 16
    setting = m["settings"]["packed/single"]
    assert setting["labels"] == len(r) and setting["positives"] == int(r.label.sum())
    assert sum(setting["reasons"].values()) == len(r)
    # (Peak RSS here is the test process's own, not a worker's: only its presence is checked.)
    assert m["labels_per_core_hour"] > 0 and m["max_worker_rss_mb"] > 0
    assert json.loads((tmp_path / "manifest.json").read_text()) == m


def test_killed_job_resumes_without_duplicates_or_loss(tmp_path: Path) -> None:
    killed, unbroken = tmp_path / "killed", tmp_path / "unbroken"
    # Default sharding (one scene per shard): the kill loses only the scene in progress.
    cmd = [str(Path(sys.executable).parent / "orbitgrasp"), "datagen", "--scene", "packed", "--scenes", "3",
           "--points-per-object", "3", "--orientations", "6", "--seed", "7",
           "--workers", "1", "--no-progress", "--out"]
    proc = subprocess.Popen([*cmd, str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (killed / shard_name(0)).exists():
            assert proc.poll() is None, "datagen exited before writing a shard"
            assert time.monotonic() < deadline, "no shard after 120 s"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # midway: shard 0 done, shard 1 in progress
    finally:
        proc.wait()
    assert not (killed / shard_name(2)).exists()
    assert json.loads((killed / "config.json").read_text())["scenes_per_shard"] == 1
    run_datagen(SMALL, killed, workers=1, progress=False)
    run_datagen(SMALL, unbroken, workers=1, progress=False)
    a, b = _arrays(killed), _arrays(unbroken)
    assert a["ids"].tolist() == [0, 1, 2]  # every scene once
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])  # same labels as an unbroken run of the seed
    assert not list(killed.glob("*.tmp"))
    # A rerun of a finished job generates nothing and keeps the files.
    before = {p.name: p.stat().st_mtime_ns for p in killed.glob("shard-*.npz")}
    run_datagen(SMALL, killed, workers=1, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in killed.glob("shard-*.npz")} == before


def test_a_folder_holding_another_job_is_refused(tmp_path: Path) -> None:
    run_datagen(replace(SMALL, scenes=1), tmp_path, workers=1, progress=False)
    with pytest.raises(ValueError, match="different job"):
        run_datagen(replace(SMALL, scenes=1, seed=8), tmp_path, workers=1, progress=False)


def _box_world(tmp_path: Path):
    world = World()
    table = tmp_path / "table.urdf"
    table.write_text(
        '<?xml version="1.0"?><robot name="t"><link name="t"><inertial><mass value="0"/>'
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial><collision>'
        '<origin xyz="0 0 -0.01"/><geometry><box size="1 1 0.02"/></geometry></collision></link></robot>'
    )
    box = tmp_path / "box.urdf"
    box.write_text(
        '<?xml version="1.0"?><robot name="b"><link name="b"><inertial><mass value="0.5"/>'
        '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial><collision>'
        '<geometry><box size="0.05 0.05 0.08"/></geometry></collision></link></robot>'
    )
    t = world.load_urdf(table, pose((0.15, 0.15, 0.05)), fixed=True)
    b = world.load_urdf(box, pose((0.15, 0.15, 0.0905)))
    world.set_dynamics(b, lateralFriction=1.0)
    world.step(60)
    return world, t, b


def test_known_good_grasp_is_positive_and_colliding_ones_negative(tmp_path: Path) -> None:
    world, table, box = _box_world(tmp_path)
    hand = Hand(world)
    state = world.save_state()
    # Contact on the box's +y face, 3 cm below its top; normal +y.
    contacts = torch.tensor([[0.15, 0.175, 0.10]], dtype=torch.float64)
    normals = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    approaches = torch.tensor([[
        [0.0, 0.0, -1.0],  # top-down: the fingers straddle the box
        [-1.0, 0.0, 0.0],  # from +x, horizontal: also fine
        [0.0, 0.0, 1.0],   # from below: the hand is under the table
    ]], dtype=torch.float64)
    label, reason, executed = label_grasps(
        world, hand, contacts, normals, approaches, target=box, static_bodies={table}, state=state
    )
    names = [REASONS[i] for i in reason[0]]
    assert label[0].tolist() == [1, 1, 0], names
    assert names[2] in ("table", "collision_pregrasp")
    assert executed == 2
    # Labelling left the scene as it was.
    np.testing.assert_allclose(world.position(box), (0.15, 0.15, 0.09), atol=2e-3)
    # A contact in the middle of the top face, closing vertically: the lower finger
    # would be 7 cm below the top, inside the box and the table.
    top = torch.tensor([[0.15, 0.15, 0.13]], dtype=torch.float64)
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    side = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64)
    label, reason, _ = label_grasps(world, hand, top, up, side, target=box, static_bodies={table}, state=state)
    assert label.tolist() == [[0]] and REASONS[reason[0, 0]] in ("table", "collision_pregrasp")
    world.close()


def test_ray_runner_matches_the_local_runner(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    config = replace(SMALL, scenes=2)
    run_datagen(config, tmp_path / "local", workers=1, progress=False)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        run_datagen(config, tmp_path / "ray", ray_address="auto", progress=False)
    finally:
        ray.shutdown()
    for i in range(config.num_shards):
        a, b = read_shard(tmp_path / "local" / shard_name(i)), read_shard(tmp_path / "ray" / shard_name(i))
        for k in ("point", "approach", "label", "reason"):
            np.testing.assert_array_equal(getattr(a.records, k), getattr(b.records, k))


def test_prepared_bundle_rebuilds_every_cloud_from_its_spec(tmp_path: Path) -> None:
    from orbitgrasp.model.data.bundle import TrainingBundle
    from orbitgrasp.simulator.prepare import prepare_bundle

    config = replace(SMALL, scenes=2)
    run_datagen(config, tmp_path / "data", workers=1, progress=False)
    shards = [read_shard(tmp_path / "data" / shard_name(i)) for i in range(config.num_shards)]
    bundle = prepare_bundle([tmp_path / "data"], tmp_path / "bundle.npz", progress=False)
    back = TrainingBundle.load(tmp_path / "bundle.npz")
    # Every labelled contact is a point of its rebuilt cloud, and all labels made it.
    recs = GraspRecords.concatenate([s.records for s in shards])
    assert back.num_scenes == 2 and len(back.label) == len(recs)
    np.testing.assert_array_equal(back.label, recs.label)
    contacts = np.concatenate([back.cloud(s)[0][back.grasp_row[back.grasp_scene == s]] for s in range(2)])
    np.testing.assert_allclose(contacts, recs.point, atol=1e-6)
    assert bundle.num_scenes == back.num_scenes
    assert {s["gripper"] for s in back.scenes} == {config.gripper}
    # A bundle given instead of a folder is taken as it is: adding a dataset to a bundle gives
    # the bundle of one run over both folders.
    grown = prepare_bundle([tmp_path / "bundle.npz", tmp_path / "data"], tmp_path / "grown.npz", progress=False)
    assert grown.fingerprint() == TrainingBundle.concatenate([back, back]).fingerprint()
    assert TrainingBundle.load(tmp_path / "grown.npz").fingerprint() == grown.fingerprint()


def test_prepare_leaves_out_labels_off_the_rebuilt_cloud(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Labels whose contact is not a point of the rebuilt cloud (as in shards rendered while a
    reloaded mesh kept its first scale) are left out; a scene that would lose most is skipped."""
    from orbitgrasp.model.data import Shard, write_shard
    from orbitgrasp.model.data.bundle import TrainingBundle
    from orbitgrasp.simulator.prepare import prepare_bundle

    config = replace(SMALL, scenes=1)
    run_datagen(config, tmp_path / "data", workers=1, progress=False)
    path = tmp_path / "data" / shard_name(0)
    shard = read_shard(path)
    recs = shard.records
    objects = np.unique(recs.object)
    assert len(objects) >= 2, "the scene needs two labelled objects"
    moved = recs.object == objects[0]
    for case, shift in (("one object", moved), ("every object", np.ones(len(recs), bool))):
        point = recs.point.copy()
        point[shift] += np.float32(0.002)  # 2 mm off its surface point
        write_shard(path, Shard(shard.scenes, replace(recs, point=point)))
        caplog.clear()
        with caplog.at_level("WARNING", logger="orbitgrasp.simulator.prepare"):
            if case == "every object":
                with pytest.raises(ValueError, match=r"no scene .* left to bundle"):
                    prepare_bundle([tmp_path / "data"], tmp_path / "bundle.npz", progress=False)
                assert "scene skipped" in caplog.text
                continue
            prepare_bundle([tmp_path / "data"], tmp_path / "bundle.npz", progress=False)
        back = TrainingBundle.load(tmp_path / "bundle.npz")
        assert back.num_scenes == 1 and len(back.label) == int((~moved).sum())
        np.testing.assert_array_equal(back.label, recs.label[~moved])
        np.testing.assert_array_equal(back.grasp_object, recs.object[~moved])
        np.testing.assert_allclose(back.cloud(0)[0][back.grasp_row], recs.point[~moved], atol=1e-6)
        assert f"{int(moved.sum())} of {len(recs)} labels" in caplog.text and "left out" in caplog.text


def test_prepare_refuses_to_bundle_labels_of_two_grippers(tmp_path: Path) -> None:
    import json

    from orbitgrasp.simulator.prepare import prepare_bundle

    for name, gripper in (("a", "panda"), ("b", "robotiq_2f85")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps({"gripper": gripper}))
        (tmp_path / name / shard_name(0)).write_bytes(b"")
    with pytest.raises(ValueError, match="different grippers"):
        prepare_bundle([tmp_path / "a", tmp_path / "b"], tmp_path / "bundle.npz", progress=False)
    assert not (tmp_path / "bundle.npz").exists()


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not reaped, counts as gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return "State:\tZ" not in status


def test_sigterm_stops_the_workers_and_keeps_a_manifest(tmp_path: Path) -> None:
    out = tmp_path / "job"
    cmd = [str(Path(sys.executable).parent / "orbitgrasp"), "datagen", "--scene", "packed", "--scenes", "6",
           "--scenes-per-shard", "1", "--points-per-object", "3", "--orientations", "6", "--seed", "7",
           "--workers", "2", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while not list(out.glob("shard-*.npz")):
            assert proc.poll() is None, "datagen exited before writing a shard"
            assert time.monotonic() < deadline, "no shard after 180 s"
            time.sleep(0.05)
        children = [int(p) for p in Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()]
        assert children, "no worker processes"
        proc.send_signal(signal.SIGTERM)  # the parent only, as `kill PID` does
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert rc == 130, proc.stderr.read().decode()
    deadline = time.monotonic() + 30
    while any(_alive(c) for c in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(c) for c in children), "workers outlived the job"
    manifest = json.loads((out / "manifest.json").read_text())
    done = sorted(p.name for p in out.glob("shard-*.npz"))
    assert manifest["shards"]["files"] == done and manifest["shards"]["total"] == 6
    assert 1 <= len(done) < 6


def test_default_sharding_is_one_scene_and_an_older_job_keeps_its_own(tmp_path: Path) -> None:
    assert DatagenConfig().scenes_per_shard == 1
    common = ["--max-shards", "0", "--no-progress", "--workers", "1"]  # set up and summarise, generate nothing
    assert datagen_main(["--scene", "packed", "--scenes", "3", "--out", str(tmp_path / "new"), *common]) == 0
    assert json.loads((tmp_path / "new" / "config.json").read_text())["scenes_per_shard"] == 1
    assert json.loads((tmp_path / "new" / "manifest.json").read_text())["shards"]["total"] == 3
    # A committed, part-finished job (4 scenes per shard): the README's rerun command
    # (no --scenes-per-shard) goes on with its layout, and its files give its counts.
    committed = REPO / "datasets" / "v2" / "pile-single"
    old = tmp_path / "old"
    old.mkdir()
    for p in [committed / "config.json", *committed.glob("shard-*.npz")]:
        shutil.copyfile(p, old / p.name)
    argv = ["--scene", "pile", "--view", "single", "--scenes", "40", "--objects", "../shared/objects",
            "--seed", "1", "--out", str(old), *common]
    assert datagen_main(argv) == 0
    want = json.loads((committed / "manifest.json").read_text())
    got = json.loads((old / "manifest.json").read_text())
    # (recorded before the gripper, contact-sampling and table-normals settings: a Panda job
    # with FPS contacts and the normals as estimated)
    older = {"gripper": "panda", "contact_sampling": "fps", "table_normals": False}
    assert got["config"] == {**want["config"], **older} and got["shards"]["files"] == want["shards"]["files"]
    assert (got["shards"]["done"], got["shards"]["total"], got["shards"]["failed"]) == (6, 10, 0)
    w, g = want["settings"]["pile/single"], got["settings"]["pile/single"]
    for key in ("scenes", "labels", "positives", "executed_trials", "reasons"):
        assert g[key] == w[key], key
    assert g["skipped_scenes"] == 0 and got["skipped"] == [] and got["failed"] == []


def test_a_failing_shard_is_recorded_and_the_others_finish(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = datagen.label_scene

    def broken_scene_1(world, config, scene_id, **kwargs):
        if scene_id == 1:
            raise RuntimeError("scene 1 cannot be built")
        return real(world, config, scene_id, **kwargs)

    monkeypatch.setattr(datagen, "label_scene", broken_scene_1)
    argv = ["--scene", "packed", "--scenes", "3", "--points-per-object", "3", "--orientations", "6",
            "--seed", "7", "--workers", "1", "--no-progress", "--out", str(tmp_path)]
    assert datagen_main(argv) == 1  # the job went on to the end and says that a shard failed
    err = capsys.readouterr().err
    assert "1 shards failed" in err and failure_name(1) in err and "scene 1 cannot be built" in err
    assert sorted(p.name for p in tmp_path.glob("shard-*.npz")) == [shard_name(0), shard_name(2)]
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert (m["shards"]["done"], m["shards"]["failed"], m["shards"]["total"]) == (2, 1, 3)
    (failure,) = m["failed"]
    assert failure["index"] == 1 and failure["scenes"] == [1] and failure["file"] == failure_name(1)
    assert failure["error"] == "RuntimeError: scene 1 cannot be built"
    assert "Traceback" in failure["traceback"] and "broken_scene_1" in failure["traceback"]
    recorded = json.loads((tmp_path / failure_name(1)).read_text())
    assert recorded["traceback"] == failure["traceback"]
    assert m["settings"]["packed/single"]["scenes"] == 2

    # Told not to retry, a rerun leaves the failure as it is; by default it retries it.
    before = (tmp_path / failure_name(1)).stat().st_mtime_ns
    m = run_datagen(replace(SMALL, scenes=3), tmp_path, workers=1, progress=False, retry_failed=False)
    assert m["shards"]["failed"] == 1 and (tmp_path / failure_name(1)).stat().st_mtime_ns == before
    monkeypatch.undo()
    m = run_datagen(replace(SMALL, scenes=3), tmp_path, workers=1, progress=False)
    assert (m["shards"]["done"], m["shards"]["failed"], m["failed"]) == (3, 0, [])
    assert not (tmp_path / failure_name(1)).exists()
    assert [e["id"] for i in range(3) for e in read_shard(tmp_path / shard_name(i)).scenes] == [0, 1, 2]


def test_failures_in_worker_processes_are_recorded(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-objects"
    config = replace(SMALL, scenes=2, objects=str(missing))
    m = run_datagen(config, tmp_path / "job", workers=2, progress=False)
    assert (m["shards"]["done"], m["shards"]["failed"]) == (0, 2)
    assert [f["index"] for f in m["failed"]] == [0, 1]
    assert all(str(missing) in f["error"] and "Traceback" in f["traceback"] for f in m["failed"])
    assert sorted(p.name for p in (tmp_path / "job").glob("*.failed.json")) == [failure_name(0), failure_name(1)]


def test_a_scene_that_gives_no_labels_is_counted_as_skipped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def nothing_left(*args, **kwargs):
        raise NotEnoughPointsError("2 points after the outlier filter", field="points", needed=16, got=2)

    monkeypatch.setattr(datagen, "scene_cloud", nothing_left)
    m = run_datagen(replace(SMALL, scenes=1), tmp_path, workers=1, progress=False)
    setting = m["settings"]["packed/single"]
    assert setting["scenes"] == 1 and setting["labels"] == 0
    assert setting["skipped_scenes"] == 1 and setting["skip_reasons"] == {"preprocess": 1}
    assert m["skipped"] == [{"id": 0, "reason": "preprocess",
                             "detail": "NotEnoughPointsError: 2 points after the outlier filter"}]
    shard = read_shard(tmp_path / shard_name(0))
    assert shard.scenes[0]["skipped"]["reason"] == "preprocess" and len(shard.records) == 0
    assert m["shards"]["failed"] == 0


def _fps_reference(points: torch.Tensor, k: int, start: int) -> torch.Tensor:
    """Farthest point sampling written out: each next point is the farthest from those chosen."""
    chosen = [start]
    dist = ((points - points[start]) ** 2).sum(1)
    for _ in range(k - 1):
        chosen.append(int(torch.argmax(dist)))
        dist = torch.minimum(dist, ((points - points[chosen[-1]]) ** 2).sum(1))
    return torch.tensor(chosen)


def test_library_fps_from_a_start_matches_a_brute_force_reference() -> None:
    """Datagen's contact sampling: the library FPS from a drawn start index, on float32
    clouds as datagen has them (in float64), also on a grid full of distance ties."""
    for trial in range(60):
        rng = np.random.default_rng(trial)
        n = int(rng.integers(21, 300))
        pts = (rng.normal(size=(n, 3)) * 0.02 + (0.15, 0.15, 0.08)).astype(np.float32)
        if trial % 3 == 0:
            pts = (np.round(pts / 0.003) * 0.003).astype(np.float32)
        p = torch.from_numpy(pts).double()
        start = int(rng.integers(n))
        assert torch.equal(farthest_point_sampling(p, 20, start=start), _fps_reference(p, 20, start)), trial
    # Per segment: local start indices, results as global indices.
    a, b = p[:40], p[40:]
    got = farthest_point_sampling(p, 5, batch=(torch.arange(len(p)) >= 40).long(), start=torch.tensor([3, 7]))
    assert torch.equal(got, torch.cat([_fps_reference(a, 5, 3), 40 + _fps_reference(b, 5, 7)]))
    # Without a start: the point farthest from the centroid, as before.
    far = int(((p - p.mean(0)) ** 2).sum(1).argmax())
    assert torch.equal(farthest_point_sampling(p, 8), farthest_point_sampling(p, 8, start=far))
    for bad in (-1, len(p), torch.tensor([0, 1])):
        with pytest.raises(InvalidInputError, match="start"):
            farthest_point_sampling(p, 3, start=bad)


def test_labels_for_the_robotiq_2f85_are_decoded_for_its_hand(tmp_path: Path) -> None:
    from orbitgrasp.model.grasp import ROBOTIQ_2F85
    from orbitgrasp.simulator.hand import Hand

    world, table, box = _box_world(tmp_path)
    hand = Hand(world, ROBOTIQ_2F85)
    state = world.save_state()
    contacts = torch.tensor([[0.15, 0.175, 0.10]], dtype=torch.float64)
    normals = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    approaches = torch.tensor([[[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    label, reason, _ = label_grasps(
        world, hand, contacts, normals, approaches, target=box, static_bodies={table}, state=state
    )
    names = [REASONS[i] for i in reason[0]]
    assert label[0].tolist() == [1, 0], names  # top-down holds the 5 cm box; from below meets the table
    world.close()
    with pytest.raises(ValueError, match="gripper"):
        DatagenConfig(gripper="robotiq_3f")
    config = DatagenConfig(scenes=1, gripper="robotiq_2f85")
    assert config.to_dict()["gripper"] == "robotiq_2f85"


def test_levelled_table_normals_are_labelled_and_rebuilt_alike(tmp_path: Path) -> None:
    """``table_normals``: the scene entry records the band, the labels' normals are the
    levelled ones, and the rebuild for training gives the same cloud and normals."""
    from orbitgrasp.model.data.bundle import TrainingBundle
    from orbitgrasp.simulator.prepare import prepare_bundle, scene_cloud

    config = replace(SMALL, scenes=1, points_per_object=8, table_normals=True)
    run_datagen(config, tmp_path / "data", workers=1, progress=False)
    shard = read_shard(tmp_path / "data" / shard_name(0))
    (entry,) = shard.scenes
    assert entry["table_normals"] == {"low": 0.001, "high": 0.015, "nudge": 0.1}
    prepare_bundle([tmp_path / "data"], tmp_path / "bundle.npz", progress=False)
    back = TrainingBundle.load(tmp_path / "bundle.npz")
    points, normals = back.cloud(0)
    rows = back.grasp_row[back.grasp_scene == 0]
    np.testing.assert_allclose(points[rows], shard.records.point, atol=1e-6)
    np.testing.assert_allclose(normals[rows], shard.records.normal, atol=1e-6)
    # the same observation without the step: only normals 1-15 mm above the table differ
    rng = np.random.default_rng(0)
    obs = rng.random((4000, 3)) * [0.3, 0.3, 0.02] + [0.0, 0.0, 0.05]
    cams = np.tile([0.15, -0.4, 0.6], (len(obs), 1))
    plain = scene_cloud(obs, cams, {"std_ratio": 3.0})
    level = scene_cloud(obs, cams, {"std_ratio": 3.0, "table_normals": {"low": 0.001, "high": 0.015, "nudge": 0.1}})
    height = plain.points[:, 2] - 0.05
    changed = (plain.normals != level.normals).any(axis=1)
    assert changed.any() and (height[changed] > 0.001).all() and (height[changed] < 0.015).all()


def test_normal_weighted_contacts_favour_side_faces() -> None:
    """On a cube seen from above (one top face, four sides), FPS spreads contacts over the
    points; the weighted sampler (1 - |n_z| + 0.03) takes the sides about 33 times as often
    per point as the top."""
    from orbitgrasp.simulator.datagen import _sample_contacts

    g = np.linspace(-0.02, 0.02, 9)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    top = np.stack([u, v, np.full_like(u, 0.02)], 1)
    side = np.stack([np.full_like(u, 0.02), u, v], 1)
    pts = torch.from_numpy(np.concatenate([top, side]))
    nrm = np.concatenate([np.tile([0.0, 0, 1], (len(top), 1)), np.tile([1.0, 0, 0], (len(side), 1))])
    rng = np.random.default_rng(0)
    picks = np.concatenate([_sample_contacts(pts, nrm, 20, "normal_weighted", rng).numpy() for _ in range(50)])
    on_side = (picks >= len(top)).mean()
    assert on_side > 0.9  # 33 : 1 weights over equal areas, without replacement
    for kind in ("fps", "normal_weighted"):
        chosen = _sample_contacts(pts, nrm, 20, kind, np.random.default_rng(1))
        assert len(set(chosen.tolist())) == 20  # distinct points
        np.testing.assert_array_equal(_sample_contacts(pts[:5], nrm[:5], 20, kind, rng).numpy(), np.arange(5))
    with pytest.raises(ValueError, match="contact_sampling"):
        DatagenConfig(contact_sampling="uniform")


def test_a_job_recorded_before_the_gripper_setting_resumes_as_a_panda_job(tmp_path: Path) -> None:
    config = DatagenConfig(scene="packed", scenes=1, seed=4)
    old = {k: v for k, v in config.to_dict().items() if k not in ("gripper", "contact_sampling", "table_normals")}
    (tmp_path / "config.json").write_text(json.dumps(old))
    manifest = run_datagen(config, tmp_path, workers=1, progress=False)
    assert manifest["gripper"]["name"] == "panda"
    with pytest.raises(ValueError, match="different job"):
        run_datagen(replace(config, gripper="robotiq_2f85"), tmp_path, workers=1, progress=False)
