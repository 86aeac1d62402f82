"""Object sets and clutter scenes in real PyBullet (DIRECT): loading, determinism, rebuilds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from orbitgrasp.simulator.bullet import World, pose
from orbitgrasp.simulator.objects import (
    DEFAULT_COUNTS,
    ObjectSet,
    resolve,
    table_urdf,
    tray_urdf,
)
from orbitgrasp.simulator.scene import (
    TABLE_HEIGHT,
    WORKSPACE_SIZE,
    ObjectPlacement,
    Scene,
    SceneSpec,
)


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private cache root, also as ``$ORBITGRASP_CACHE``."""
    root = tmp_path / "cache"
    monkeypatch.setenv("ORBITGRASP_CACHE", str(root))
    return root


@pytest.fixture
def world():
    w = World(egl=False)
    yield w
    w.close()


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _obj_vertices(path: Path) -> np.ndarray:
    rows = [line.split()[1:4] for line in path.read_text().splitlines() if line.startswith("v ")]
    return np.asarray(rows, dtype=np.float64)


def _min_horizontal_width(v: np.ndarray) -> float:
    angles = np.radians(np.arange(0.0, 180.0, 0.5))
    directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    proj = v[:, :2] @ directions.T
    return float((proj.max(axis=0) - proj.min(axis=0)).min())


def _ray_hit(w: World, start, end) -> tuple[int, np.ndarray]:
    r = w.p.rayTest(list(start), list(end))[0]
    return r[0], np.asarray(r[3])


def _inside_workspace(w: World, scene: Scene) -> bool:
    c = np.array([w.position(b) for b in scene.object_bodies()])
    lo = np.array([0.0, 0.0, TABLE_HEIGHT])
    hi = lo + WORKSPACE_SIZE
    return bool(((c >= lo) & (c <= hi)).all())


def _generate(kind: str, objects: ObjectSet, count: int, seed: int, root: Path | None = None):
    with World(egl=False) as w:
        scene = Scene(w, root)
        spec = scene.generate(kind, objects, count, np.random.default_rng(seed), seed=seed)
        assert _inside_workspace(w, scene)
        return spec, [w.link_pose(b) for b in scene.object_bodies()]


# -- object sets ------------------------------------------------------------------------


def test_shared_folder_sets(shared_objects: Path) -> None:
    pile = ObjectSet.from_folder(shared_objects, "pile", "test")
    packed = ObjectSet.from_folder(shared_objects, "packed", "test")
    assert len(pile) == 40 and len(packed) == 16
    names = [m.urdf.name for m in pile.models]
    assert names == sorted(names)
    assert all(m.urdf.is_file() and m.scale == 1.0 for m in pile.models)
    blocks = ObjectSet.from_folder(shared_objects, "blocks", "test")
    assert len(blocks) == 5 and all(m.scale == 1.67 for m in blocks.models)
    assert len(resolve(shared_objects, "packed", "test")) == 16
    assert len(resolve(shared_objects / "blocks", "pile", "test")) == 5


def test_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "pile" / "test")):
        ObjectSet.from_folder(tmp_path, "pile", "test")
    (tmp_path / "pile" / "test").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"no \*\.urdf"):
        ObjectSet.from_folder(tmp_path, "pile", "test")
    with pytest.raises(ValueError, match="scene"):
        ObjectSet.from_folder(tmp_path, "heap", "test")


def test_builtin_deterministic_and_splits_differ(tmp_path: Path) -> None:
    a = ObjectSet.builtin("pile", "test", seed=3, count=12, cache_dir=tmp_path / "a")
    b = ObjectSet.builtin("pile", "test", seed=3, count=12, cache_dir=tmp_path / "b")
    folder_a, folder_b = a.models[0].urdf.parent, b.models[0].urdf.parent
    assert folder_a.name == "builtin-pile-test-3-12"
    assert _files(folder_a) == _files(folder_b)
    assert len(a) == 12 and [m.name for m in a.models] == sorted(m.name for m in a.models)
    # reused, not regenerated
    mtime = a.models[0].urdf.stat().st_mtime_ns
    assert ObjectSet.builtin("pile", "test", seed=3, count=12, cache_dir=tmp_path / "a") == a
    assert a.models[0].urdf.stat().st_mtime_ns == mtime
    train = ObjectSet.builtin("pile", "train", seed=3, count=12, cache_dir=tmp_path / "a")
    objs_test = {m.urdf.with_suffix(".obj").read_bytes() for m in a.models}
    objs_train = {m.urdf.with_suffix(".obj").read_bytes() for m in train.models}
    assert not objs_test & objs_train
    other_seed = ObjectSet.builtin("pile", "test", seed=4, count=12, cache_dir=tmp_path / "a")
    assert _files(other_seed.models[0].urdf.parent) != _files(folder_a)
    assert not list((tmp_path / "a" / "objects").glob(".*"))  # no temporary folders left


