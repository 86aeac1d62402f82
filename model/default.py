"""The bundled default model: what the service and the benchmark load unless told otherwise.

Until a trained model is shipped in ``model/weights/``, the default is a clearly labelled
untrained placeholder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_WEIGHTS", "describe_default_model"]

#: Where the shipped, trained default weights live (absent until one is trained).
DEFAULT_WEIGHTS = Path(__file__).parent / "weights" / "default.safetensors"


def describe_default_model(path: Path | None = None) -> dict[str, Any]:
    """The model card of the weights at ``path`` (default: the bundled model)."""
    path = path or DEFAULT_WEIGHTS
    if not path.exists():
        return {
            "name": "untrained-placeholder",
            "trained": False,
            "version": "0",
            "note": "No trained weights are bundled yet; predictions are not meaningful.",
        }
    raise NotImplementedError("loading trained weights lands with the network")
