"""The bundled default model: what the service and the benchmark load unless told otherwise.

The weights are :data:`DEFAULT_WEIGHTS` (safetensors) and their model card is
:data:`DEFAULT_CARD` (JSON: preset, data, training, validation, benchmark results,
equivariance error, and the weights' SHA-256). Loading the default checks the file
against the card's checksum, so a damaged or replaced file is refused rather than served
under the card's name. The card served with any loaded model also holds
``tensor_sha256``, the checksum of the tensors alone (:func:`~.weights_io.tensor_checksum`):
equal for two files with the same weights and different metadata.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from .config import config_to_dict
from .cpu import resolve_precision
from .detection import Detector
from .grasp import GRIPPERS
from .weights_io import WeightsError, load_weights, sha256_file, tensor_checksum

__all__ = ["DEFAULT_CARD", "DEFAULT_WEIGHTS", "default_card", "load_detector"]

#: The shipped, trained default weights.
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.safetensors"
#: Their model card.
DEFAULT_CARD = Path(__file__).parent / "weights" / "default.json"


def default_card() -> dict[str, Any]:
    """The bundled model's card (:data:`DEFAULT_CARD`), as stored."""
    return json.loads(DEFAULT_CARD.read_text())


def _trained_gripper(card: dict[str, Any]) -> str:
    """The gripper preset the weights were trained for: the card's (or the training card in
    the file's metadata), ``panda`` when neither names one."""
    if "gripper" in card:
        return str(card["gripper"])
    try:
        return str(json.loads(card.get("metadata", {}).get("card", "{}")).get("gripper", "panda"))
    except ValueError:
        return "panda"


def load_detector(
    path: Path | None = None, *, device: str = "cpu", precision: str = "fp32"
) -> tuple[Detector, dict[str, Any]]:
    """The detector for the weights at ``path`` (default: the bundled model) and its model card.

    ``precision`` is that of the network's per-edge matmuls (``fp32``, ``bf16`` or ``auto``:
    bf16 only where the hardware has bf16 matmuls, :func:`orbitgrasp.model.cpu.resolve_precision`);
    the card's ``edge_precision`` says which one runs. float32 (the default) gives the same
    answers on every machine; bf16 deviates by about 5e-3 of the outputs' range.

    The card has at least ``name``, ``version``, ``trained``, ``parameters``, ``config``,
    ``sha256`` (of the file), ``tensor_sha256`` (of its tensors alone) and ``gripper`` (the
    preset its training labels were for, the service's default gripper). For the bundled model it is :data:`DEFAULT_CARD`; for other files it
    is built from the file's metadata (``metadata`` holds all of it).

    Raises:
        FileNotFoundError: the weights do not exist.
        WeightsError: the bundled weights do not match their card's checksum, or the
            file is not an OrbitGrasp network.
    """
    bundled = path is None
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.exists():
        raise FileNotFoundError(f"model weights not found: {path}")
    digest = sha256_file(path)
    if bundled:
        card = default_card()
        if card.get("sha256") != digest:
            raise WeightsError(
                f"{path} does not match its model card {DEFAULT_CARD.name} "
                f"(sha256 {digest}, the card says {card.get('sha256')})"
            )
    network, metadata = load_weights(path)
    if not bundled:
        card = {
            "name": metadata.get("name", path.stem),
            "version": metadata.get("version", "unknown"),
            "trained": True,
            "metadata": metadata,
        }
    card = {
        **card,
        "gripper": _trained_gripper(card),
        "parameters": network.num_parameters(),
        "config": config_to_dict(network.config),
        "sha256": digest,
        "tensor_sha256": tensor_checksum(path),
    }
    if card["gripper"] not in GRIPPERS:
        raise WeightsError(f"{path}: trained for gripper {card['gripper']!r}, not one of {', '.join(sorted(GRIPPERS))}")
    edge = resolve_precision(precision, device)
    network.set_edge_dtype(torch.bfloat16 if edge == "bf16" else None)
    card["edge_precision"] = edge
    return Detector(network, device=device), card
