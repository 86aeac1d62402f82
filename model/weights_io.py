"""Weights I/O with safetensors: tensors plus the config (JSON) in the file's metadata.

File layout: the ``state_dict`` of :class:`GraspQualityNet` (float tensors as stored),
metadata ``{"format": "orbitgrasp.network/1", "config": <NetworkConfig JSON>, ...user
metadata (str -> str)}``. :func:`load_weights` rebuilds the network from the stored
config and refuses missing/unexpected keys and shape mismatches with an error naming
them; it never unpickles anything.

Two checksums: :func:`sha256_file` pins a file's bytes (the bundled model's card holds
it); :func:`tensor_checksum` covers the tensors alone, so two files with the same weights
and different cards (a resumed training run's ``wall_s``) share it.
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .config import config_from_dict, config_to_dict
from .network import GraspQualityNet

__all__ = ["FORMAT", "WeightsError", "load_weights", "save_weights", "sha256_file", "tensor_checksum"]

FORMAT = "orbitgrasp.network/1"
_RESERVED = ("format", "config")


class WeightsError(ValueError):
    """A weights file that does not match the network it describes (or is not ours)."""


def save_weights(
    model: GraspQualityNet, path: str | Path, metadata: dict[str, str] | None = None
) -> Path:
    """Write ``model``'s parameters and config to ``path`` (``.safetensors``); returns the path."""
    meta = dict(metadata or {})
    for key, value in meta.items():
        if key in _RESERVED:
            raise ValueError(f"metadata key {key!r} is reserved")
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError("metadata must map str to str")
    meta["format"] = FORMAT
    meta["config"] = json.dumps(config_to_dict(model.config), sort_keys=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    path = Path(path)
    save_file(tensors, str(path), metadata=meta)
    path.chmod(0o644)  # safetensors writes 0600
    return path


def load_weights(
    path: str | Path, *, device: str | torch.device = "cpu"
) -> tuple[GraspQualityNet, dict[str, str]]:
    """``(model in eval mode, user metadata)`` from a file written by :func:`save_weights`.

    Raises:
        WeightsError: not an OrbitGrasp network file, unknown config keys, missing or
            unexpected tensors, or a tensor whose shape differs from the config's network.
    """
    with safe_open(str(path), framework="pt", device="cpu") as f:
        meta = dict(f.metadata() or {})
        if meta.get("format") != FORMAT:
            raise WeightsError(f"{path}: not an {FORMAT} file (format={meta.get('format')!r})")
        try:
            config = config_from_dict(json.loads(meta["config"]))
        except (KeyError, ValueError, TypeError) as exc:
            raise WeightsError(f"{path}: bad config in metadata: {exc}") from exc
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    model = GraspQualityNet(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise WeightsError(
            f"{path}: missing tensors {missing[:10]}, unexpected tensors {unexpected[:10]}"
        )
    bad = [
        f"{k}: file {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
        for k, v in tensors.items()
        if v.shape != expected[k].shape
    ]
    if bad:
        raise WeightsError(f"{path}: shape mismatch: {'; '.join(bad[:10])}")
    model.load_state_dict(tensors, strict=True)
    user = {k: v for k, v in meta.items() if k not in _RESERVED}
    return model.to(device).eval(), user


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file (for pinning released weights)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def tensor_checksum(path: str | Path) -> str:
    """Hex SHA-256 of the tensors of a ``.safetensors`` file, without its metadata.

    The hash runs over the tensors in sorted name order; each adds one line
    ``["name", "dtype", [shape]]`` (JSON, the file's dtype names such as ``"F32"``) and then
    its raw little-endian bytes as stored. Equal for two files whose tensors are equal
    whatever their metadata (model card, ``wall_s``); any changed value, dtype, shape or
    name changes it.

    Raises:
        WeightsError: not a readable safetensors file (bad header, data past its end).
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        f.seek(0)
        try:
            (n,) = struct.unpack("<Q", f.read(8))
            if n > size - 8:
                raise ValueError(f"header of {n} bytes in a file of {size}")
            header = json.loads(f.read(n))
            base = 8 + n
            for name in sorted(k for k in header if k != "__metadata__"):
                info = header[name]
                begin, end = (int(x) for x in info["data_offsets"])
                if not 0 <= begin <= end <= size - base:
                    raise ValueError(f"tensor {name!r} lies outside the file")
                h.update(json.dumps([name, info["dtype"], info["shape"]]).encode() + b"\n")
                f.seek(base + begin)
                h.update(f.read(end - begin))
        except (struct.error, ValueError, KeyError, TypeError) as exc:
            raise WeightsError(f"{path}: not a safetensors file: {exc}") from exc
    return h.hexdigest()
