"""Object sets for the clutter-removal scenes, and the static table and tray.

Two sources of objects:

- a folder in the VGN layout, ``<root>/<scene>/<split>/*.urdf`` with ``scene`` in
  ``pile | packed`` and ``split`` in ``train | test`` (plus ``<root>/blocks`` and
  ``<root>/setup/{plane,box}.urdf``), read by :meth:`ObjectSet.from_folder`;
- a procedural set (:meth:`ObjectSet.builtin`): boxes, cylinders and random convex hulls
  (pile) or upright-standable boxes, cylinders and prisms (packed), written as OBJ + URDF
  into a cache folder once and reused.

Built-in objects are sized for the Franka Panda hand (8 cm opening), before the scene's
random scale: the smallest horizontal width is 3-6 cm, heights are 3-12 cm. Each mesh is
centred on its centre of mass, so the URDF link frame is the COM frame; lengths in metres.

The cache root is ``cache_dir`` when given, else ``$ORBITGRASP_CACHE``, else
``~/.cache/orbitgrasp``; objects go to ``<cache>/objects/``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._cache import cache_root, write_text_once

__all__ = [
    "DEFAULT_COUNTS",
    "GLOBAL_SCALES",
    "TABLE_SCALE",
    "TRAY_SCALE",
    "ObjectModel",
    "ObjectSet",
    "resolve",
    "table_urdf",
    "tray_urdf",
]

SCENES = ("pile", "packed")
SPLITS = ("train", "test")

#: Objects in a built-in set when ``count`` is not given (close to the VGN set's sizes).
DEFAULT_COUNTS: dict[tuple[str, str], int] = {
    ("pile", "train"): 300,
    ("pile", "test"): 40,
    ("packed", "train"): 110,
    ("packed", "test"): 16,
}

#: The URDF scale factor each VGN folder is loaded with (1.0 for folders not listed).
GLOBAL_SCALES: dict[str, float] = {"blocks": 1.67}

#: URDF scale factors of the VGN table plane and pile tray.
TABLE_SCALE = 0.6
TRAY_SCALE = 1.3

# Bump when the generator's output changes: a cached set with another version is rebuilt.
_GENERATOR_VERSION = 1
_SCENE_CODES = {"pile": 11, "packed": 23}
_SPLIT_CODES = {"train": 3, "test": 7}


@dataclass(frozen=True)
class ObjectModel:
    """One object: its URDF and the set's global URDF scale factor."""

    name: str
    urdf: Path
    scale: float = 1.0


