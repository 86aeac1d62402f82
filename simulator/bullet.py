"""The one module that talks to PyBullet: a world, its bodies, contacts, constraints, renders.

Everything else in :mod:`orbitgrasp.simulator` goes through :class:`World`, so PyBullet's
quirks are handled once:

- A body's reported base pose is its **centre-of-mass frame** (the URDF inertial origin),
  not the URDF link frame. :meth:`World.link_pose` and :meth:`World.set_link_pose` speak
  of the URDF frame and convert.
- ``getContactPoints`` also reports points inside the contact margin; :meth:`World.contacts`
  keeps only ``contactDistance <= 0`` (touching or penetrating).
- The EGL renderer (a software plugin here, faster than the tiny renderer) must be loaded
  before any body exists; :class:`World` loads it at connection when ``egl=True`` and
  falls back to the tiny renderer when the plugin is missing. Disconnecting a client
  that loaded it destroys the process's one EGL context, which breaks (or crashes) the
  renders of any other live EGL world, so at most one live world per process uses EGL;
  further worlds render with the tiny renderer (check :attr:`World.egl`).
- The EGL renderer keeps the first visual mesh it loads from a file until the next
  ``resetSimulation`` and gives it to every later body with a mesh of the same file name,
  whatever its ``globalScaling`` (the collision shape does scale; the tiny renderer draws
  each at its own): a second can of one kind in a scene, or an object drawn again at
  another scale, would be drawn at the first one's size while physics uses its own.
  :meth:`World.load_urdf` loads such a body through a copy of its URDF whose visual meshes
  are links with names of their own (:meth:`World._rescaled_urdf`), so the camera sees
  what physics simulates, with either renderer.

Poses are 4x4 homogeneous matrices ``T_world_frame`` (metres); quaternions are
``(x, y, z, w)`` as in :mod:`orbitgrasp.model.so3` (PyBullet's order too).
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import pkgutil
import shutil
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet
from pybullet_utils import bullet_client
from scipy.spatial.transform import Rotation
from typing_extensions import Self

__all__ = [
    "RENDER_REVISION",
    "Contact",
    "World",
    "invert",
    "pose",
    "pose_to_pos_quat",
    "translation",
]


def pose(position: np.ndarray | tuple = (0.0, 0.0, 0.0), rotation: np.ndarray | None = None) -> np.ndarray:
    """A 4x4 pose from a position and a 3x3 rotation matrix or an ``(x, y, z, w)`` quaternion."""
    t = np.eye(4)
    if rotation is not None:
        r = np.asarray(rotation, dtype=np.float64)
        t[:3, :3] = Rotation.from_quat(r).as_matrix() if r.shape == (4,) else r
    t[:3, 3] = np.asarray(position, dtype=np.float64)
    return t


def translation(offset: np.ndarray | tuple) -> np.ndarray:
    """A pure translation (4x4)."""
    return pose(offset)


def invert(t: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out


def pose_to_pos_quat(t: np.ndarray) -> tuple[list[float], list[float]]:
    """``(position, quaternion_xyzw)`` lists for PyBullet calls."""
    return t[:3, 3].tolist(), list(_matrix_quat(np.ascontiguousarray(t[:3, :3], dtype=np.float64).tobytes()))


@functools.lru_cache(maxsize=4096)
def _matrix_quat(matrix: bytes) -> tuple[float, ...]:
    """The xyzw quaternion of a 3x3 float64 rotation matrix given as its bytes.

    Cached: a hand moving in a straight line retargets its constraint every 2 mm with the
    same orientation (42k conversions for 495 executed grasps of one packed scene). The
    bytes key gives the same quaternion as an uncached conversion, bit for bit; the
    scene's labels came out identical, and it took 81.8 s against 85.2 s uncached.
    """
    return tuple(Rotation.from_matrix(np.frombuffer(matrix, dtype=np.float64).reshape(3, 3)).as_quat().tolist())


@dataclass(frozen=True)
class Contact:
    """One contact point (distance <= 0) between ``body_a`` (link ``link_a``) and ``body_b``.

    ``normal`` points from B to A; ``distance`` is negative when penetrating (metres);
    ``force`` is the normal force (N).
    """

    body_a: int
    body_b: int
    link_a: int
    link_b: int
    position: tuple[float, float, float]
    normal: tuple[float, float, float]
    distance: float
    force: float


#: What the renders of this module show, recorded by data generation (scene entries) and
#: the benchmark (``config.json``) so that results of different renders are not mixed:
#: 1, a body loaded from a file already loaded at another scale since the last reset was
#: drawn at that first scale (EGL); 2, every body at its own.
RENDER_REVISION = 2


class World:
    """A PyBullet physics server with the benchmark's physics settings.

    Args:
        gui: open the PyBullet GUI instead of DIRECT.
        egl: render through the EGL plugin when available (ignored with ``gui``).
        dt: physics time step (seconds).
        solver_iterations: constraint solver iterations per step.
        gravity: m/s^2 along world z.
    """

    #: Live worlds of this process that loaded the EGL plugin (0 or 1).
    _egl_live = 0

    def __init__(
        self,
        *,
        gui: bool = False,
        egl: bool = True,
        dt: float = 1.0 / 240.0,
        solver_iterations: int = 150,
        gravity: float = -9.81,
    ) -> None:
        self.gui = gui
        self.dt = dt
        self.solver_iterations = solver_iterations
        self.gravity = gravity
        self.p = bullet_client.BulletClient(pybullet.GUI if gui else pybullet.DIRECT)
        self.egl = bool(egl and not gui and World._egl_live == 0 and self._load_egl())
        if self.egl:
            World._egl_live += 1
        self._closed = False
        self.sim_time = 0.0
        self._com_offsets: dict[int, np.ndarray] = {}
        # Scale of the first load of each URDF since the last reset, and the rewritten URDFs
        # (under a temporary folder) that give a visual mesh another scale.
        self._visual_scales: dict[Path, float] = {}
        self._rescaled: dict[tuple[Path, float], Path] = {}
        self._tmp: Path | None = None
        self.reset()

    # -- lifecycle --------------------------------------------------------------------
    def _load_egl(self) -> bool:
        loader = pkgutil.get_loader("eglRenderer")
        if loader is None:
            return False
        with _quiet_stdout():
            plugin = self.p.loadPlugin(loader.get_filename(), "_eglRendererPlugin")
        return plugin >= 0

    def reset(self) -> None:
        """Remove every body and constraint; restore the physics settings."""
        self.p.resetSimulation()
        self.p.setPhysicsEngineParameter(
            fixedTimeStep=self.dt,
            numSolverIterations=self.solver_iterations,
            numSubSteps=0,
            solverResidualThreshold=1e-7,
            deterministicOverlappingPairs=1,
        )
        self.p.setGravity(0.0, 0.0, self.gravity)
        self.sim_time = 0.0
        self._com_offsets.clear()
        self._visual_scales.clear()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.p.disconnect()
        if self.egl:
            World._egl_live -= 1
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step(self, n: int = 1) -> None:
        """Advance the simulation ``n`` steps of ``dt``."""
        for _ in range(n):
            self.p.stepSimulation()
        self.sim_time += n * self.dt

    def save_state(self) -> int:
        return self.p.saveState()

    def restore_state(self, state: int) -> None:
        self.p.restoreState(stateId=state)

    def remove_state(self, state: int) -> None:
        self.p.removeState(state)

    # -- bodies -----------------------------------------------------------------------
    def load_urdf(
        self,
        path: str | Path,
        t_world_link: np.ndarray | None = None,
        *,
        scale: float = 1.0,
        fixed: bool = False,
    ) -> int:
        """Load a URDF with its base **link frame** at ``t_world_link``; returns the body id.

        Rendered at ``scale`` too when the same file was loaded at another scale since the
        last :meth:`reset` (see the module docstring).
        """
        t = np.eye(4) if t_world_link is None else t_world_link
        pos, quat = pose_to_pos_quat(t)
        source = Path(path).resolve()
        first = self._visual_scales.setdefault(source, float(scale))
        if not math.isclose(first, scale, rel_tol=1e-9, abs_tol=0.0):
            path = self._rescaled_urdf(source, float(scale))
        body = self.p.loadURDF(
            str(path),
            pos,
            quat,
            globalScaling=scale,
            useFixedBase=fixed,
        )
        self._register(body)
        self.set_link_pose(body, t)
        return body

    def _rescaled_urdf(self, urdf: Path, scale: float) -> Path:
        """A copy of ``urdf`` whose visual meshes are links named for ``scale`` (so no
        renderer cache holds them at another scale) and whose other file references are
        absolute; made once per world."""
        key = (urdf, scale)
        if key in self._rescaled:
            return self._rescaled[key]
        if self._tmp is None:
            self._tmp = Path(tempfile.mkdtemp(prefix="orbitgrasp-urdf-"))
        tag = f"{len(self._rescaled):04d}"
        tree = ET.parse(urdf)
        visual = {id(m) for v in tree.iter("visual") for m in v.iter("mesh")}
        for element in tree.iter():
            name = element.get("filename")
            if name is None or "://" in name:
                continue
            target = (urdf.parent / name).resolve()
            if id(element) in visual:
                link = self._tmp / f"{tag}-{target.name}"
                link.symlink_to(target)
                target = link
            element.set("filename", str(target))
        out = self._tmp / f"{tag}-{urdf.name}"
        tree.write(out)
        self._rescaled[key] = out
        return out

    def _register(self, body: int) -> None:
        # Inertial origin of the base in the link frame: PyBullet reports the COM frame.
        info = self.p.getDynamicsInfo(body, -1)
        self._com_offsets[body] = pose(info[3], info[4])

    def remove(self, body: int) -> None:
        self.p.removeBody(body)
        self._com_offsets.pop(body, None)

    def bodies(self) -> list[int]:
        """Ids of all bodies, ascending."""
        return sorted(self.p.getBodyUniqueId(i) for i in range(self.p.getNumBodies()))

    def link_pose(self, body: int) -> np.ndarray:
        """``T_world_link`` of the base's URDF frame."""
        pos, quat = self.p.getBasePositionAndOrientation(body)
        return pose(pos, quat) @ invert(self._com_offsets[body])

    def set_link_pose(self, body: int, t_world_link: np.ndarray) -> None:
        """Teleport the base so its URDF frame is at ``t_world_link``; zeroes its velocity."""
        pos, quat = pose_to_pos_quat(t_world_link @ self._com_offsets[body])
        self.p.resetBasePositionAndOrientation(body, pos, quat)
        self.p.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])

    def com_offset(self, body: int) -> np.ndarray:
        """``T_link_com`` of the base (4x4)."""
        return self._com_offsets[body].copy()

    def position(self, body: int) -> np.ndarray:
        """World position of the base's centre of mass."""
        return np.asarray(self.p.getBasePositionAndOrientation(body)[0])

    def velocity(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        lin, ang = self.p.getBaseVelocity(body)
        return np.asarray(lin), np.asarray(ang)

    def aabb(self, body: int, link: int = -1) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.p.getAABB(body, link)
        return np.asarray(lo), np.asarray(hi)

    def set_dynamics(self, body: int, link: int = -1, **kwargs: float) -> None:
        """``changeDynamics`` (mass, lateralFriction, spinningFriction, ...)."""
        self.p.changeDynamics(body, link, **kwargs)

    def set_color(self, body: int, rgba: tuple[float, float, float, float], link: int = -1) -> None:
        self.p.changeVisualShape(body, link, rgbaColor=list(rgba))

    # -- joints -----------------------------------------------------------------------
    def joint_index(self, body: int, name: str) -> int:
        for i in range(self.p.getNumJoints(body)):
            if self.p.getJointInfo(body, i)[1].decode() == name:
                return i
        raise KeyError(f"body {body} has no joint {name!r}")

    def joint_position(self, body: int, joint: int) -> float:
        return float(self.p.getJointState(body, joint)[0])

    def reset_joint(self, body: int, joint: int, position: float) -> None:
        self.p.resetJointState(body, joint, position)

    def drive_joint(self, body: int, joint: int, target: float, force: float) -> None:
        """Position control of one joint towards ``target`` with at most ``force``."""
        self.p.setJointMotorControl2(body, joint, pybullet.POSITION_CONTROL, targetPosition=target, force=force)

    # -- constraints ------------------------------------------------------------------
    def fix_to_world(self, body: int, t_world_link: np.ndarray) -> int:
        """A fixed constraint holding the base's URDF frame at ``t_world_link``."""
        com = self._com_offsets[body]
        pos, quat = pose_to_pos_quat(t_world_link @ com)
        return self.p.createConstraint(
            body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, childFrameOrientation=quat
        )

    def move_constraint(self, constraint: int, body: int, t_world_link: np.ndarray, max_force: float) -> None:
        """Retarget a :meth:`fix_to_world` constraint (the body follows within ``max_force``)."""
        pos, quat = pose_to_pos_quat(t_world_link @ self._com_offsets[body])
        self.p.changeConstraint(constraint, jointChildPivot=pos, jointChildFrameOrientation=quat, maxForce=max_force)

    def gear(self, body: int, link_a: int, link_b: int, ratio: float, *, erp: float = 0.1, max_force: float = 50.0) -> int:
        """Couple two joints of one body: ``q_a + ratio * q_b`` held at 0 (PyBullet's gear)."""
        c = self.p.createConstraint(body, link_a, body, link_b, pybullet.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0])
        self.p.changeConstraint(c, gearRatio=ratio, erp=erp, maxForce=max_force)
        return c

    # -- contacts ---------------------------------------------------------------------
    def contacts(self, body_a: int, body_b: int | None = None, *, link_a: int | None = None) -> list[Contact]:
        """Contact points of ``body_a`` (optionally only with ``body_b`` / from ``link_a``)."""
        kwargs: dict[str, int] = {"bodyA": body_a}
        if body_b is not None:
            kwargs["bodyB"] = body_b
        if link_a is not None:
            kwargs["linkIndexA"] = link_a
        out = []
        for c in self.p.getContactPoints(**kwargs):
            if c[8] <= 0.0:
                out.append(Contact(c[1], c[2], c[3], c[4], tuple(c[5]), tuple(c[7]), float(c[8]), float(c[9])))
        return out

    def closest(self, body_a: int, body_b: int, distance: float) -> list[Contact]:
        """Pairs of points of ``body_a`` and ``body_b`` closer than ``distance`` (no stepping)."""
        return [
            Contact(c[1], c[2], c[3], c[4], tuple(c[5]), tuple(c[7]), float(c[8]), float(c[9]))
            for c in self.p.getClosestPoints(body_a, body_b, distance)
        ]

    def perform_collision_detection(self) -> None:
        """Refresh contact points without stepping the dynamics."""
        self.p.performCollisionDetection()

    # -- rendering --------------------------------------------------------------------
    def render(
        self, width: int, height: int, view_gl: np.ndarray, projection_gl: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render ``(z_buffer (H, W) float32 in [0, 1], segmentation (H, W) int32)``.

        ``view_gl`` and ``projection_gl`` are OpenGL 4x4 matrices (row-major numpy);
        segmentation holds body ids, -1 where nothing was hit.
        """
        renderer = pybullet.ER_BULLET_HARDWARE_OPENGL if (self.egl or self.gui) else pybullet.ER_TINY_RENDERER
        _, _, _, z_buffer, seg = self.p.getCameraImage(
            width,
            height,
            viewMatrix=view_gl.T.reshape(-1).tolist(),
            projectionMatrix=projection_gl.T.reshape(-1).tolist(),
            renderer=renderer,
            shadow=0,
        )
        z = np.asarray(z_buffer, dtype=np.float32).reshape(height, width)
        s = np.asarray(seg, dtype=np.int32).reshape(height, width)
        return z, s


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout (the EGL plugin prints its GL details)."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)
