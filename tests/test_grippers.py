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


# --------------------------------------------------------------------------- the service


def _options_config(options):
    from orbitgrasp.service.core import DetectCall, model_arguments

    return model_arguments(DetectCall(np.zeros((2, 3), np.float32), None, options))[1]


def test_request_preset_then_field_overrides_reach_the_detector() -> None:
    from orbitgrasp.service.schemas import GraspOptions

    assert _options_config(GraspOptions()).gripper == PANDA
    config = _options_config(GraspOptions.model_validate({"gripper": {"preset": "robotiq_2f85"}}))
    assert config.gripper == ROBOTIQ_2F85
    assert config.collision == CollisionConfig()  # the palm box: the 2F-85's own (GripperSpec.palm_size)
    config = _options_config(GraspOptions.model_validate({"gripper": {"preset": "robotiq_2f85", "finger_depth": 0.03}}))
    assert config.gripper == replace(ROBOTIQ_2F85, finger_depth=0.03)


def test_the_default_gripper_is_the_served_models(tmp_path) -> None:
    """A model trained on 2F-85 labels says so in its card, and the service decodes for that
    hand unless the request names another."""
    from orbitgrasp.model.config import get_preset
    from orbitgrasp.model.default import load_detector
    from orbitgrasp.model.network import GraspQualityNet
    from orbitgrasp.model.weights_io import WeightsError, save_weights
    from orbitgrasp.service.core import DetectCall, model_arguments
    from orbitgrasp.service.schemas import GraspOptions

    net = GraspQualityNet(get_preset("tiny"))
    save_weights(net, tmp_path / "r.safetensors", {"card": '{"gripper": "robotiq_2f85"}'})
    save_weights(net, tmp_path / "old.safetensors", {"card": "{}"})
    save_weights(net, tmp_path / "odd.safetensors", {"card": '{"gripper": "robotiq_3f"}'})
    assert load_detector(tmp_path / "r.safetensors")[1]["gripper"] == "robotiq_2f85"
    assert load_detector(tmp_path / "old.safetensors")[1]["gripper"] == "panda"
    assert load_detector()[1]["gripper"] == "panda"
    with pytest.raises(WeightsError, match="robotiq_3f"):
        load_detector(tmp_path / "odd.safetensors")

    def config(options, default):
        return model_arguments(DetectCall(np.zeros((2, 3), np.float32), None, options), default)[1]

    assert config(GraspOptions(), "robotiq_2f85").gripper == ROBOTIQ_2F85
    named = GraspOptions.model_validate({"gripper": {"preset": "panda"}})
    assert config(named, "robotiq_2f85").gripper == PANDA
    deeper = GraspOptions.model_validate({"gripper": {"finger_depth": 0.03}})
    assert config(deeper, "robotiq_2f85").gripper == replace(ROBOTIQ_2F85, finger_depth=0.03)


def test_the_bundled_2f85_model_is_served_benchmarked_and_decoded_for_its_hand() -> None:
    import argparse

    from orbitgrasp.cli import serve_settings
    from orbitgrasp.model.detection import DetectionConfig
    from orbitgrasp.simulator.planners import ModelPlanner, make_planner

    settings = serve_settings(argparse.Namespace(model="robotiq_2f85", host=None, port=None))
    assert settings.model == "robotiq_2f85" and settings.model_path is None
    by_path = serve_settings(argparse.Namespace(model="runs/x/model.safetensors", host=None, port=None))
    assert by_path.model == "default" and str(by_path.model_path) == "runs/x/model.safetensors"
    planner = make_planner("model:robotiq_2f85")
    assert planner.name == "model:robotiq_2f85" and planner.card["gripper"] == "robotiq_2f85"
    assert planner.config.gripper == ROBOTIQ_2F85  # no config given: the model's hand
    assert ModelPlanner(model="robotiq_2f85", config=DetectionConfig()).config.gripper == PANDA
    assert make_planner("model").config.gripper == PANDA
    with pytest.raises(ValueError, match="bundled"):
        make_planner("model:robotiq_3f")


