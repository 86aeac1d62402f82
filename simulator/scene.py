"""Clutter scenes on the benchmark table: pile and packed generation, and exact rebuilds.

World frame z-up, metres. The table's surface is at ``z = TABLE_HEIGHT``; the workspace is
the cube ``x, y in [0, WORKSPACE_SIZE]``, ``z in [TABLE_HEIGHT, TABLE_HEIGHT + WORKSPACE_SIZE]``.
Object poses are URDF link frames ``T_world_link`` (4x4).

The protocol (VGN's clutter-removal benchmark):

- **pile**: a tray (scale 1.3) at ``(0.02, 0.02, table)``; each object gets a uniformly
  random rotation, ``xy ~ U(0.1, 0.2)``, ``z = table + 0.2``, scale ``U(0.8, 1.0)`` times the
  set's scale, is dropped and left to rest; then the tray is removed, the pile settles again,
  and bodies outside the workspace are removed.
- **packed**: at most 12 attempts to place ``count`` upright objects, ``xy ~ U(0.08, 0.22)``,
  yaw ``~ U(0, 2 pi)``, scale ``U(0.7, 0.8)``; each is set 2 mm above the table (AABB bottom),
  stepped once, and undone if it touches anything, else left to rest.

Every object gets mass 0.5 kg, lateral friction 1.0 and a random colour. All random draws
come from the ``np.random.Generator`` passed in, so a seed fixes the settled scene; the
returned :class:`SceneSpec` records the settled poses, and :meth:`Scene.restore` rebuilds
them without physics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .bullet import World, pose
from .objects import ObjectModel, ObjectSet, table_urdf, tray_urdf

__all__ = [
    "OBJECT_FRICTION",
    "OBJECT_MASS",
    "TABLE_HEIGHT",
    "WORKSPACE",
    "WORKSPACE_SIZE",
    "ObjectPlacement",
    "Scene",
    "SceneSpec",
]

TABLE_HEIGHT = 0.05
WORKSPACE_SIZE = 0.30
OBJECT_MASS = 0.5
OBJECT_FRICTION = 1.0

_KINDS = ("pile", "packed")


class _Box(Protocol):
    """Anything with ``lower`` / ``upper`` corners, e.g. :class:`orbitgrasp.model.cloud.Workspace`."""

    lower: Sequence[float]
    upper: Sequence[float]


@dataclass(frozen=True)
class _Bounds:
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]


#: The benchmark workspace (equal to ``orbitgrasp.model.cloud.Workspace.benchmark()``).
WORKSPACE = _Bounds(
    (0.0, 0.0, TABLE_HEIGHT), (WORKSPACE_SIZE, WORKSPACE_SIZE, TABLE_HEIGHT + WORKSPACE_SIZE)
)


def _rgba(color: Sequence[float]) -> tuple[float, float, float, float]:
    c = [float(v) for v in color]
    if len(c) not in (3, 4):
        raise ValueError(f"a colour needs 3 or 4 components, got {len(c)}")
    return c[0], c[1], c[2], c[3] if len(c) == 4 else 1.0


@dataclass
class ObjectPlacement:
    """One object of a scene: its model, the URDF scale it was loaded with, its link pose
    (16 floats, row-major ``T_world_link``) and its RGBA colour."""

    name: str
    urdf: str
    scale: float
    pose: list[float]
    color: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)

    @property
    def matrix(self) -> np.ndarray:
        """``T_world_link`` (4x4)."""
        return np.asarray(self.pose, dtype=np.float64).reshape(4, 4)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "urdf": self.urdf,
            "scale": float(self.scale),
            "pose": [float(v) for v in self.pose],
            "color": [float(v) for v in self.color],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ObjectPlacement:
        p = [float(v) for v in d["pose"]]
        if len(p) != 16 or not np.isfinite(p).all():
            raise ValueError(f"placement pose needs 16 finite numbers, got {d['pose']!r}")
        color = _rgba(d.get("color", (0.7, 0.7, 0.7, 1.0)))
        return cls(str(d["name"]), str(d["urdf"]), float(d["scale"]), p, color)


@dataclass
class SceneSpec:
    """A settled scene: its kind, the seed it was drawn with (-1: unknown) and its objects
    in body order."""

    kind: str
    seed: int
    placements: list[ObjectPlacement] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "seed": int(self.seed),
            "placements": [p.to_dict() for p in self.placements],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SceneSpec:
        kind = str(d["kind"])
        if kind not in _KINDS:
            raise ValueError(f"scene kind must be one of {_KINDS}, got {kind!r}")
        return cls(kind, int(d["seed"]), [ObjectPlacement.from_dict(p) for p in d["placements"]])


class Scene:
    """The table and the objects on it, in a :class:`World`.

    Args:
        world: the physics world (bodies other than the scene's are left alone).
        objects_root: a VGN-layout folder whose ``setup/`` supplies the table and tray;
            ``None`` (or a folder without them) uses the built-in ones.
        cache_dir: cache root for the built-in table and tray.
    """

    def __init__(
        self,
        world: World,
        objects_root: str | Path | None = None,
        *,
        cache_dir: str | Path | None = None,
    ):
        self.world = world
        self.objects_root = Path(objects_root) if objects_root is not None else None
        self.cache_dir = cache_dir
        self.table: int | None = None
        self.body_names: dict[int, str] = {}
        self._placed: dict[int, tuple[str, float, tuple[float, float, float, float]]] = {}

    # -- bodies ----------------------------------------------------------------------
    def setup_table(self) -> int:
        """Load the table (once) with its surface at ``TABLE_HEIGHT``; returns its body id."""
        if self.table is None:
            urdf, scale = table_urdf(self.objects_root, cache_dir=self.cache_dir)
            t = pose((WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT))
            self.table = self.world.load_urdf(urdf, t, scale=scale, fixed=True)
        return self.table

    def object_bodies(self) -> list[int]:
        """Ids of the scene's objects, ascending."""
        return sorted(self.body_names)

    def add_object(
        self,
        urdf: str | Path,
        t_world_link: np.ndarray,
        scale: float,
        *,
        name: str | None = None,
        color: Sequence[float] = (0.7, 0.7, 0.7, 1.0),
    ) -> int:
        """Load an object with the protocol's mass and friction; returns its body id."""
        body = self.world.load_urdf(urdf, t_world_link, scale=scale)
        self.world.set_dynamics(body, mass=OBJECT_MASS, lateralFriction=OBJECT_FRICTION)
        rgba = _rgba(color)
        self.world.set_color(body, rgba)
        self.body_names[body] = name or Path(urdf).stem
        self._placed[body] = (str(urdf), float(scale), rgba)
        return body

    def remove_object(self, body: int) -> None:
        self.world.remove(body)
        self.body_names.pop(body, None)
        self._placed.pop(body, None)

    def clear(self) -> None:
        """Remove every object; the table stays."""
        for body in self.object_bodies():
            self.remove_object(body)

    # -- physics ---------------------------------------------------------------------
    def wait_for_rest(
        self, timeout_s: float = 2.0, tol: float = 0.01, *, check_every: int = 60
    ) -> bool:
        """Step until every object's linear speed is below ``tol`` (m/s), checked every
        ``check_every`` steps, or ``timeout_s`` of simulated time passed; True when at rest."""
        steps = max(1, round(timeout_s / self.world.dt))
        done = 0
        while done < steps:
            n = min(check_every, steps - done)
            self.world.step(n)
            done += n
            if all(np.linalg.norm(self.world.velocity(b)[0]) < tol for b in self.object_bodies()):
                return True
        return False

    def remove_outside(self, workspace: _Box = WORKSPACE, margin: float = 0.01) -> list[int]:
        """Remove objects whose centre of mass is outside ``workspace`` (its lower z lowered by
        ``margin``: a COM more than ``margin`` below the table is outside); returns them."""
        lo = np.asarray(workspace.lower, dtype=np.float64) - (0.0, 0.0, margin)
        hi = np.asarray(workspace.upper, dtype=np.float64)
        removed = []
        for body in self.object_bodies():
            c = self.world.position(body)
            if (c < lo).any() or (c > hi).any():
                self.remove_object(body)
                removed.append(body)
        return removed

    def settle(
        self, workspace: _Box = WORKSPACE, *, timeout_s: float = 2.0, max_rounds: int = 5
    ) -> list[int]:
        """Wait for rest and remove what left the workspace, until nothing does."""
        removed: list[int] = []
        for _ in range(max_rounds):
            self.wait_for_rest(timeout_s)
            out = self.remove_outside(workspace)
            removed += out
            if not out:
                break
        return removed

    # -- generation ------------------------------------------------------------------
    def generate(
        self,
        kind: str,
        object_set: ObjectSet,
        count: int,
        rng: np.random.Generator | int,
        *,
        seed: int | None = None,
        pile_scale: tuple[float, float] = (0.8, 1.0),
        packed_scale: tuple[float, float] = (0.7, 0.8),
        max_attempts: int = 12,
        rest_timeout_s: float = 2.0,
    ) -> SceneSpec:
        """Clear the objects and generate a ``kind`` scene of (up to) ``count`` objects.

        ``rng`` is a generator or an int seed; ``seed`` (default: ``rng`` when it is an int,
        else -1) is only recorded in the spec. Returns the settled scene.
        """
        if kind not in _KINDS:
            raise ValueError(f"scene kind must be one of {_KINDS}, got {kind!r}")
        if count < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        if not len(object_set):
            raise ValueError(f"object set {object_set.name!r} is empty")
        if seed is None:
            seed = int(rng) if isinstance(rng, (int, np.integer)) else -1
        gen = np.random.default_rng(rng) if isinstance(rng, (int, np.integer)) else rng
        self.setup_table()
        self.clear()
        if kind == "pile":
            self._pile(object_set, count, gen, pile_scale, rest_timeout_s)
        else:
            self._packed(object_set, count, gen, packed_scale, max_attempts, rest_timeout_s)
        return self.spec(kind, seed)

    def _draw(self, rng: np.random.Generator, object_set: ObjectSet) -> tuple[ObjectModel, tuple]:
        model = object_set.models[int(rng.integers(len(object_set)))]
        color = (*rng.uniform(0.2, 0.9, size=3).tolist(), 1.0)
        return model, color

    def _pile(
        self,
        object_set: ObjectSet,
        count: int,
        rng: np.random.Generator,
        scale_range: tuple[float, float],
        rest_timeout_s: float,
    ) -> None:
        urdf, tray_scale = tray_urdf(self.objects_root, cache_dir=self.cache_dir)
        tray = self.world.load_urdf(
            urdf, pose((0.02, 0.02, TABLE_HEIGHT)), scale=tray_scale, fixed=True
        )
        for _ in range(count):
            model, color = self._draw(rng, object_set)
            q = rng.normal(size=4)  # a normalised 4D Gaussian: uniform on SO(3)
            q /= np.linalg.norm(q)
            xy = rng.uniform(WORKSPACE_SIZE / 3, 2 * WORKSPACE_SIZE / 3, size=2)
            scale = rng.uniform(*scale_range) * model.scale
            t = pose((xy[0], xy[1], TABLE_HEIGHT + 0.2), q)
            self.add_object(model.urdf, t, scale, name=model.name, color=color)
            self.wait_for_rest(rest_timeout_s)
        self.world.remove(tray)
        self.settle(timeout_s=rest_timeout_s)

    def _packed(
        self,
        object_set: ObjectSet,
        count: int,
        rng: np.random.Generator,
        scale_range: tuple[float, float],
        max_attempts: int,
        rest_timeout_s: float,
    ) -> None:
        attempts = 0
        while len(self.body_names) < count and attempts < max_attempts:
            attempts += 1
            model, color = self._draw(rng, object_set)
            xy = rng.uniform(0.08, 0.22, size=2)
            yaw = rng.uniform(0.0, 2.0 * np.pi)
            scale = rng.uniform(*scale_range) * model.scale
            c, s = np.cos(yaw), np.sin(yaw)
            rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            state = self.world.save_state()
            try:
                body = self.add_object(
                    model.urdf,
                    pose((xy[0], xy[1], 1.0), rotation),
                    scale,
                    name=model.name,
                    color=color,
                )
                lower, _ = self.world.aabb(body)
                z = 1.0 + (TABLE_HEIGHT + 0.002 - lower[2])
                self.world.set_link_pose(body, pose((xy[0], xy[1], z), rotation))
                self.world.step()
                if self.world.contacts(body):
                    self.remove_object(body)
                    self.world.restore_state(state)
                else:
                    self.settle(timeout_s=rest_timeout_s)
            finally:
                self.world.remove_state(state)

    # -- records ---------------------------------------------------------------------
    def spec(self, kind: str, seed: int = -1) -> SceneSpec:
        """The current objects as a :class:`SceneSpec` (link poses now, body order)."""
        placements = []
        for body in self.object_bodies():
            urdf, scale, color = self._placed[body]
            t = self.world.link_pose(body)
            placements.append(
                ObjectPlacement(self.body_names[body], urdf, scale, t.reshape(-1).tolist(), color)
            )
        return SceneSpec(kind, int(seed), placements)

    def restore(self, spec: SceneSpec) -> list[int]:
        """Replace the objects by ``spec``'s, at their recorded poses (no physics steps);
        returns the new bodies in ``spec`` order."""
        self.setup_table()
        self.clear()
        return [
            self.add_object(p.urdf, p.matrix, p.scale, name=p.name, color=p.color)
            for p in spec.placements
        ]
