"""safetensors weights: round trip, metadata, checksums, refusals."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from orbitgrasp.model.benchmarks.network import synthetic_neighbourhoods
from orbitgrasp.model.config import get_preset
from orbitgrasp.model.network import GraspQualityNet
from orbitgrasp.model.weights import WeightsError, load_weights, save_weights, sha256_file


@pytest.fixture
def model():
    torch.manual_seed(0)
    return GraspQualityNet(get_preset("tiny")).eval()


def test_round_trip(tmp_path, model):
    path = save_weights(model, tmp_path / "net.safetensors", {"trained_on": "nothing"})
    loaded, meta = load_weights(path)
    assert meta == {"trained_on": "nothing"}
    assert loaded.config == model.config and not loaded.training
    p, n, b = synthetic_neighbourhoods(2, 80)
    with torch.no_grad():
        assert torch.equal(loaded(p, n, b), model(p, n, b))
    assert len(sha256_file(path)) == 64 and sha256_file(path) == sha256_file(path)


def test_config_is_json_in_metadata(tmp_path, model):
    path = save_weights(model, tmp_path / "net.safetensors")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    assert meta["format"] == "orbitgrasp.network/1"
    assert json.loads(meta["config"])["lmax"] == model.config.lmax


def test_reserved_metadata_refused(tmp_path, model):
    with pytest.raises(ValueError, match="reserved"):
        save_weights(model, tmp_path / "x.safetensors", {"config": "{}"})


def _rewrite(src, dst, *, tensors=None, meta=None):
    with safe_open(str(src), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
        m = dict(f.metadata())
    t = tensors(t) if tensors else t
    m = meta(m) if meta else m
    save_file(t, str(dst), metadata=m)
    return dst


def test_refusals(tmp_path, model):
    good = save_weights(model, tmp_path / "good.safetensors")
    with pytest.raises(WeightsError, match="unexpected tensors"):
        load_weights(
            _rewrite(
                good,
                tmp_path / "a.safetensors",
                tensors=lambda t: {**t, "extra.weight": torch.zeros(1)},
            )
        )
    first = next(iter(model.state_dict()))
    with pytest.raises(WeightsError, match="missing tensors"):
        load_weights(
            _rewrite(
                good,
                tmp_path / "b.safetensors",
                tensors=lambda t: {k: v for k, v in t.items() if k != first},
            )
        )
    with pytest.raises(WeightsError, match="shape mismatch"):
        load_weights(
            _rewrite(
                good,
                tmp_path / "c.safetensors",
                tensors=lambda t: {**t, first: torch.zeros(3, 3, 3)},
            )
        )

    def bad_cfg(m):
        cfg = json.loads(m["config"])
        cfg["bogus"] = 1
        return {**m, "config": json.dumps(cfg)}

    with pytest.raises(WeightsError, match="bogus"):
        load_weights(_rewrite(good, tmp_path / "d.safetensors", meta=bad_cfg))
    with pytest.raises(WeightsError, match="not an"):
        load_weights(
            _rewrite(good, tmp_path / "e.safetensors", meta=lambda m: {**m, "format": "other"})
        )
    # a config that disagrees with the stored tensors (12 channels stored, 8 declared)
    other = save_weights(
        GraspQualityNet(get_preset("tiny").replace(sphere_channels=12)), tmp_path / "f.safetensors"
    )

    def declare_8(m):
        return {**m, "config": json.dumps({**json.loads(m["config"]), "sphere_channels": 8})}

    with pytest.raises(WeightsError, match="shape mismatch"):
        load_weights(_rewrite(other, tmp_path / "g.safetensors", meta=declare_8))
