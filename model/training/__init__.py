"""Training the grasp-quality network from a bundle of labelled grasps (no simulator needed).

- :mod:`.dataset`: one neighbourhood per labelled object (built like inference contexts),
  its grasps as orbit targets; rotation about z as augmentation.
- :mod:`.trainer`: balanced BCE on orbit logits, AdamW + warm-up + cosine, clipping,
  validation (loss, accuracy, average precision), atomic checkpoints and exact resume,
  CSV log and PNG curves, the final weights with their model card.
- :mod:`.cli`: ``orbitgrasp train`` and ``orbitgrasp evaluate`` (weights scored on a
  bundle's held-out grasps).
"""

from .dataset import Example, build_examples, rotate_about_z, split_scenes
from .trainer import (
    TrainConfig,
    Trainer,
    average_precision,
    balanced_bce,
    evaluate,
    example_logits,
    held_out_examples,
)

__all__ = [
    "Example",
    "TrainConfig",
    "Trainer",
    "average_precision",
    "balanced_bce",
    "build_examples",
    "evaluate",
    "example_logits",
    "held_out_examples",
    "rotate_about_z",
    "split_scenes",
]