@pytest.mark.parametrize("scene_kind", ["pile", "packed"])
def test_builtin_shapes_fit_the_hand(tmp_path: Path, scene_kind: str) -> None:
    objects = ObjectSet.builtin(scene_kind, "train", count=40, cache_dir=tmp_path)
    allowed = {"pile": {"box", "cylinder", "hull"}, "packed": {"box", "cylinder", "prism"}}[
        scene_kind
    ]
    kinds = set()
    for m in objects.models:
        kinds.add(m.name.split("_", 1)[1])
        v = _obj_vertices(m.urdf.with_suffix(".obj"))
        width = _min_horizontal_width(v)
        height = v[:, 2].max() - v[:, 2].min()
        assert 0.0295 <= width <= 0.0605, (m.name, width)
        assert 0.0295 <= height <= 0.1205, (m.name, height)
        assert np.abs(v.mean(axis=0)).max() < 0.03  # centred near the COM
        if scene_kind == "packed":  # flat bottom: stands upright
            assert np.sum(np.isclose(v[:, 2], v[:, 2].min(), atol=1e-6)) >= 3
    assert kinds == allowed


def test_resolve_builtin_defaults(cache: Path) -> None:
    objects = resolve(None, "packed", "test")
    assert len(objects) == DEFAULT_COUNTS[("packed", "test")] == 16
    assert objects.models[0].urdf.is_relative_to(cache / "objects")


def test_builtin_table_and_tray_match_vgn(cache: Path, world: World) -> None:
    roots: list[Path | None] = [None]
    shared = Path(__file__).resolve().parents[1].parent / "shared" / "objects"
    if (shared / "setup").is_dir():
        roots.append(shared)
    for root in roots:
        table, table_scale = table_urdf(root)
        tray, tray_scale = tray_urdf(root)
        assert (table_scale, tray_scale) == (0.6, 1.3)
        t = world.load_urdf(table, pose((0.15, 0.15, TABLE_HEIGHT)), scale=table_scale, fixed=True)
        b = world.load_urdf(tray, pose((0.02, 0.02, TABLE_HEIGHT)), scale=tray_scale, fixed=True)
        assert world.p.getDynamicsInfo(t, -1)[0] == 0.0 and world.p.getDynamicsInfo(b, -1)[0] == 0.0
        # table surface at 0.05 over the workspace and beyond
        for x, y in [(0.0, 0.0), (0.3, 0.3), (0.15, 0.15), (-0.3, 0.6)]:
            body, hit = _ray_hit(world, (x, y, 0.5), (x, y, 0.0))
            assert body == t and hit[2] == pytest.approx(TABLE_HEIGHT, abs=1e-4)
        # tray: walls at 0.02 and 0.28, 0.13 m high, open at the top
        for start, expect in [((-0.1, 0.15, 0.1), 0.02), ((0.4, 0.15, 0.1), 0.28)]:
            body, hit = _ray_hit(world, start, (0.15, 0.15, 0.1))
            assert body == b and hit[0] == pytest.approx(expect, abs=1e-3)
        for start, expect in [((0.15, -0.1, 0.1), 0.02), ((0.15, 0.4, 0.1), 0.28)]:
            body, hit = _ray_hit(world, start, (0.15, 0.15, 0.1))
            assert body == b and hit[1] == pytest.approx(expect, abs=1e-3)
        body, hit = _ray_hit(world, (0.021, 0.15, 0.5), (0.021, 0.15, 0.0))
        assert body == b and hit[2] == pytest.approx(TABLE_HEIGHT + 0.13, abs=1e-3)
        assert _ray_hit(world, (0.15, 0.15, 0.5), (0.15, 0.15, 0.0))[0] == t
        world.remove(t)
        world.remove(b)


