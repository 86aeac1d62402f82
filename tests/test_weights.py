"""safetensors weights: round trip, metadata, checksums, refusals."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from orbitgrasp.model.benchmarks.network import synthetic_neighbourhoods
from orbitgrasp.model.config import get_preset
from orbitgrasp.model.network import GraspQualityNet
from orbitgrasp.model.weights_io import (
    WeightsError,
    load_weights,
    save_weights,
    sha256_file,
    tensor_checksum,
)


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


def test_tensor_checksum_ignores_the_card_and_sees_every_tensor(tmp_path, model):
    card = {"name": "n", "training": {"wall_s": 12.3}}
    a = save_weights(model, tmp_path / "a.safetensors", {"card": json.dumps(card)})
    card["training"]["wall_s"] = 45.6  # a resumed run: same tensors, another card
    b = save_weights(model, tmp_path / "b.safetensors", {"card": json.dumps(card)})
    assert sha256_file(a) != sha256_file(b)
    assert tensor_checksum(a) == tensor_checksum(b)
    # The definition: sorted names, each with dtype, shape and bytes.
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        assert t.dtype == torch.float32
        h.update(json.dumps([name, "F32", list(t.shape)]).encode() + b"\n")
        h.update(t.contiguous().numpy().tobytes())
    assert tensor_checksum(a) == h.hexdigest()

    first = next(iter(model.state_dict()))

    def nudged(t):
        changed = t[first].clone()
        changed.view(-1)[0] = torch.nextafter(changed.view(-1)[0], torch.tensor(float("inf")))
        return {**t, first: changed}

    c = _rewrite(a, tmp_path / "c.safetensors", tensors=nudged)  # one value, one ulp
    d = _rewrite(a, tmp_path / "d.safetensors", tensors=lambda t: {**t, first: t[first].double()})
    e = _rewrite(a, tmp_path / "e.safetensors", tensors=lambda t: {**t, first: t[first].reshape(1, -1)})
    f = _rewrite(a, tmp_path / "f.safetensors", tensors=lambda t: {**t, "extra": torch.zeros(0)})
    sums = {tensor_checksum(p) for p in (a, c, d, e, f)}
    assert len(sums) == 5
    (tmp_path / "junk.safetensors").write_bytes(b"\xff" * 64)
    with pytest.raises(WeightsError, match="not a safetensors file"):
        tensor_checksum(tmp_path / "junk.safetensors")
