"""The bundled default model: what the service and the benchmark load unless told otherwise.

Until trained weights are shipped at :data:`DEFAULT_WEIGHTS`, the default is a clearly
labelled **untrained placeholder**: the default preset's network with weights drawn from a
fixed seed (so every process serves the same placeholder), whose predictions mean nothing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from .config import DEFAULT_PRESET, config_to_dict, get_preset
from .detection import Detector
from .network import GraspQualityNet

__all__ = ["DEFAULT_WEIGHTS", "PLACEHOLDER_SEED", "load_detector"]

#: Where the shipped, trained default weights live (absent until one is trained).
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.safetensors"
#: Seed of the untrained placeholder's initial weights.
PLACEHOLDER_SEED = 0


def _placeholder() -> tuple[GraspQualityNet, dict[str, Any]]:
    config = get_preset(DEFAULT_PRESET)
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(PLACEHOLDER_SEED)
        network = GraspQualityNet(config)
    finally:
        torch.random.set_rng_state(state)
    card = {
        "name": "untrained-placeholder",
        "version": "0",
        "trained": False,
        "preset": DEFAULT_PRESET,
        "parameters": network.num_parameters(),
        "config": config_to_dict(config),
        "sha256": None,
        "note": f"No trained weights are bundled yet: random initial weights (seed {PLACEHOLDER_SEED}); "
        "predictions are not meaningful.",
    }
    return network, card


def load_detector(path: Path | None = None, *, device: str = "cpu") -> tuple[Detector, dict[str, Any]]:
    """The detector for the weights at ``path`` (default: the bundled model) and its model card.

    Raises:
        FileNotFoundError: ``path`` is given and does not exist.
    """
    if path is None and not DEFAULT_WEIGHTS.exists():
        network, card = _placeholder()
    else:
        from .weights import load_weights, sha256_file

        path = Path(path or DEFAULT_WEIGHTS)
        if not path.exists():
            raise FileNotFoundError(f"model weights not found: {path}")
        network, metadata = load_weights(path)
        card = {
            "name": metadata.get("name", path.stem),
            "version": metadata.get("version", "unknown"),
            "trained": True,
            "parameters": network.num_parameters(),
            "config": config_to_dict(network.config),
            "sha256": sha256_file(path),
            "metadata": metadata,
        }
    return Detector(network, device=device), card
