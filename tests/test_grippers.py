"""Gripper presets: the registry, the 2F-85's geometry, and the hand built from a spec."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from orbitgrasp.model.collision import CollisionConfig, hand_boxes
from orbitgrasp.model.grasp import GRIPPERS, PANDA, ROBOTIQ_2F85, GripperSpec, gripper_preset


def test_presets_are_registered_by_name() -> None:
    assert GRIPPERS == {"panda": PANDA, "robotiq_2f85": ROBOTIQ_2F85}
    assert gripper_preset("robotiq_2f85") is ROBOTIQ_2F85
    with pytest.raises(ValueError, match="panda, robotiq_2f85"):
        gripper_preset("robotiq_3f")


def test_2f85_geometry_is_the_datasheet_figures() -> None:
    g = ROBOTIQ_2F85
    assert g.max_opening == pytest.approx(0.085)  # stroke
    assert g.tcp_to_hand_origin + g.tip_ahead_of_tcp == pytest.approx(0.163)  # flange to fingertip
    assert g.finger_box[0] == pytest.approx(0.022)  # pad width
    # The finger box reaches from the tips back to the body's front face.
    assert g.tcp_to_hand_origin + g.tip_ahead_of_tcp - g.finger_box[2] == pytest.approx(g.palm_size[2])
    assert g.tcp_offset == pytest.approx(0.085 / 2 - g.contact_clearance)


@pytest.mark.parametrize("name", sorted(GRIPPERS))
def test_collision_palm_is_the_grippers_unless_overridden(name: str) -> None:
    g = GRIPPERS[name]
    centres, halves = hand_boxes(g, CollisionConfig(approach_clearance=0.0))
    np.testing.assert_allclose(2 * halves[3], g.palm_size)
    assert centres[3, 2] == pytest.approx(-g.tcp_to_hand_origin + g.palm_size[2] / 2)
    _, small = hand_boxes(g, CollisionConfig(approach_clearance=0.0, palm_size=(0.01, 0.02, 0.03)))
    np.testing.assert_allclose(2 * small[3], (0.01, 0.02, 0.03))
    # The fingers' far end is at the fingertips.
    assert centres[0, 2] + halves[0, 2] == pytest.approx(g.tip_ahead_of_tcp)


@pytest.mark.parametrize(
    "change",
    [{"max_opening": 0.0}, {"finger_box": (0.02, -0.01, 0.09)}, {"palm_size": (0.1, 0.1)},
     {"tcp_to_hand_origin": float("inf")}, {"contact_clearance": 0.05}],
)
def test_spec_refuses_bad_geometry(change: dict) -> None:
    with pytest.raises(ValueError):
        replace(PANDA, **change)


def test_spec_lengths_become_float_tuples() -> None:
    g = GripperSpec(finger_box=[0.02, 0.01, 0.09], palm_size=np.array([0.06, 0.2, 0.07]))
    assert g.finger_box == (0.02, 0.01, 0.09) and isinstance(g.palm_size, tuple)
    assert hash(g) == hash(replace(g))