# -- scenes -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["pile", "packed"])
def test_builtin_scene_deterministic(cache: Path, kind: str) -> None:
    objects = ObjectSet.builtin(kind, "test")
    spec_a, poses_a = _generate(kind, objects, 5, seed=11)
    spec_b, poses_b = _generate(kind, objects, 5, seed=11)
    assert len(spec_a.placements) >= 3
    assert spec_a.to_dict() == spec_b.to_dict()
    assert all(np.array_equal(a, b) for a, b in zip(poses_a, poses_b))
    # the spec holds the settled poses
    for p, t in zip(spec_a.placements, poses_a):
        np.testing.assert_array_equal(p.matrix, t)
    spec_c, _ = _generate(kind, objects, 5, seed=12)
    assert spec_c.to_dict() != spec_a.to_dict()
    if kind == "packed":  # upright on the table
        z_axes = np.array([t[:3, 2] for t in poses_a])
        assert np.mean(z_axes[:, 2] > np.cos(np.radians(20))) >= 0.5
    else:
        scales = [p.scale for p in spec_a.placements]
        assert all(0.8 <= s <= 1.0 for s in scales)


@pytest.mark.parametrize("kind", ["pile", "packed"])
def test_shared_scene_deterministic(shared_objects: Path, kind: str) -> None:
    objects = ObjectSet.from_folder(shared_objects, kind, "test")
    spec_a, poses_a = _generate(kind, objects, 5, seed=5, root=shared_objects)
    spec_b, poses_b = _generate(kind, objects, 5, seed=5, root=shared_objects)
    assert len(spec_a.placements) >= 3
    assert spec_a.to_dict() == spec_b.to_dict()
    assert len(poses_a) == len(poses_b)
    assert all(np.array_equal(a, b) for a, b in zip(poses_a, poses_b))


def test_packed_undoes_touching_placements(cache: Path, world: World) -> None:
    objects = ObjectSet.builtin("packed", "test")
    scene = Scene(world)
    spec = scene.generate("packed", objects, 12, np.random.default_rng(2))
    assert 1 <= len(spec.placements) < 12  # 12 attempts cannot all fit in the 14 cm square
    bodies = scene.object_bodies()
    for a in bodies:  # nothing left interpenetrating
        for c in world.contacts(a):
            assert c.distance > -0.003
    for p in spec.placements:
        assert 0.7 <= p.scale <= 0.8


def test_spec_json_round_trip_and_restore(cache: Path) -> None:
    objects = ObjectSet.builtin("pile", "test")
    spec, poses = _generate("pile", objects, 4, seed=1)
    text = json.dumps(spec.to_dict())
    again = SceneSpec.from_dict(json.loads(text))
    assert again.to_dict() == spec.to_dict()
    with World(egl=False) as w:
        scene = Scene(w)
        bodies = scene.restore(again)
        assert w.sim_time == 0.0
        assert [scene.body_names[b] for b in bodies] == [p.name for p in spec.placements]
        for b, t in zip(bodies, poses):
            np.testing.assert_allclose(w.link_pose(b), t, atol=1e-9)
        # restoring again replaces, and the rebuilt scene is at rest
        bodies = scene.restore(again)
        assert len(scene.object_bodies()) == len(spec.placements)
        assert scene.wait_for_rest(0.5)
        for b, t in zip(bodies, poses):
            np.testing.assert_allclose(w.link_pose(b)[:3, 3], t[:3, 3], atol=5e-3)


def test_placement_validation() -> None:
    with pytest.raises(ValueError, match="16"):
        ObjectPlacement.from_dict({"name": "a", "urdf": "a.urdf", "scale": 1.0, "pose": [0.0] * 9})
    with pytest.raises(ValueError, match="kind"):
        SceneSpec.from_dict({"kind": "heap", "seed": 0, "placements": []})


def test_remove_outside_and_clear(cache: Path, world: World) -> None:
    objects = ObjectSet.builtin("packed", "test")
    scene = Scene(world)
    table = scene.setup_table()
    urdf = objects.models[0].urdf
    inside = scene.add_object(urdf, pose((0.15, 0.15, 0.12)), 1.0)
    beside = scene.add_object(urdf, pose((0.40, 0.15, 0.12)), 1.0)
    below = scene.add_object(urdf, pose((0.15, 0.15, -0.2)), 1.0)
    assert world.p.getDynamicsInfo(inside, -1)[0] == pytest.approx(0.5)
    assert world.p.getDynamicsInfo(inside, -1)[1] == pytest.approx(1.0)
    assert sorted(scene.remove_outside()) == sorted([beside, below])
    assert scene.object_bodies() == [inside]
    scene.clear()
    assert scene.object_bodies() == [] and world.bodies() == [table]
