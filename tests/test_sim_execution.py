"""The floating hand and grasp execution in real PyBullet (DIRECT)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orbitgrasp.model.grasp import PANDA
from orbitgrasp.simulator.bullet import World, pose
from orbitgrasp.simulator.execution import GraspOutcome, execute_grasp
from orbitgrasp.simulator.hand import HAND_HOME, Hand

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


@pytest.fixture(params=["builtin", "shared"])
def hand_urdf(request: pytest.FixtureRequest) -> Path | None:
    if request.param == "builtin":
        return None
    path = request.getfixturevalue("shared_objects") / "panda" / "hand.urdf"
    if not path.exists():
        pytest.skip("no Panda hand in the shared objects")
    return path


@pytest.fixture()
def scene(tmp_path: Path, hand_urdf: Path | None):
    world = World()
    table = world.load_urdf(_table_urdf(tmp_path), pose((0.15, 0.15, TABLE_Z)), fixed=True)
    box = world.load_urdf(_box_urdf(tmp_path, BOX), pose((0.15, 0.15, TABLE_Z + BOX[2] / 2 + 0.0005)))
    world.set_dynamics(box, mass=0.5, lateralFriction=1.0)
    world.step(60)
    hand = Hand(world, urdf=hand_urdf)
    yield world, hand, table, box
    world.close()


def test_tcp_sits_one_centimetre_behind_the_fingertips(scene) -> None:
    world, hand, _, _ = scene
    t = pose((0.5, 0.5, 0.5), TOP_DOWN)
    hand.teleport(t)
    np.testing.assert_allclose(hand.tcp_pose(), t, atol=1e-9)
    lowest = min(world.aabb(hand.body, j)[0][2] for j in hand.joints)
    # Top-down: the fingertips are the lowest points, tip_ahead_of_tcp below the TCP
    # (AABBs carry PyBullet's collision margin, up to ~4 mm for meshes).
    assert 0.5 - PANDA.tip_ahead_of_tcp - 5e-3 <= lowest <= 0.5 - PANDA.tip_ahead_of_tcp + 1e-3
    assert hand.opening() == pytest.approx(PANDA.max_opening, abs=1e-9)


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
    t = pose((0.15, 0.15, TABLE_Z + BOX[2] / 2), SIDE_PLUS_X)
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
