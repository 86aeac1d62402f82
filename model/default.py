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

__all__ = ["BUNDLED_MODELS", "DEFAULT_CARD", "DEFAULT_WEIGHTS", "bundled_model", "default_card", "load_detector"]

_WEIGHTS_DIR = Path(__file__).parent / "weights"
#: The shipped, trained default weights (Franka Panda hand).
DEFAULT_WEIGHTS = _WEIGHTS_DIR / "default.safetensors"
#: Their model card.
DEFAULT_CARD = _WEIGHTS_DIR / "default.json"

#: The bundled models by name: ``default`` (``cpu-l2m2``, trained on Panda labels),
#: ``robotiq_2f85`` (fine-tuned from it on Robotiq 2F-85 labels) and ``cpu_l3m2`` (the
#: lmax-3 CPU preset on Panda labels: better on packed validation scenes, about 1.7x the
#: default's forward time). Each is ``<name>.safetensors`` with its card ``<name>.json``
#: in ``model/weights``.
BUNDLED_MODELS = ("default", "robotiq_2f85", "cpu_l3m2")


def bundled_model(name: str = "default") -> tuple[Path, Path]:
    """``(weights, card)`` of a bundled model.

    Raises:
        ValueError: not one of :data:`BUNDLED_MODELS`.
    """
    if name not in BUNDLED_MODELS:
        raise ValueError(f"no bundled model {name!r}; bundled: {', '.join(BUNDLED_MODELS)}")
    if name == "default":
        return DEFAULT_WEIGHTS, DEFAULT_CARD
    return _WEIGHTS_DIR / f"{name}.safetensors", _WEIGHTS_DIR / f"{name}.json"


def default_card(name: str = "default") -> dict[str, Any]:
    """A bundled model's card (default: :data:`DEFAULT_CARD`), as stored."""
    return json.loads(bundled_model(name)[1].read_text())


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
    path: Path | None = None, *, model: str = "default", device: str = "cpu", precision: str = "fp32"
) -> tuple[Detector, dict[str, Any]]:
    """The detector for the weights at ``path`` (default: the bundled ``model``, one of
    :data:`BUNDLED_MODELS`) and its model card.

    ``precision`` is that of the network's per-edge matmuls (``fp32``, ``bf16`` or ``auto``:
    bf16 only where the hardware has bf16 matmuls, :func:`orbitgrasp.model.cpu.resolve_precision`);
    the card's ``edge_precision`` says which one runs. float32 (the default) gives the same
    answers on every machine; bf16 deviates by about 5e-3 of the outputs' range.

    The card has at least ``name``, ``version``, ``trained``, ``parameters``, ``config``,
    ``sha256`` (of the file), ``tensor_sha256`` (of its tensors alone) and ``gripper`` (the
    preset its training labels were for, the service's default gripper). For a bundled
    model it is its stored card (:func:`default_card`); for other files it is built from
    the file's metadata (``metadata`` holds all of it).

    Raises:
        FileNotFoundError: the weights do not exist.
        WeightsError: the bundled weights do not match their card's checksum, or the
            file is not an OrbitGrasp network.
    """
    bundled = path is None
    card_path = None
    if bundled:
        path, card_path = bundled_model(model)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"model weights not found: {path}")
    digest = sha256_file(path)
    if card_path is not None:
        card = json.loads(card_path.read_text())
        if card.get("sha256") != digest:
            raise WeightsError(
                f"{path} does not match its model card {card_path.name} "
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