def test_every_transport_takes_the_preset() -> None:
    from pydantic import ValidationError

    from orbitgrasp.service._proto import grasps_pb2
    from orbitgrasp.service.codec import options_from_query
    from orbitgrasp.service.errors import ServiceError
    from orbitgrasp.service.grpc_server import options_from_proto
    from orbitgrasp.service.schemas import GraspOptions

    by_query, _ = options_from_query([("gripper_preset", "robotiq_2f85"), ("gripper_max_opening", "0.07")])
    by_grpc = options_from_proto(grasps_pb2.DetectRequest(gripper=grasps_pb2.Gripper(preset="robotiq_2f85",
                                                                                     max_opening=0.07)))
    assert by_query.gripper == by_grpc.gripper
    assert _options_config(by_query).gripper == replace(ROBOTIQ_2F85, max_opening=0.07)
    with pytest.raises(ValidationError, match="panda"):
        GraspOptions.model_validate({"gripper": {"preset": "robotiq_3f"}})
    with pytest.raises(ServiceError) as info:
        options_from_query([("gripper_preset", "robotiq_3f")])
    assert info.value.field == "gripper_preset"


def test_service_decodes_grasps_for_the_preset(server_url: str) -> None:
    """A live server: the 2F-85's grasps open 8.5 cm and put the TCP 3.45 cm from the contact."""
    import httpx

    from orbitgrasp.model.synthetic import synthetic_depth_scene

    scene = synthetic_depth_scene(seed=1)
    points = scene.points[np.random.default_rng(0).permutation(len(scene.points))[:4000]]
    base = {"camera_position": scene.camera_position.tolist(), "num_centers": 2, "min_quality": 0.0,
            "top_k": 5, "table_height": 0.05, "table_collision": False, "collision_check": False}
    answers = {}
    for name in ("panda", "robotiq_2f85"):
        body = {"points": points.tolist(), **base, "gripper": {"preset": name}}
        r = httpx.post(f"{server_url}/v1/grasps", json=body, timeout=120)
        assert r.status_code == 200, r.text
        answers[name] = r.json()["grasps"]
        spec = GRIPPERS[name]
        assert answers[name]
        for g in answers[name]:
            assert g["width"] == pytest.approx(spec.max_opening)
            tcp = np.asarray(g["contact"]) - spec.tcp_offset * np.asarray(g["normal"])
            np.testing.assert_allclose(g["position"], tcp, atol=1e-5)
    # The same network: the same contacts, and the grasps differ by the TCP offset only.
    assert [g["contact"] for g in answers["panda"]] == [g["contact"] for g in answers["robotiq_2f85"]]
    r = httpx.post(f"{server_url}/v1/grasps", json={"points": points.tolist(), "gripper": {"preset": "x"}}, timeout=60)
    assert r.status_code == 422 and r.json()["field"] == "gripper.preset", r.text


# --------------------------------------------------------------------------- the client


def test_client_preset_names_are_the_servers() -> None:
    from orbitgrasp.service.schemas import GRIPPER_PRESETS as SERVED
    from orbitgrasp_client._constants import GRIPPER_PRESETS

    assert GRIPPER_PRESETS == tuple(GRIPPERS) == SERVED


def test_client_cli_gripper_reaches_the_service(server_url: str, tmp_path, capsys) -> None:
    from orbitgrasp.model.synthetic import synthetic_depth_scene
    from orbitgrasp_client import DetectResponse
    from orbitgrasp_client.cli import main as cli_main

    scene = synthetic_depth_scene(seed=2)
    cloud = tmp_path / "scene.npy"
    np.save(cloud, scene.points[np.random.default_rng(0).permutation(len(scene.points))[:3000]])
    out = tmp_path / "out.json"
    camera = ",".join(f"{v:.4f}" for v in scene.camera_position)
    rc = cli_main(["--url", server_url, "detect", str(cloud), "--gripper", "robotiq_2f85", "--camera", camera,
                   "--num-centers", "2", "--min-quality", "0", "--table-height", "0.05", "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    grasps = DetectResponse.model_validate_json(out.read_text()).grasps
    assert grasps and all(g.width == pytest.approx(ROBOTIQ_2F85.max_opening) for g in grasps)
    with pytest.raises(SystemExit):
        cli_main(["detect", str(cloud), "--gripper", "robotiq_3f"])
