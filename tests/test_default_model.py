"""The shipped default model: its card, its checksum, its equivariance, and a refusal of a damaged file."""

from __future__ import annotations

import shutil

import pytest
import torch

from orbitgrasp.model import default
from orbitgrasp.model.benchmarks.network import synthetic_neighbourhoods
from orbitgrasp.model.config import get_preset
from orbitgrasp.model.orbit import orbit_directions, orbit_logits
from orbitgrasp.model.testing import INVARIANT, POINTS, VECTORS, assert_equivariant, sh_rep
from orbitgrasp.model.weights_io import WeightsError, sha256_file, tensor_checksum


@pytest.mark.parametrize("name", default.BUNDLED_MODELS)
def test_card_matches_the_weights(name):
    weights, _ = default.bundled_model(name)
    card = default.default_card(name)
    assert card["trained"] is True
    assert card["sha256"] == sha256_file(weights)
    for key in ("name", "version", "preset", "data", "training", "validation", "equivariance"):
        assert card[key], key
    assert weights.stat().st_size <= 30 * 1024 * 1024
    detector, served = default.load_detector(model=name)
    assert served["gripper"] == card.get("gripper", "panda") == ("robotiq_2f85" if name == "robotiq_2f85" else "panda")
    assert detector.network.config == get_preset(card["preset"])
    with pytest.raises(ValueError, match="bundled: default, robotiq_2f85, cpu_l3m2"):
        default.bundled_model("robotiq_3f")


def test_load_detector_serves_the_card():
    detector, card = default.load_detector()
    stored = default.default_card()
    assert card["name"] == stored["name"] and card["version"] == stored["version"]
    assert card["trained"] is True and card["sha256"] == stored["sha256"]
    assert card["tensor_sha256"] == tensor_checksum(default.DEFAULT_WEIGHTS) != card["sha256"]
    assert card["config"] == stored["config"]
    assert detector.network.config == get_preset(stored["preset"])
    assert card["parameters"] == stored["parameters"] == detector.network.num_parameters()
    assert card["edge_precision"] == "fp32"  # the same answers on every machine by default


def test_precision_auto_follows_the_cpu():
    import torch

    from orbitgrasp.model.cpu import resolve_precision

    for asked in ("bf16", "auto"):
        detector, card = default.load_detector(precision=asked)
        want = resolve_precision(asked, "cpu")
        assert card["edge_precision"] == want
        edge = {m.edge_dtype for m in detector.network.modules() if hasattr(m, "edge_dtype")}
        assert edge == {torch.bfloat16 if want == "bf16" else None}


def test_a_damaged_file_is_refused(tmp_path, monkeypatch):
    shipped, damaged = default.DEFAULT_WEIGHTS, tmp_path / "default.safetensors"
    shutil.copyfile(shipped, damaged)
    raw = bytearray(damaged.read_bytes())
    raw[-1] ^= 0x01  # one bit of one weight
    damaged.write_bytes(bytes(raw))
    monkeypatch.setattr(default, "DEFAULT_WEIGHTS", damaged)
    with pytest.raises(WeightsError, match="does not match its model card"):
        default.load_detector()
    assert tensor_checksum(damaged) != tensor_checksum(shipped)


@pytest.mark.parametrize("name", default.BUNDLED_MODELS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_trained_weights_are_equivariant_on_a_real_neighbourhood(dtype, name):
    """Coefficients rotate by Wigner D and orbit qualities stay the same, with the trained weights."""
    detector, _ = default.load_detector(model=name)
    net = detector.network.to(dtype).eval()
    p, n, _ = synthetic_neighbourhoods(1, 400)
    with torch.no_grad():
        err = assert_equivariant(
            lambda p, n: net(p, n), [(p, POINTS), (n, VECTORS)], sh_rep(net.config.lmax),
            dtype=dtype, translate=dtype == torch.float64, trials=2,
        )
        a = orbit_directions(n.to(dtype), 36)
        assert_equivariant(
            lambda p, n, a: orbit_logits(net(p, n), a), [(p, POINTS), (n, VECTORS), (a, VECTORS)],
            INVARIANT, dtype=dtype, translate=dtype == torch.float64, trials=1,
        )
    assert err < (1e-9 if dtype == torch.float64 else 1e-4)


def test_orbitgrasp_models_lists_every_bundled_model_from_its_card(capsys):
    import json

    from orbitgrasp.cli import main

    assert main(["models", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["model"] for r in rows] == list(default.BUNDLED_MODELS)
    for row in rows:
        weights, _ = default.bundled_model(row["model"])
        card = default.default_card(row["model"])
        assert row["sha256"] == card["sha256"] == sha256_file(weights)
        assert row["preset"] == card["preset"] and row["parameters"] == card["parameters"]
        assert row["gripper"] == ("robotiq_2f85" if row["model"] == "robotiq_2f85" else "panda")
    assert main(["models"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in table[1:1 + len(rows)]] == list(default.BUNDLED_MODELS)
    assert "1,372,033" in next(line for line in table if line.startswith("cpu_l3m2"))
