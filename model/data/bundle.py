"""A training bundle: preprocessed clouds and their labelled grasps in one ``.npz``.

Shards (:mod:`.records`) hold scene specs; turning a spec back into its observed cloud
needs the simulator. A bundle holds the rebuilt, preprocessed clouds themselves, so
training (on any machine, without PyBullet) reads one file:

================  ===========  ==========================================================
``points``        ``float32``  ``(M, 3)`` all scenes' preprocessed points, world frame, m
``normals``       ``float32``  ``(M, 3)`` their unit normals (towards the camera)
``offsets``       ``int64``    ``(S + 1,)`` scene ``s`` is rows ``offsets[s]:offsets[s+1]``
``grasp_scene``   ``int32``    ``(G,)`` scene of each grasp
``grasp_row``     ``int32``    ``(G,)`` row of its contact within the scene's cloud
``grasp_object``  ``int16``    ``(G,)`` target object (placement index)
``approach``      ``float32``  ``(G, 3)`` approach direction (hand z)
``label``         ``uint8``    ``(G,)`` 1 = lifted the target
``reason``        ``uint8``    ``(G,)`` index into :data:`~.records.REASONS`
``scenes``        ``uint8``    UTF-8 JSON: per scene ``{"id", "kind", "view", "source"}``
================  ===========  ==========================================================

Read with ``allow_pickle=False``; written atomically.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .records import json_blob, savez_atomic

__all__ = ["TrainingBundle"]

_ARRAYS = {
    "points": (np.float32, (3,)),
    "normals": (np.float32, (3,)),
    "offsets": (np.int64, ()),
    "grasp_scene": (np.int32, ()),
    "grasp_row": (np.int32, ()),
    "grasp_object": (np.int16, ()),
    "approach": (np.float32, (3,)),
    "label": (np.uint8, ()),
    "reason": (np.uint8, ()),
}


@dataclass
class TrainingBundle:
    """Clouds and grasps of many scenes (see the module docstring for the layout)."""

    points: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    grasp_scene: np.ndarray
    grasp_row: np.ndarray
    grasp_object: np.ndarray
    approach: np.ndarray
    label: np.ndarray
    reason: np.ndarray
    scenes: list[dict[str, Any]]

    def __post_init__(self) -> None:
        for name, (dtype, tail) in _ARRAYS.items():
            arr = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            if arr.shape[1:] != tail:
                raise ValueError(f"bundle.{name} has shape {arr.shape}, expected (n, {tail})")
            setattr(self, name, arr)
        s = len(self.scenes)
        if self.offsets.shape != (s + 1,) or self.offsets[0] != 0 or self.offsets[-1] != len(self.points):
            raise ValueError("bundle.offsets must be (S + 1,) from 0 to the number of points")
        g = len(self.label)
        for name in ("grasp_scene", "grasp_row", "grasp_object", "approach", "reason"):
            if len(getattr(self, name)) != g:
                raise ValueError(f"bundle.{name} must have {g} rows")
        if g:
            if self.grasp_scene.min() < 0 or self.grasp_scene.max() >= s:
                raise ValueError("bundle.grasp_scene out of range")
            sizes = np.diff(self.offsets)[self.grasp_scene]
            if (self.grasp_row < 0).any() or (self.grasp_row >= sizes).any():
                raise ValueError("bundle.grasp_row out of range of its scene's cloud")

    @property
    def num_scenes(self) -> int:
        return len(self.scenes)

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the contents: every array's dtype, shape and bytes, and the scene
        list as canonical JSON. Equal for two files with the same data, whatever the zip
        container's own bytes; a run records it to refuse resuming on other data."""
        h = hashlib.sha256()
        for name in _ARRAYS:
            arr = getattr(self, name)
            h.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
            h.update(arr.tobytes())
        h.update(json.dumps(self.scenes, sort_keys=True, separators=(",", ":")).encode())
        return h.hexdigest()

    def cloud(self, scene: int) -> tuple[np.ndarray, np.ndarray]:
        """``(points, normals)`` of one scene, ``(M_s, 3)`` each."""
        a, b = int(self.offsets[scene]), int(self.offsets[scene + 1])
        return self.points[a:b], self.normals[a:b]

    def save(self, path: str | Path) -> None:
        """Write atomically (see :func:`~.records.savez_atomic`)."""
        savez_atomic(Path(path), scenes=json_blob(self.scenes), **{k: getattr(self, k) for k in _ARRAYS})

    @classmethod
    def load(cls, path: str | Path) -> TrainingBundle:
        with np.load(Path(path), allow_pickle=False) as z:
            missing = {"scenes", *_ARRAYS} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not a training bundle, missing {sorted(missing)}")
            scenes = json.loads(z["scenes"].tobytes().decode())
            return cls(**{k: z[k] for k in _ARRAYS}, scenes=scenes)

    @classmethod
    def concatenate(cls, parts: list[TrainingBundle]) -> TrainingBundle:
        offsets, shift_pts, shift_scene = [np.zeros(1, np.int64)], 0, 0
        for p in parts:
            offsets.append(p.offsets[1:] + shift_pts)
            shift_pts += len(p.points)
        grasp_scene = []
        for p in parts:
            grasp_scene.append(p.grasp_scene + shift_scene)
            shift_scene += p.num_scenes
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        return cls(
            points=cat("points"), normals=cat("normals"), offsets=np.concatenate(offsets),
            grasp_scene=np.concatenate(grasp_scene), grasp_row=cat("grasp_row"),
            grasp_object=cat("grasp_object"), approach=cat("approach"), label=cat("label"), reason=cat("reason"),
            scenes=[s for p in parts for s in p.scenes],
        )
