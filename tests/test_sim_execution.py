"""The floating hand and grasp execution in real PyBullet (DIRECT)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from orbitgrasp.model.grasp import GRIPPERS, PANDA, ROBOTIQ_2F85, GripperSpec
from orbitgrasp.simulator.bullet import World, pose
from orbitgrasp.simulator.execution import GraspOutcome, execute_grasp
from orbitgrasp.simulator.hand import HAND_HOME, Hand, box_hand_urdf_text, resolve_hand_urdf

TABLE_Z = 0.05
BOX = (0.05, 0.05, 0.08)  # x, y, z extents (m)

# Hand frames [x, y, z]: z = approach, y = closing direction.
TOP_DOWN = np.column_stack([(1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0)])
SIDE_PLUS_X = np.column_stack([(0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)])


def _box_urdf(folder: Path, size: tuple[float, float, float], mass: float = 0.5) -> Path:
    path = folder / "box.urdf"
    dims = " ".join(str(s) for s in size)
    path.write_text(
        f"""<?xml version="1.0"?><robot name="box"><link name="box">
<inertial><mass value="{mass}"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
<visual><geometry><box size="{dims}"/></geometry></visual>
<collision><geometry><box size="{dims}"/></geometry></collision></link></robot>"""
    )
    return path


def _table_urdf(folder: Path) -> Path:
    path = folder / "table.urdf"
    path.write_text(
        """<?xml version="1.0"?><robot name="table"><link name="table">
<inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>
<collision><origin xyz="0 0 -0.01"/><geometry><box size="1 1 0.02"/></geometry></collision>
</link></robot>"""
    )
    return path


@pytest.fixture(params=["builtin", "shared", "robotiq_2f85"])
def hand_setup(request: pytest.FixtureRequest) -> tuple[Path | None, GripperSpec]:
    if request.param == "builtin":
        return None, PANDA
    if request.param in GRIPPERS:
        return None, GRIPPERS[request.param]  # the hand of boxes built from the spec
    path = request.getfixturevalue("shared_objects") / "panda" / "hand.urdf"
    if not path.exists():
        pytest.skip("no Panda hand in the shared objects")
    return path, PANDA


@pytest.fixture()
def scene(tmp_path: Path, hand_setup: tuple[Path | None, GripperSpec]):
    hand_urdf, spec = hand_setup
    world = World()
    table = world.load_urdf(_table_urdf(tmp_path), pose((0.15, 0.15, TABLE_Z)), fixed=True)
    box = world.load_urdf(_box_urdf(tmp_path, BOX), pose((0.15, 0.15, TABLE_Z + BOX[2] / 2 + 0.0005)))
    world.set_dynamics(box, mass=0.5, lateralFriction=1.0)
    world.step(60)
    hand = Hand(world, spec, urdf=hand_urdf)
    yield world, hand, table, box
    world.close()


def test_tcp_sits_tip_ahead_of_tcp_behind_the_fingertips(scene) -> None:
    world, hand, _, _ = scene
    spec = hand.spec
    t = pose((0.5, 0.5, 0.5), TOP_DOWN)
    hand.teleport(t)
    np.testing.assert_allclose(hand.tcp_pose(), t, atol=1e-9)
    lowest = min(world.aabb(hand.body, j)[0][2] for j in hand.joints)
    # Top-down: the fingertips are the lowest points, tip_ahead_of_tcp below the TCP
    # (AABBs carry PyBullet's collision margin, up to ~4 mm for meshes).
    assert 0.5 - spec.tip_ahead_of_tcp - 5e-3 <= lowest <= 0.5 - spec.tip_ahead_of_tcp + 1e-3
    assert hand.opening() == pytest.approx(spec.max_opening, abs=1e-9)


def test_top_down_grasp_on_a_lone_box_succeeds_and_removes_it(scene) -> None:
    world, hand, table, box = scene
    t = pose((0.15, 0.15, TABLE_Z + BOX[2] - 0.02), TOP_DOWN)
    result = execute_grasp(world, hand, t, static_bodies={table})
    assert result.outcome is GraspOutcome.SUCCESS and result.body == box
    assert result.opening == pytest.approx(BOX[1], abs=3e-3)
    assert box not in world.bodies()
    np.testing.assert_allclose(hand.tcp_pose(), HAND_HOME, atol=1e-9)


def test_side_grasp_lifts_the_box(scene) -> None:
    world, hand, table, box = scene
    # High enough for the hand body (its x extent is vertical here) to clear the table.
    height = max(BOX[2] / 2, hand.spec.palm_size[0] / 2 + 0.005)
    t = pose((0.15, 0.15, TABLE_Z + height), SIDE_PLUS_X)
    result = execute_grasp(world, hand, t, static_bodies={table}, remove_held=False)
    assert result.success and result.body == box


def test_grasp_in_empty_air_fails(scene) -> None:
    world, hand, table, box = scene
    before = world.position(box)
    result = execute_grasp(world, hand, pose((0.05, 0.25, 0.25), TOP_DOWN), static_bodies={table})
    assert result.outcome is GraspOutcome.NOTHING_GRASPED and result.body is None
    np.testing.assert_allclose(world.position(box), before, atol=1e-4)


def test_pregrasp_collision_fails_and_moves_nothing(scene) -> None:
    world, hand, table, box = scene
    before = world.position(box)
    # Off-centre by 3 cm and low: 5 cm back, one open finger is inside the box.
    t = pose((0.15, 0.15 + 0.03, TABLE_Z + 0.02), TOP_DOWN)
    result = execute_grasp(world, hand, t, static_bodies={table})
    assert result.outcome is GraspOutcome.COLLISION_PREGRASP
    assert box in world.bodies()
    np.testing.assert_allclose(world.position(box), before, atol=1e-9)


def test_execution_is_deterministic(tmp_path: Path) -> None:
    def run() -> tuple[str, float]:
        with World() as world:
            table = world.load_urdf(_table_urdf(tmp_path), pose((0.15, 0.15, TABLE_Z)), fixed=True)
            box = world.load_urdf(_box_urdf(tmp_path, BOX), pose((0.15, 0.15, TABLE_Z + BOX[2] / 2 + 0.0005)))
            world.step(60)
            hand = Hand(world)
            # Off-centre and tilted: a grasp whose outcome depends on the physics.
            r = TOP_DOWN @ np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
            res = execute_grasp(world, hand, pose((0.16, 0.15, TABLE_Z + 0.06), r), static_bodies={table})
            return res.outcome.value, res.opening + float(box in world.bodies())

    assert run() == run()


def test_box_hand_has_the_specs_geometry() -> None:
    with World() as world:
        hand = Hand(world, ROBOTIQ_2F85)
        t = pose((0.5, 0.5, 0.5), TOP_DOWN)
        hand.teleport(t)
        spec, eps = ROBOTIQ_2F85, 1e-6
        tip_z = 0.5 - spec.tip_ahead_of_tcp
        palm_lo, palm_hi = world.aabb(hand.body)
        flange_z = 0.5 + spec.tcp_to_hand_origin
        # Top-down: the body spans the flange to palm_size[2] below it; y is the closing axis (-y of the world).
        np.testing.assert_allclose(palm_hi - palm_lo, np.array(spec.palm_size), atol=eps)
        assert palm_hi[2] == pytest.approx(flange_z, abs=eps)
        inner = []
        for j in hand.joints:
            lo, hi = world.aabb(hand.body, j)
            assert lo[2] == pytest.approx(tip_z, abs=eps)
            assert hi[0] - lo[0] == pytest.approx(spec.finger_box[0], abs=eps)
            assert hi[1] - lo[1] == pytest.approx(spec.finger_box[1], abs=eps)
            inner.append(lo[1] if lo[1] > 0.5 else hi[1])
        assert abs(inner[0] - inner[1]) == pytest.approx(spec.max_opening, abs=eps)


def test_the_panda_folder_hand_is_only_for_the_panda(shared_objects: Path) -> None:
    assert resolve_hand_urdf(None, shared_objects, ROBOTIQ_2F85) is None
    assert resolve_hand_urdf("builtin", shared_objects, PANDA) is None
    with pytest.raises(ValueError, match="ahead of the body"):
        box_hand_urdf_text(replace(ROBOTIQ_2F85, palm_size=(0.08, 0.14, 0.2)))
