"""The service's one model instance and the request -> detection call around it."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from orbitgrasp.model.benchmarks._synthetic import synthetic_depth_scene
from orbitgrasp.model.detection import Detection, DetectionConfig, Detector

__all__ = ["Predictor"]


class Predictor:
    """Owns the :class:`Detector`; serialises forward passes (one model, one at a time)."""

    def __init__(self, detector: Detector, card: dict[str, Any]) -> None:
        self.detector = detector
        self.card = card
        self._lock = threading.Lock()

    def detect(self, points: np.ndarray, **kwargs: Any) -> Detection:
        with self._lock:
            return self.detector.detect(points, **kwargs)

    def warm_up(self) -> None:
        """One detection on a synthetic tabletop so the first request pays no start-up cost."""
        scene = synthetic_depth_scene(seed=0)
        self.detect(
            scene.points,
            camera_position=scene.camera_position,
            config=DetectionConfig(table_height=scene.table_height),
            num_centers=2,
        )