@dataclass(frozen=True)
class ObjectSet:
    """An ordered collection of object models (ordered by URDF file name)."""

    name: str
    models: tuple[ObjectModel, ...]

    def __len__(self) -> int:
        return len(self.models)

    @classmethod
    def from_directory(
        cls, folder: str | Path, *, name: str | None = None, scale: float | None = None
    ) -> ObjectSet:
        """The sorted ``*.urdf`` files directly in ``folder``.

        ``scale`` defaults to :data:`GLOBAL_SCALES` of the folder's name (1.0 otherwise).

        Raises:
            FileNotFoundError: ``folder`` is not a directory.
            ValueError: it holds no ``*.urdf`` file.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"object folder {folder} does not exist")
        urdfs = sorted(folder.glob("*.urdf"), key=lambda p: p.name)
        if not urdfs:
            raise ValueError(f"object folder {folder} holds no *.urdf file")
        s = GLOBAL_SCALES.get(folder.name, 1.0) if scale is None else float(scale)
        models = tuple(ObjectModel(p.stem, p.resolve(), s) for p in urdfs)
        return cls(name or folder.name, models)

    @classmethod
    def from_folder(cls, root: str | Path, scene: str, split: str) -> ObjectSet:
        """``<root>/<scene>/<split>/*.urdf`` sorted by file name (``scene="blocks"``:
        ``<root>/blocks``, ``split`` ignored, scale 1.67).

        Raises:
            FileNotFoundError: the folder is missing (the message names the path).
            ValueError: an unknown scene or split, or no ``*.urdf`` in the folder.
        """
        root = Path(root)
        if scene == "blocks":
            return cls.from_directory(root / "blocks", name=f"{root.name}/blocks")
        _check(scene, split)
        return cls.from_directory(root / scene / split, name=f"{root.name}/{scene}/{split}")

    @classmethod
    def builtin(
        cls,
        scene: str,
        split: str,
        seed: int = 0,
        count: int | None = None,
        cache_dir: str | Path | None = None,
    ) -> ObjectSet:
        """The procedural set for ``scene``/``split``, generated once into the cache.

        Deterministic: the same ``(scene, split, seed, count)`` gives the same files byte
        for byte; train and test (and pile and packed) draw from different seeds.
        ``count`` defaults to :data:`DEFAULT_COUNTS`.
        """
        _check(scene, split)
        n = DEFAULT_COUNTS[(scene, split)] if count is None else int(count)
        if n < 1:
            raise ValueError(f"count must be positive, got {n}")
        name = f"builtin-{scene}-{split}-{int(seed)}-{n}"
        folder = cache_root(cache_dir) / "objects" / name
        manifest = {
            "version": _GENERATOR_VERSION,
            "scene": scene,
            "split": split,
            "seed": int(seed),
            "count": n,
        }
        if _read_manifest(folder) != manifest:
            _generate_set(folder, manifest)
        return cls.from_directory(folder, name=name, scale=1.0)


def resolve(objects: str | Path | None, scene: str, split: str) -> ObjectSet:
    """``None`` -> the built-in set; a VGN-layout root -> its ``<scene>/<split>``; a folder
    of URDF files (``<root>/blocks``, say) -> those files."""
    if objects is None:
        return ObjectSet.builtin(scene, split)
    root = Path(objects)
    if not (root / scene / split).is_dir() and root.is_dir() and any(root.glob("*.urdf")):
        return ObjectSet.from_directory(root)
    return ObjectSet.from_folder(root, scene, split)


def table_urdf(
    root: str | Path | None = None, *, cache_dir: str | Path | None = None
) -> tuple[Path, float]:
    """``(urdf, scale)`` of the table plane: ``<root>/setup/plane.urdf`` when present, else the
    built-in equivalent.

    Both are a static 2 x 2 x 0.02 m box whose top face is the link frame's ``z = 0``, loaded
    at scale 0.6 (1.2 m square): a link frame at height ``h`` puts the surface at ``h``.
    """
    if root is not None and (Path(root) / "setup" / "plane.urdf").is_file():
        return (Path(root) / "setup" / "plane.urdf").resolve(), TABLE_SCALE
    return _write_setup(cache_dir, "plane.urdf", _PLANE_URDF), TABLE_SCALE


def tray_urdf(
    root: str | Path | None = None, *, cache_dir: str | Path | None = None
) -> tuple[Path, float]:
    """``(urdf, scale)`` of the pile tray: ``<root>/setup/box.urdf`` when present, else the
    built-in equivalent.

    Both are four static walls, open at top and bottom: outer square ``x, y in [0, 0.2]``,
    walls 3 mm thick, ``z in [0, 0.1]`` in the link frame, loaded at scale 1.3 (0.26 m square,
    0.13 m high). VGN places the link frame at ``(0.02, 0.02, table height)``.
    """
    if root is not None and (Path(root) / "setup" / "box.urdf").is_file():
        return (Path(root) / "setup" / "box.urdf").resolve(), TRAY_SCALE
    return _write_setup(cache_dir, "box.urdf", _TRAY_URDF), TRAY_SCALE


# -- built-in static bodies -----------------------------------------------------------

_PLANE_URDF = """<?xml version="1.0"?>
<robot name="plane">
  <link name="base_link">
    <inertial>
      <mass value="0.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.01"/>
      <geometry><box size="2.0 2.0 0.02"/></geometry>
      <material name="white"><color rgba="1 1 1 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 -0.01"/>
      <geometry><box size="2.0 2.0 0.02"/></geometry>
    </collision>
    <contact><lateral_friction value="0.5"/></contact>
  </link>
</robot>
"""


def _tray_urdf() -> str:
    side, wall, height = 0.2, 0.003, 0.1
    walls = [  # (centre, size) of the four walls, link frame before scaling
        ((wall / 2, side / 2, height / 2), (wall, side, height)),
        ((side - wall / 2, side / 2, height / 2), (wall, side, height)),
        ((side / 2, wall / 2, height / 2), (side - 2 * wall, wall, height)),
        ((side / 2, side - wall / 2, height / 2), (side - 2 * wall, wall, height)),
    ]
    parts = []
    for c, s in walls:
        origin = f'<origin xyz="{c[0]:.4f} {c[1]:.4f} {c[2]:.4f}"/>'
        geometry = f'<geometry><box size="{s[0]:.4f} {s[1]:.4f} {s[2]:.4f}"/></geometry>'
        parts.append(f'    <visual>{origin}{geometry}<material name="white"/></visual>')
        parts.append(f"    <collision>{origin}{geometry}</collision>")
    body = "\n".join(parts)
    return f"""<?xml version="1.0"?>
<robot name="tray">
  <material name="white"><color rgba="1 1 1 1"/></material>
  <link name="base_link">
    <inertial>
      <mass value="0.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
{body}
  </link>
</robot>
"""


_TRAY_URDF = _tray_urdf()


def _write_setup(cache_dir: str | Path | None, name: str, text: str) -> Path:
    return write_text_once(cache_root(cache_dir) / "objects" / "setup-builtin" / name, text)


# -- procedural objects ---------------------------------------------------------------


def _check(scene: str, split: str) -> None:
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")


def _read_manifest(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


def _generate_set(folder: Path, manifest: dict) -> None:
    """Write the set into a temporary sibling folder, then rename it into place."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}-"))
    try:
        seq = np.random.SeedSequence(
            [manifest["seed"], _SCENE_CODES[manifest["scene"]], _SPLIT_CODES[manifest["split"]]]
        )
        rng = np.random.default_rng(seq)
        for i in range(manifest["count"]):
            kind, vertices, faces = _random_shape(rng, manifest["scene"])
            _write_object(tmp, f"{i:03d}_{kind}", vertices, faces)
        (tmp / "manifest.json").write_text(json.dumps(manifest, sort_keys=True) + "\n")
        if folder.exists():  # stale version: move it aside, then swap
            old = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}-old-"))
            os.rename(folder, old / "set")
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.rename(tmp, folder)
        except OSError:  # another process won the race; its set is identical
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _random_shape(rng: np.random.Generator, scene: str) -> tuple[str, np.ndarray, np.ndarray]:
    """``(kind, vertices (V, 3) m, faces (F, 3))`` of a convex shape, COM at the origin.

    The shape's own z is its height; its smallest width lies in the xy plane.
    """
    import trimesh

    kinds = ("box", "cylinder", "hull") if scene == "pile" else ("box", "cylinder", "prism")
    kind = kinds[int(rng.integers(len(kinds)))]
    width = rng.uniform(0.03, 0.06)  # the graspable (smallest horizontal) width
    height = rng.uniform(0.03, 0.12)
    if kind == "box":
        depth = rng.uniform(width, min(2.0 * width, 0.10))
        mesh = trimesh.creation.box(extents=(width, depth, height))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=width / 2.0, height=height, sections=32)
    elif kind == "prism":
        sides = int(rng.choice([3, 5, 6, 8]))
        # circumradius whose polygon has minimum width `width`
        half = np.pi / sides
        radius = width / (2.0 * np.cos(half)) if sides % 2 == 0 else width / (1.0 + np.cos(half))
        angles = rng.uniform(0.0, 2.0 * np.pi) + 2.0 * np.pi * np.arange(sides) / sides
        ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
        points = np.concatenate(
            [np.c_[ring, np.full(sides, -height / 2)], np.c_[ring, np.full(sides, height / 2)]]
        )
        mesh = trimesh.convex.convex_hull(points)
    else:  # random convex hull of points near an ellipsoid's surface, stretched to its box
        depth = rng.uniform(width, min(1.6 * width, 0.09))
        n = int(rng.integers(8, 15))
        directions = rng.normal(size=(n, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        points = directions * rng.uniform(0.6, 1.0, size=(n, 1))
        lo, hi = points.min(axis=0), points.max(axis=0)
        points = (points - (lo + hi) / 2.0) / (hi - lo) * np.array([width, depth, height])
        points[:, :2] *= width / _min_width(points[:, :2])  # a skewed hull is narrower diagonally
        mesh = trimesh.convex.convex_hull(points)
    mesh.apply_translation(-mesh.center_mass)
    return kind, np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _min_width(xy: np.ndarray) -> float:
    """Smallest width of 2D points over directions 0.1 degrees apart (metres)."""
    angles = np.radians(np.arange(0.0, 180.0, 0.1))
    proj = xy @ np.stack([np.cos(angles), np.sin(angles)])
    return float((proj.max(axis=0) - proj.min(axis=0)).min())


def _write_object(folder: Path, name: str, vertices: np.ndarray, faces: np.ndarray) -> None:
    import trimesh

    v = np.round(vertices, 6) + 0.0  # + 0.0 turns -0.0 into 0.0
    lines = [f"# {name}", *(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    (folder / f"{name}.obj").write_text("\n".join(lines) + "\n")

    mesh = trimesh.Trimesh(v, faces, process=False)
    mass = 0.5
    mesh.density = mass / mesh.volume
    inertia = np.round(mesh.moment_inertia, 9) + 0.0
    (folder / f"{name}.urdf").write_text(
        _OBJECT_URDF.format(
            name=name,
            mass=mass,
            ixx=inertia[0, 0],
            ixy=inertia[0, 1],
            ixz=inertia[0, 2],
            iyy=inertia[1, 1],
            iyz=inertia[1, 2],
            izz=inertia[2, 2],
        )
    )


_OBJECT_URDF = """<?xml version="1.0"?>
<robot name="{name}">
  <link name="base_link">
    <contact>
      <lateral_friction value="1.0"/>
      <rolling_friction value="0.0"/>
    </contact>
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="{mass}"/>
      <inertia ixx="{ixx:.9g}" ixy="{ixy:.9g}" ixz="{ixz:.9g}" iyy="{iyy:.9g}" iyz="{iyz:.9g}" izz="{izz:.9g}"/>
    </inertial>
    <visual>
      <geometry><mesh filename="{name}.obj"/></geometry>
      <material name="grey"><color rgba="0.7 0.7 0.7 1"/></material>
    </visual>
    <collision>
      <geometry><mesh filename="{name}.obj"/></geometry>
    </collision>
  </link>
</robot>
"""
