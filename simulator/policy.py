"""Which of a planner's grasps the benchmark's robot executes, and when it looks again first.

A policy acts on any planner's answer (ranked grasps with their qualities and TCP
positions), so the model, the service and the baseline are judged under the same one.

- ``best`` (the default): execute the planner's first grasp (its own ranking); never ask
  for another view.
- ``reference``: the clutter-removal policy of the OrbitGrasp paper's code.
  - pile: the grasp of highest quality; when that quality is below ``review_below``
    (0.95), look again from a new camera first, up to ``max_reviews`` (2) times in a row,
    then execute the most confident grasp over the views taken (nothing has moved between
    them; a new view that finds nothing falls back to the earlier ones);
  - packed: among the grasps above the first of ``thresholds`` that any grasp passes
    (0.98, then 0.95, else all of them), the one of highest quality within
    ``height_band`` (1 cm) below the highest TCP, which favours the top of the pile.

A new view is a ``review`` row of ``grasps.csv``, not an attempt: it costs the round
time, never success rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orbitgrasp.model.detection import Grasps

__all__ = ["POLICIES", "GraspPolicy"]

#: Policy names (``orbitgrasp benchmark --policy``).
POLICIES = ("best", "reference")


@dataclass(frozen=True)
class GraspPolicy:
    """See the module doc. Qualities are the planner's (probabilities for the model)."""

    name: str = "best"
    review_below: float = 0.95
    max_reviews: int = 2
    thresholds: tuple[float, ...] = (0.98, 0.95)
    height_band: float = 0.01  # metres

    def __post_init__(self) -> None:
        if self.name not in POLICIES:
            raise ValueError(f"policy must be one of {', '.join(POLICIES)}, got {self.name!r}")
        if self.max_reviews < 0 or self.height_band < 0:
            raise ValueError("max_reviews and height_band must be >= 0")

    def wants_another_view(self, grasps: Grasps, scene: str, reviews: int) -> bool:
        """Whether to look again before acting, given ``reviews`` new views already taken
        for this attempt; ``grasps`` is non-empty."""
        if self.name != "reference" or scene != "pile" or reviews >= self.max_reviews:
            return False
        return float(np.max(grasps.qualities)) < self.review_below

    def choose(self, grasps: Grasps, scene: str) -> int:
        """Index of the grasp to execute (``grasps`` non-empty, best first by the planner)."""
        if self.name == "best":
            return 0
        q = np.asarray(grasps.qualities, dtype=np.float64)
        if scene == "pile":
            return int(np.argmax(q))
        pool = np.arange(len(q))
        for t in self.thresholds:
            above = np.flatnonzero(q > t)
            if above.size:
                pool = above
                break
        z = np.asarray(grasps.positions, dtype=np.float64)[pool, 2]
        near_top = pool[z >= z.max() - self.height_band]
        return int(near_top[np.argmax(q[near_top])])
