"""Limits of a detection request, written once.

The service's request schema (:mod:`orbitgrasp.service.schemas`, and so ``openapi.json``)
refuses values outside them, and the service planner of the benchmark
(:class:`orbitgrasp.simulator.planners.HttpPlanner`) checks its settings against them
before sending. The client SDK, which imports nothing of ours, keeps a copy in
``orbitgrasp_client._constants``; a test compares the two.
"""

from __future__ import annotations

__all__ = [
    "MAX_APPROACH_CLEARANCE",
    "MAX_NUM_CENTERS",
    "MAX_ORBIT_SAMPLES",
    "MAX_TARGET_INDICES",
    "MAX_TOP_K",
    "MIN_NUM_CENTERS",
    "MIN_ORBIT_SAMPLES",
    "MIN_TOP_K",
]

#: ``num_centers``: k neighbourhood centres per request, at least and at most.
MIN_NUM_CENTERS = 1
MAX_NUM_CENTERS = 64
#: ``orbit_samples``: approach directions per point, at least and at most.
MIN_ORBIT_SAMPLES = 1
MAX_ORBIT_SAMPLES = 360
#: ``top_k``: grasps returned, at least and at most.
MIN_TOP_K = 1
MAX_TOP_K = 1000
#: ``approach_clearance``: metres of approach swept by the collision check, at most (from 0).
MAX_APPROACH_CLEARANCE = 0.3
#: ``target.indices``: most target indices a request may name.
MAX_TARGET_INDICES = 300_000
