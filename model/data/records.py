"""Shards of labelled grasps: compact, reproducible, written atomically, read without pickle.

A shard is one ``.npz`` file (``numpy.savez_compressed``; read with ``allow_pickle=False``)
holding the grasps of a few scenes:

- ``scenes``: UTF-8 JSON (``uint8`` array) -- a list with one entry per scene: an ``id``
  (unique in the dataset), the scene spec (objects, scales, settled poses), the cameras,
  the depth-noise std and seed, and whatever else the writer needs to rebuild the
  observed cloud exactly;
- one row per labelled grasp, ``G`` rows in all:

  ============  ===========  =====================================================
  ``scene``     ``int32``    index into the shard's scene list
  ``object``    ``int16``    index of the target object in the scene's placements
  ``point``     ``float32``  ``(G, 3)`` contact point, world frame, metres
  ``normal``    ``float32``  ``(G, 3)`` unit outward normal there (closing direction)
  ``approach``  ``float32``  ``(G, 3)`` unit approach direction (hand z axis)
  ``label``     ``uint8``    1 = the grasp lifted the target object, else 0
  ``reason``    ``uint8``    index into :data:`REASONS`
  ============  ===========  =====================================================

The grasp pose follows from ``(point, normal, approach)`` exactly as at inference
(:mod:`orbitgrasp.model.orbit`): rotation ``[n x a, n, a]``, TCP at the point minus
``tcp_offset`` along ``n``, then the table back-off.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["REASONS", "GraspRecords", "Shard", "read_shard", "shard_name", "write_shard"]

#: Why a grasp got its label; ``label == 1`` only with ``"success"``.
REASONS: tuple[str, ...] = (
    "success",
    "table",  # finger boxes below the table even after the back-off: never executed
    "collision_pregrasp",  # the open hand intersects something at the pregrasp
    "nothing_grasped",  # the fingers closed (almost) fully
    "dropped",  # nothing held after the retreat
    "table_contact",  # only the table touched after the retreat
    "wrong_object",  # another object was lifted
)

_FIELDS = {
    "scene": (np.int32, ()),
    "object": (np.int16, ()),
    "point": (np.float32, (3,)),
    "normal": (np.float32, (3,)),
    "approach": (np.float32, (3,)),
    "label": (np.uint8, ()),
    "reason": (np.uint8, ()),
}


@dataclass
class GraspRecords:
    """Columns of labelled grasps (see the module docstring for shapes and meanings)."""

    scene: np.ndarray
    object: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    approach: np.ndarray
    label: np.ndarray
    reason: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for name, (dtype, tail) in _FIELDS.items():
            arr = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            if arr.shape[1:] != tail:
                raise ValueError(f"records.{name} must have shape (G, {', '.join(map(str, tail))}), got {arr.shape}")
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise ValueError(f"records.{name} has {arr.shape[0]} rows, expected {n}")
            setattr(self, name, arr)
        if n and int(self.reason.max()) >= len(REASONS):
            raise ValueError(f"records.reason must be < {len(REASONS)}")

    def __len__(self) -> int:
        return int(self.label.shape[0])

    @classmethod
    def empty(cls) -> GraspRecords:
        return cls(**{k: np.zeros((0, *tail), dtype) for k, (dtype, tail) in _FIELDS.items()})

    @classmethod
    def concatenate(cls, parts: list[GraspRecords]) -> GraspRecords:
        if not parts:
            return cls.empty()
        return cls(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in _FIELDS})

    def take(self, index: np.ndarray) -> GraspRecords:
        return GraspRecords(**{k: getattr(self, k)[index] for k in _FIELDS})


@dataclass
class Shard:
    """One shard: its scenes (JSON-safe dicts) and their grasps."""

    scenes: list[dict[str, Any]]
    records: GraspRecords


def shard_name(index: int) -> str:
    """``shard-00042.npz``: the file of shard ``index``."""
    return f"shard-{index:05d}.npz"


def write_shard(path: str | Path, shard: Shard) -> None:
    """Write atomically: a temporary file in the same folder, fsynced, then renamed.

    A crash leaves either the old file (or none) or the complete new one.
    """
    path = Path(path)
    if len(shard.records) and int(shard.records.scene.max()) >= len(shard.scenes):
        raise ValueError("records.scene indexes past the shard's scene list")
    arrays = {k: getattr(shard.records, k) for k in _FIELDS}
    savez_atomic(path, scenes=json_blob(shard.scenes), **arrays)


def json_blob(value: Any) -> np.ndarray:
    """A JSON value as a ``uint8`` array (how shards and bundles store their metadata)."""
    return np.frombuffer(json.dumps(value, separators=(",", ":")).encode(), dtype=np.uint8)


def savez_atomic(path: Path, **arrays: np.ndarray) -> None:
    """``np.savez_compressed`` to a temporary file in the same folder, fsynced, then renamed:
    a crash leaves either the old file (or none) or the complete new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; data files are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_shard(path: str | Path) -> Shard:
    """Read a shard written by :func:`write_shard` (no pickle; validated)."""
    with np.load(Path(path), allow_pickle=False) as z:
        missing = {"scenes", *_FIELDS} - set(z.files)
        if missing:
            raise ValueError(f"{path}: not a grasp shard, missing {sorted(missing)}")
        scenes = json.loads(z["scenes"].tobytes().decode())
        records = GraspRecords(**{k: z[k] for k in _FIELDS})
    if len(records) and int(records.scene.max()) >= len(scenes):
        raise ValueError(f"{path}: records.scene indexes past the scene list")
    return Shard(scenes=scenes, records=records)
